/* XIAO nRF52840 Sense with its factory Adafruit UF2 bootloader: the MBR and SoftDevice
   region below 0x27000 and the bootloader at the top of flash stay untouched. */
MEMORY
{
  FLASH : ORIGIN = 0x00027000, LENGTH = 0xED000 - 0x27000
  RAM   : ORIGIN = 0x20006000, LENGTH = 0x3A000
}

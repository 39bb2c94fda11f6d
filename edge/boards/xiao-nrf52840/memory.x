/* XIAO nRF52840 Sense with its factory Adafruit UF2 bootloader (0.6.1, SoftDevice S140 7.3.0;
   README.md says how to check a board): the MBR and SoftDevice below 0x27000 stay untouched,
   and so do the 40 kB of application data the bootloader keeps below itself (0xEA000..0xF4000;
   it refuses UF2 blocks there). xtask's uf2::XIAO holds the same bounds. */
MEMORY
{
  FLASH : ORIGIN = 0x00027000, LENGTH = 0xEA000 - 0x27000
  RAM   : ORIGIN = 0x20006000, LENGTH = 0x3A000
}

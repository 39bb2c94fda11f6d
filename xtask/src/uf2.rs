//! ELF → UF2 for the XIAO nRF52840's UF2 bootloader (double-tap reset, copy the file to the
//! `XIAO-SENSE` drive). UF2 is 512-byte blocks of 256 payload bytes with magic numbers and
//! the nRF52840 family id; see https://github.com/microsoft/uf2.

use crate::Result;

const MAGIC_START0: u32 = 0x0A32_4655;
const MAGIC_START1: u32 = 0x9E5D_5157;
const MAGIC_END: u32 = 0x0AB1_6F30;
const FLAG_FAMILY_ID: u32 = 0x0000_2000;
/// Family id the Adafruit nRF52 bootloader accepts.
pub const NRF52840_FAMILY: u32 = 0xADA5_2840;
const PAYLOAD: usize = 256;

/// Loadable segments of a 32-bit little-endian ELF: (physical address, bytes).
pub fn elf_segments(elf: &[u8]) -> Result<Vec<(u32, Vec<u8>)>> {
    let u16_at = |o: usize| elf.get(o..o + 2).map(|b| u16::from_le_bytes([b[0], b[1]]));
    let u32_at = |o: usize| {
        elf.get(o..o + 4)
            .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    };
    if elf.get(..4) != Some(b"\x7fELF") || elf.get(4) != Some(&1) || elf.get(5) != Some(&1) {
        return Err("not a 32-bit little-endian ELF".into());
    }
    let bad = || "truncated ELF".to_string();
    let phoff = u32_at(28).ok_or_else(bad)? as usize;
    let phentsize = usize::from(u16_at(42).ok_or_else(bad)?);
    let phnum = usize::from(u16_at(44).ok_or_else(bad)?);
    let mut segments = Vec::new();
    for i in 0..phnum {
        let ph = phoff + i * phentsize;
        let (kind, offset) = (
            u32_at(ph).ok_or_else(bad)?,
            u32_at(ph + 4).ok_or_else(bad)? as usize,
        );
        let (paddr, filesz) = (
            u32_at(ph + 12).ok_or_else(bad)?,
            u32_at(ph + 16).ok_or_else(bad)? as usize,
        );
        const PT_LOAD: u32 = 1;
        if kind == PT_LOAD && filesz > 0 {
            let data = elf.get(offset..offset + filesz).ok_or_else(bad)?;
            segments.push((paddr, data.to_vec()));
        }
    }
    Ok(segments)
}

/// UF2 blocks for the segments.
pub fn uf2(segments: &[(u32, Vec<u8>)], family: u32) -> Vec<u8> {
    let blocks: Vec<(u32, &[u8])> = segments
        .iter()
        .flat_map(|(addr, data)| {
            data.chunks(PAYLOAD)
                .enumerate()
                .map(move |(i, c)| (addr + (i * PAYLOAD) as u32, c))
        })
        .collect();
    let total = blocks.len() as u32;
    let mut out = Vec::with_capacity(blocks.len() * 512);
    for (n, (addr, chunk)) in blocks.into_iter().enumerate() {
        for word in [
            MAGIC_START0,
            MAGIC_START1,
            FLAG_FAMILY_ID,
            addr,
            PAYLOAD as u32,
            n as u32,
            total,
            family,
        ] {
            out.extend_from_slice(&word.to_le_bytes());
        }
        let mut data = [0u8; 476];
        data[..chunk.len()].copy_from_slice(chunk);
        out.extend_from_slice(&data);
        out.extend_from_slice(&MAGIC_END.to_le_bytes());
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn blocks_carry_addresses_and_magic() {
        let image = uf2(&[(0x27000, vec![0xAB; 300])], NRF52840_FAMILY);
        assert_eq!(image.len(), 1024, "300 bytes need two 256-byte blocks");
        let word = |b: usize, w: usize| {
            u32::from_le_bytes(image[b * 512 + w * 4..][..4].try_into().unwrap())
        };
        assert_eq!(
            (word(0, 0), word(0, 1), word(0, 7)),
            (MAGIC_START0, MAGIC_START1, NRF52840_FAMILY)
        );
        assert_eq!((word(0, 3), word(1, 3)), (0x27000, 0x27100));
        assert_eq!((word(1, 5), word(1, 6)), (1, 2));
        assert_eq!(word(1, 127), MAGIC_END);
        assert_eq!(image[512 + 32 + 43], 0xAB);
        assert_eq!(image[512 + 32 + 44], 0, "payload beyond the data is zero");
    }

    #[test]
    fn rejects_non_elf() {
        assert!(elf_segments(b"not an elf at all").is_err());
    }
}

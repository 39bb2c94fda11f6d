//! Loadable sections → UF2 for the XIAO nRF52840's factory bootloader (double-tap reset, copy the
//! file to the `XIAO-SENSE` drive), and the rules that bootloader applies to every block.
//!
//! UF2 is 512-byte blocks of 32 header bytes, up to 476 payload bytes and an end magic; see
//! https://github.com/microsoft/uf2. The rules are the Adafruit nRF52 bootloader's
//! (`src/usb/uf2/ghostfat.c`): `is_uf2_block` takes a block only with both start magics and
//! the end magic, the family-id flag and not the not-main-flash flag, a 256-byte payload and a
//! 256-aligned target; `write_block` writes it only for its family and inside its application
//! space, and finishes (flushes the last page) once it has seen `numBlocks` distinct `blockNo`s.

use crate::image::{flatten, Chunk, Image, ERASED};
use crate::Result;

const MAGIC_START0: u32 = 0x0A32_4655;
const MAGIC_START1: u32 = 0x9E5D_5157;
const MAGIC_END: u32 = 0x0AB1_6F30;
const FLAG_NOT_MAIN_FLASH: u32 = 0x0000_0001;
const FLAG_FAMILY_ID: u32 = 0x0000_2000;
pub const BLOCK: usize = 512;
const HEADER: usize = 32;
/// The only payload size the bootloader takes, and the alignment of every target address.
pub const PAYLOAD: usize = 256;

/// Where a bootloader writes application blocks: `[app_start, app_end)`.
#[derive(Debug, Clone, Copy)]
pub struct Bootloader {
    pub family: u32,
    pub app_start: u32,
    pub app_end: u32,
    /// `MAX_BLOCKS` in its `uf2.h`: a `numBlocks` at or above it never completes.
    pub max_blocks: u32,
}

/// The XIAO nRF52840 Sense as Seeed ships it: Adafruit nRF52 bootloader 0.6.1 with SoftDevice
/// S140 7.3.0 (edge/boards/xiao-nrf52840/README.md says how to check a board).
pub const XIAO: Bootloader = Bootloader {
    family: 0xADA5_2840,
    // The bootloader would write from 0x1000 (it takes SoftDevices too); S140 7.x ends here,
    // and the SoftDevice forwards reset and interrupts to this address.
    app_start: 0x27000,
    // USER_FLASH_END: the bootloader at 0xF4000 keeps the 40 kB below it for application data
    // (DFU_APP_DATA_RESERVED on the nRF52840) and refuses blocks there.
    app_end: 0xF4000 - 10 * 4096,
    max_blocks: 1024 * 1024 / 256 + 100,
};

impl Bootloader {
    fn holds(&self, start: u64, end: u64) -> bool {
        u64::from(self.app_start) <= start && end <= u64::from(self.app_end)
    }
}

/// The sections as UF2 blocks: flattened into one image at their load addresses, padded with
/// erased bytes to 256-byte boundaries, numbered in address order. Refused unless every
/// section lies inside the bootloader's application region.
pub fn encode(sections: &[Chunk], bl: &Bootloader) -> Result<Vec<u8>> {
    if let Some(s) = sections
        .iter()
        .find(|s| !bl.holds(u64::from(s.addr), s.end()))
    {
        return Err(format!(
            "section {} at {:#x}..{:#x} lies outside the application region {:#x}..{:#x}",
            s.name,
            s.addr,
            s.end(),
            bl.app_start,
            bl.app_end
        ));
    }
    let image = flatten(sections)?;
    let start = image.base - image.base % PAYLOAD as u32;
    let mut flat = vec![ERASED; (image.base - start) as usize];
    flat.extend_from_slice(&image.bytes);
    flat.resize(flat.len().next_multiple_of(PAYLOAD), ERASED);
    let total = (flat.len() / PAYLOAD) as u32;
    let mut out = Vec::with_capacity(flat.len() * 2);
    for (n, payload) in flat.chunks(PAYLOAD).enumerate() {
        let addr = start + (n * PAYLOAD) as u32;
        out.extend_from_slice(&Header::new(addr, n as u32, total, bl.family).block(payload));
    }
    Ok(out)
}

/// What the bootloader writes for this file: the flat image its blocks form, or the first
/// rule a block breaks. Beyond the bootloader's own rules, the blocks must follow one another
/// without gaps (a gap would keep whatever the flash held), as `uf2conv.py` reads them back.
pub fn accepted(file: &[u8], bl: &Bootloader) -> Result<Image> {
    if file.is_empty() || !file.len().is_multiple_of(BLOCK) {
        return Err(format!(
            "{} bytes is not a whole number of 512-byte UF2 blocks",
            file.len()
        ));
    }
    let total = file.len() / BLOCK;
    let mut image = Image {
        base: Header::read(file).addr,
        bytes: Vec::with_capacity(total * PAYLOAD),
    };
    for (n, block) in file.chunks(BLOCK).enumerate() {
        let h = Header::read(block);
        if let Some(rule) = block_rule(&h, n, total, image.end(), bl) {
            return Err(format!("UF2 block {n} (target {:#x}) {rule}", h.addr));
        }
        image
            .bytes
            .extend_from_slice(&block[HEADER..HEADER + PAYLOAD]);
    }
    Ok(image)
}

/// The first rule of the bootloader (or of block order) that block `n` of `total` breaks;
/// `next` is where the blocks before it end.
fn block_rule(h: &Header, n: usize, total: usize, next: u64, bl: &Bootloader) -> Option<String> {
    let addr = u64::from(h.addr);
    let broken = if h.magic != [MAGIC_START0, MAGIC_START1, MAGIC_END] {
        "lacks the UF2 magic numbers".to_string()
    } else if h.flags & FLAG_FAMILY_ID == 0 || h.flags & FLAG_NOT_MAIN_FLASH != 0 {
        format!(
            "has flags {:#x}, not the family-id flag without not-main-flash",
            h.flags
        )
    } else if h.payload as usize != PAYLOAD {
        format!("carries {} payload bytes, not 256", h.payload)
    } else if !h.addr.is_multiple_of(PAYLOAD as u32) {
        "is not 256-aligned".to_string()
    } else if h.family != bl.family {
        format!("is for family {:#x}, not {:#x}", h.family, bl.family)
    } else if !bl.holds(addr, addr + PAYLOAD as u64) {
        format!(
            "lies outside the application region {:#x}..{:#x}",
            bl.app_start, bl.app_end
        )
    } else if h.block_no as usize != n || h.num_blocks as usize != total {
        format!(
            "is numbered {} of {}, not {n} of {total}",
            h.block_no, h.num_blocks
        )
    } else if h.num_blocks >= bl.max_blocks {
        format!(
            "is one of {} blocks, more than the bootloader counts",
            h.num_blocks
        )
    } else if addr != next {
        format!("does not follow the block before it, which ends at {next:#x}")
    } else {
        return None;
    };
    Some(broken)
}

/// A block's header words and its end magic.
struct Header {
    /// Both start magics and the end magic.
    magic: [u32; 3],
    flags: u32,
    addr: u32,
    payload: u32,
    block_no: u32,
    num_blocks: u32,
    family: u32,
}

impl Header {
    fn new(addr: u32, block_no: u32, num_blocks: u32, family: u32) -> Self {
        Self {
            magic: [MAGIC_START0, MAGIC_START1, MAGIC_END],
            flags: FLAG_FAMILY_ID,
            addr,
            payload: PAYLOAD as u32,
            block_no,
            num_blocks,
            family,
        }
    }

    fn block(&self, payload: &[u8]) -> [u8; BLOCK] {
        let mut out = [0u8; BLOCK];
        let words = [
            self.magic[0],
            self.magic[1],
            self.flags,
            self.addr,
            self.payload,
            self.block_no,
            self.num_blocks,
            self.family,
        ];
        for (i, w) in words.iter().enumerate() {
            out[i * 4..i * 4 + 4].copy_from_slice(&w.to_le_bytes());
        }
        out[HEADER..HEADER + payload.len()].copy_from_slice(payload);
        out[BLOCK - 4..].copy_from_slice(&self.magic[2].to_le_bytes());
        out
    }

    fn read(block: &[u8]) -> Self {
        let w = |at: usize| u32::from_le_bytes(block[at..at + 4].try_into().expect("4 bytes"));
        Self {
            magic: [w(0), w(4), w(BLOCK - 4)],
            flags: w(8),
            addr: w(12),
            payload: w(16),
            block_no: w(20),
            num_blocks: w(24),
            family: w(28),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Sections laid out like the XIAO's: aligned vector table, `.text` ending off a block
    /// boundary, `.rodata` starting unaligned, a gap, then `.data`'s load image.
    fn sections() -> Vec<Chunk> {
        vec![
            Chunk::new(".vector_table", 0x27000, [1; 0x100]),
            Chunk::new(".text", 0x27100, [2; 0x4CC]),
            Chunk::new(".rodata", 0x275CC, [3; 0x300]),
            Chunk::new(".data", 0x278D0, [4; 0x50]),
        ]
    }

    fn file() -> Vec<u8> {
        encode(&sections(), &XIAO).unwrap()
    }

    fn set_word(file: &mut [u8], block: usize, at: usize, value: u32) {
        file[block * BLOCK + at..][..4].copy_from_slice(&value.to_le_bytes());
    }

    #[test]
    fn unaligned_sections_reach_flash_through_whole_aligned_blocks() {
        let file = file();
        // 0x27000..0x27920 rounds up to 0x27A00: ten blocks.
        assert_eq!(file.len(), 10 * BLOCK);
        for (n, block) in file.chunks(BLOCK).enumerate() {
            let h = Header::read(block);
            assert_eq!((h.addr, h.payload), (0x27000 + 256 * n as u32, 256));
            assert_eq!(
                (h.block_no, h.num_blocks, h.family),
                (n as u32, 10, XIAO.family)
            );
            assert!(block[HEADER + PAYLOAD..BLOCK - 4].iter().all(|&b| b == 0));
        }
        let image = accepted(&file, &XIAO).unwrap();
        for s in sections() {
            assert_eq!(
                image.at(s.addr, s.data.len()),
                Some(&s.data[..]),
                "{}",
                s.name
            );
        }
        assert_eq!(image.at(0x278CC, 4), Some(&[ERASED; 4][..]), "gap");
        assert!(image.bytes[0x920..].iter().all(|&b| b == ERASED), "tail");
    }

    #[test]
    fn a_section_below_the_application_is_refused() {
        let below = [Chunk::new(".vector_table", 0x26F00, [0; 0x200])];
        assert_eq!(
            encode(&below, &XIAO).unwrap_err(),
            "section .vector_table at 0x26f00..0x27100 lies outside the application region \
             0x27000..0xea000"
        );
    }

    #[test]
    fn a_section_past_the_application_is_refused() {
        for (addr, len) in [(0xE9F00, 0x101), (0xF4000, 0x10)] {
            let past = [Chunk::new(".text", addr, vec![0; len])];
            assert!(encode(&past, &XIAO).is_err(), "{addr:#x}");
        }
        let last = [Chunk::new(".text", 0xE9F00, [0; 0x100])];
        assert!(encode(&last, &XIAO).is_ok(), "the region's last block");
    }

    #[test]
    fn the_bootloader_rules_refuse_each_broken_block() {
        let cases: [(usize, usize, u32, &str); 12] = [
            (1, 0, 0, "magic"),
            (1, BLOCK - 4, 0, "magic"),
            (1, 8, 0, "flags 0x0"),
            (1, 8, FLAG_FAMILY_ID | FLAG_NOT_MAIN_FLASH, "flags 0x2001"),
            (1, 16, 200, "200 payload bytes"),
            (1, 12, 0x271CC, "not 256-aligned"),
            (1, 28, 0xE48B_FF56, "family 0xe48bff56"),
            (0, 12, 0x26F00, "outside the application region"),
            (1, 12, 0xEA000, "outside the application region"),
            (1, 20, 7, "numbered 7 of 10"),
            (1, 24, 11, "numbered 1 of 11"),
            (1, 12, 0x27200, "does not follow"),
        ];
        for (block, at, value, expected) in cases {
            let mut broken = file();
            set_word(&mut broken, block, at, value);
            let err = accepted(&broken, &XIAO).unwrap_err();
            assert!(
                err.starts_with(&format!("UF2 block {block} ")) && err.contains(expected),
                "{err}"
            );
        }
        assert!(
            accepted(&file()[..BLOCK * 3 / 2], &XIAO).is_err(),
            "half a block"
        );
        assert!(accepted(&[], &XIAO).is_err(), "empty");
    }

    #[test]
    fn too_many_blocks_never_complete() {
        let tight = Bootloader {
            max_blocks: 10,
            ..XIAO
        };
        assert!(accepted(&file(), &tight)
            .unwrap_err()
            .contains("more than the bootloader counts"));
    }

    #[test]
    fn the_region_is_whole_pages() {
        for bound in [XIAO.app_start, XIAO.app_end] {
            assert_eq!(bound % 4096, 0, "{bound:#x}");
        }
        assert_eq!(XIAO.app_end, 0xEA000);
    }
}

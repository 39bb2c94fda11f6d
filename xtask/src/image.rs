//! What a firmware ELF puts in flash, as one flat image: the contents of its allocated
//! sections at their load addresses (`.data` at its load image, not its RAM address).
//!
//! Every loader path uses this view: the UF2 for the bootloader is cut from it, and the tests
//! hold the ELF's program headers (what probe-rs and QEMU load) to the same bytes.

use crate::Result;
use object::elf::{FileHeader32, PT_LOAD, SHF_ALLOC, SHT_NOBITS};
use object::read::elf::{FileHeader, ProgramHeader, SectionHeader};
use object::Endianness;

/// Bytes that go to flash at `addr`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Chunk {
    pub name: String,
    pub addr: u32,
    pub data: Vec<u8>,
}

impl Chunk {
    pub fn new(name: impl Into<String>, addr: u32, data: impl Into<Vec<u8>>) -> Self {
        Self {
            name: name.into(),
            addr,
            data: data.into(),
        }
    }

    pub fn end(&self) -> u64 {
        u64::from(self.addr) + self.data.len() as u64
    }
}

/// A contiguous flash image starting at `base`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Image {
    pub base: u32,
    pub bytes: Vec<u8>,
}

impl Image {
    pub fn end(&self) -> u64 {
        u64::from(self.base) + self.bytes.len() as u64
    }

    /// The image's bytes at `[addr, addr + len)`, if it holds all of them.
    pub fn at(&self, addr: u32, len: usize) -> Option<&[u8]> {
        let from = usize::try_from(addr.checked_sub(self.base)?).ok()?;
        self.bytes.get(from..from.checked_add(len)?)
    }
}

/// What erased flash reads as: the bytes between sections.
pub const ERASED: u8 = 0xFF;

type Elf = FileHeader32<Endianness>;

fn parse(elf: &[u8]) -> Result<(&Elf, Endianness)> {
    let header = Elf::parse(elf).map_err(|e| format!("not a 32-bit ELF: {e}"))?;
    let endian = header.endian().map_err(|e| format!("bad ELF: {e}"))?;
    Ok((header, endian))
}

/// (name, size) of every section, as `size` reports them.
pub fn section_sizes(elf: &[u8]) -> Result<Vec<(String, u64)>> {
    let (header, endian) = parse(elf)?;
    let sections = header
        .sections(endian, elf)
        .map_err(|e| format!("bad ELF section table: {e}"))?;
    sections
        .iter()
        .map(|s| {
            let name = sections.section_name(endian, s).unwrap_or_default();
            Ok((
                String::from_utf8_lossy(name).into_owned(),
                u64::from(s.sh_size(endian)),
            ))
        })
        .collect()
}

/// The allocated sections with contents, each at its load address (found through the
/// `LOAD` segment whose file bytes hold it), in address order.
pub fn load_sections(elf: &[u8]) -> Result<Vec<Chunk>> {
    let (header, endian) = parse(elf)?;
    let sections = header
        .sections(endian, elf)
        .map_err(|e| format!("bad ELF section table: {e}"))?;
    let segments = header
        .program_headers(endian, elf)
        .map_err(|e| format!("bad ELF program headers: {e}"))?;
    let mut chunks = Vec::new();
    for s in sections.iter() {
        let loaded = s.sh_flags(endian).contains(SHF_ALLOC) && s.sh_type(endian) != SHT_NOBITS;
        if !loaded || s.sh_size(endian) == 0 {
            continue;
        }
        let name = String::from_utf8_lossy(sections.section_name(endian, s).unwrap_or_default())
            .into_owned();
        let (offset, size) = (s.sh_offset(endian), s.sh_size(endian));
        let segment = segments
            .iter()
            .find(|p| {
                let (start, len) = (p.p_offset(endian), p.p_filesz(endian));
                p.p_type(endian) == PT_LOAD
                    && start <= offset
                    && u64::from(offset) + u64::from(size) <= u64::from(start) + u64::from(len)
            })
            .ok_or_else(|| format!("section {name} is allocated but in no LOAD segment"))?;
        let data = s
            .data(endian, elf)
            .map_err(|e| format!("section {name}: {e}"))?;
        let addr = segment
            .p_paddr(endian)
            .checked_add(offset - segment.p_offset(endian))
            .ok_or_else(|| format!("section {name} loads past 4 GB"))?;
        chunks.push(Chunk::new(name, addr, data));
    }
    chunks.sort_by_key(|c| c.addr);
    Ok(chunks)
}

/// The `LOAD` segments' file bytes at their physical addresses: what a loader that reads
/// program headers writes.
#[cfg(test)]
pub fn load_segments(elf: &[u8]) -> Result<Vec<Chunk>> {
    let (header, endian) = parse(elf)?;
    let segments = header
        .program_headers(endian, elf)
        .map_err(|e| format!("bad ELF program headers: {e}"))?;
    let mut chunks = Vec::new();
    for (i, p) in segments.iter().enumerate() {
        let data = p
            .data(endian, elf)
            .map_err(|()| format!("segment {i} lies outside the file"))?;
        if p.p_type(endian) == PT_LOAD && !data.is_empty() {
            chunks.push(Chunk::new(format!("segment {i}"), p.p_paddr(endian), data));
        }
    }
    chunks.sort_by_key(|c| c.addr);
    Ok(chunks)
}

/// The chunks laid out as one image from the lowest address to the highest end, gaps erased.
pub fn flatten(chunks: &[Chunk]) -> Result<Image> {
    let mut sorted: Vec<&Chunk> = chunks.iter().collect();
    sorted.sort_by_key(|c| c.addr);
    let (first, last) = match (sorted.first(), sorted.iter().map(|c| c.end()).max()) {
        (Some(first), Some(last)) => (first.addr, last),
        _ => return Err("the ELF has nothing to put in flash".into()),
    };
    let len = usize::try_from(last - u64::from(first)).map_err(|_| "image too large")?;
    let mut image = Image {
        base: first,
        bytes: vec![ERASED; len],
    };
    for pair in sorted.windows(2) {
        if pair[0].end() > u64::from(pair[1].addr) {
            return Err(format!(
                "{} and {} overlap at {:#x}",
                pair[0].name, pair[1].name, pair[1].addr
            ));
        }
    }
    for c in sorted {
        let from = (c.addr - first) as usize;
        image.bytes[from..from + c.data.len()].copy_from_slice(&c.data);
    }
    Ok(image)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gaps_read_as_erased_flash() {
        let image = flatten(&[
            Chunk::new(".b", 0x1006, [2, 2]),
            Chunk::new(".a", 0x1000, [1; 3]),
        ])
        .unwrap();
        assert_eq!(image.base, 0x1000);
        assert_eq!(image.bytes, [1, 1, 1, ERASED, ERASED, ERASED, 2, 2]);
        assert_eq!(image.at(0x1006, 2), Some(&[2u8, 2][..]));
        assert_eq!(image.at(0x1007, 2), None, "past the end");
        assert_eq!(image.at(0xFFF, 1), None, "before the start");
    }

    #[test]
    fn overlapping_sections_are_refused() {
        let err = flatten(&[
            Chunk::new(".a", 0x1000, [1; 8]),
            Chunk::new(".b", 0x1004, [2; 4]),
        ]);
        assert_eq!(err.unwrap_err(), ".a and .b overlap at 0x1004");
    }

    #[test]
    fn nothing_to_flash_is_refused() {
        assert!(flatten(&[]).is_err());
    }

    #[test]
    fn rejects_non_elf() {
        assert!(load_sections(b"not an elf at all").is_err());
        assert!(section_sizes(b"\x7fELF").is_err());
    }
}

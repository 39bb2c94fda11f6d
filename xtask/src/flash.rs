//! `cargo xtask flash`: the XIAO firmware onto the board, through its UF2 bootloader drive,
//! into a UF2 file, or through a debug probe.

use crate::image::{load_sections, Chunk, Image};
use crate::uf2::{self, XIAO};
use crate::{board_elf, cargo, Result};
use std::path::{Path, PathBuf};

pub const BOARD: &str = "edge/boards/xiao-nrf52840";
pub const BIN: &str = "avp-xiao-nrf52840";

/// Where `cargo xtask flash` puts the firmware.
#[derive(Debug, PartialEq, Eq)]
pub enum To {
    /// The bootloader drive, if one is mounted (the UF2 is kept under target/ either way).
    Drive,
    /// A UF2 file, without looking for a drive.
    File(PathBuf),
    /// probe-rs through a debug probe (`cargo run --release` in the board folder).
    Probe,
}

/// The flags after `flash`, or None for anything else (a usage error).
pub fn parse(args: &[String]) -> Option<To> {
    match args {
        [] => Some(To::Drive),
        [flag] if flag == "--probe" => Some(To::Probe),
        [flag, file] if flag == "--out" && !file.starts_with('-') => {
            Some(To::File(PathBuf::from(file)))
        }
        _ => None,
    }
}

pub fn run(root: &Path, to: To) -> Result {
    let board = root.join(BOARD);
    if to == To::Probe {
        return cargo(&board, &["run", "--release", "--locked"]);
    }
    cargo(&board, &["build", "--release", "--locked"])?;
    let file = firmware_uf2(&board_elf(root, BOARD, BIN))?;
    match to {
        To::File(path) => write(&path, &file),
        _ => to_drive(root, &file),
    }
}

/// The ELF as a UF2 the bootloader takes whole: every byte of every loadable section in a
/// block it accepts, or a one-line reason why not.
pub fn firmware_uf2(elf: &Path) -> Result<Vec<u8>> {
    let bytes = std::fs::read(elf).map_err(|e| format!("cannot read {}: {e}", elf.display()))?;
    let sections = load_sections(&bytes)?;
    let file = uf2::encode(&sections, &XIAO)?;
    let written = uf2::accepted(&file, &XIAO)?;
    if let Some(s) = missing(&sections, &written) {
        return Err(format!("the UF2 does not carry section {} whole", s.name));
    }
    let carried: usize = sections.iter().map(|s| s.data.len()).sum();
    eprintln!(
        "UF2: {} blocks at {:#x}..{:#x} carry all {carried} bytes of {} sections, inside the \
         bootloader's application region {:#x}..{:#x}",
        file.len() / uf2::BLOCK,
        written.base,
        written.end(),
        sections.len(),
        XIAO.app_start,
        XIAO.app_end
    );
    Ok(file)
}

/// The first section whose bytes the written image does not hold.
fn missing<'a>(sections: &'a [Chunk], written: &Image) -> Option<&'a Chunk> {
    sections
        .iter()
        .find(|s| written.at(s.addr, s.data.len()) != Some(&s.data[..]))
}

fn write(path: &Path, bytes: &[u8]) -> Result {
    std::fs::write(path, bytes).map_err(|e| format!("cannot write {}: {e}", path.display()))?;
    eprintln!("wrote {} ({} bytes)", path.display(), bytes.len());
    Ok(())
}

fn to_drive(root: &Path, file: &[u8]) -> Result {
    let target = root.join("target");
    std::fs::create_dir_all(&target)
        .map_err(|e| format!("cannot create {}: {e}", target.display()))?;
    write(&target.join(format!("{BIN}.uf2")), file)?;
    let Some(drive) = bootloader_drive() else {
        eprintln!(
            "no UF2 drive found: double-tap the XIAO's reset button (the XIAO-SENSE drive \
             appears), then run this again or copy the file onto the drive"
        );
        return Ok(());
    };
    let info = std::fs::read_to_string(drive.join("INFO_UF2.TXT")).unwrap_or_default();
    softdevice_fits(&info)?;
    write(&drive.join("avp.uf2"), file)?;
    eprintln!(
        "copied to {}: the board reboots into the new firmware",
        drive.display()
    );
    Ok(())
}

/// The firmware is linked for S140 7.x (application at 0x27000); another SoftDevice, or
/// none, moves the application start, and the board would not boot it.
fn softdevice_fits(info: &str) -> Result {
    let line = info
        .lines()
        .find_map(|l| l.strip_prefix("SoftDevice:"))
        .map(str::trim)
        .unwrap_or("not reported");
    // 0.6.x bootloaders write "S140 version 7.3.0", later ones "S140 7.3.0".
    let version = line.rsplit(' ').next().unwrap_or_default();
    if line.starts_with("S140") && version.starts_with("7.") {
        return Ok(());
    }
    Err(format!(
        "the board's bootloader reports SoftDevice {line:?}, but the firmware is linked for \
         S140 7.x (application at {:#x}): see {BOARD}/README.md",
        XIAO.app_start
    ))
}

/// A mounted UF2 bootloader drive of an nRF52840 board (its INFO_UF2.TXT names the chip).
fn bootloader_drive() -> Option<PathBuf> {
    let user = std::env::var("USER").unwrap_or_default();
    let parents = [
        PathBuf::from("/media").join(&user),
        PathBuf::from("/run/media").join(&user),
        "/media".into(),
        "/mnt".into(),
    ];
    parents
        .iter()
        .filter_map(|p| std::fs::read_dir(p).ok())
        .flat_map(|d| d.filter_map(|e| e.ok()).map(|e| e.path()))
        .find(|drive| {
            std::fs::read_to_string(drive.join("INFO_UF2.TXT"))
                .is_ok_and(|info| info.contains("nRF52840"))
        })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image::{flatten, load_segments};
    use std::process::Command;
    use std::sync::OnceLock;

    /// A board's release ELF, built here so that no test depends on what ran before it (after
    /// `cargo xtask firmware`, as in CI, the build is a no-op).
    fn built(board: &str, bin: &str) -> PathBuf {
        let root = crate::root();
        cargo(&root.join(board), &["build", "--release", "--locked"]).expect("firmware builds");
        board_elf(&root, board, bin)
    }

    fn xiao_elf() -> &'static Path {
        static ELF: OnceLock<PathBuf> = OnceLock::new();
        ELF.get_or_init(|| built(BOARD, BIN))
    }

    fn xiao_sections() -> Vec<Chunk> {
        load_sections(&std::fs::read(xiao_elf()).unwrap()).unwrap()
    }

    #[test]
    fn every_section_byte_reaches_flash_inside_the_application_region() {
        let sections = xiao_sections();
        let file = firmware_uf2(xiao_elf()).unwrap();
        let written = uf2::accepted(&file, &XIAO).expect("the bootloader takes every block");
        assert_eq!(missing(&sections, &written).map(|s| &s.name), None);
        let names: Vec<&str> = sections.iter().map(|s| s.name.as_str()).collect();
        assert_eq!(names, [".vector_table", ".text", ".rodata", ".data"]);
        assert!(
            sections.iter().all(|s| s.end() <= u64::from(XIAO.app_end)),
            ".data counts at its load image, not at its RAM address"
        );
        assert_eq!(
            written.base, XIAO.app_start,
            "the vector table opens the region"
        );
        assert!(written.end() <= u64::from(XIAO.app_end));
        let flat = flatten(&sections).unwrap();
        assert_eq!(
            written.at(flat.base, flat.bytes.len()),
            Some(&flat.bytes[..])
        );
        let padding = &written.bytes[flat.bytes.len()..];
        assert!(padding.len() < uf2::PAYLOAD && padding.iter().all(|&b| b == 0xFF));
    }

    #[test]
    fn uf2conv_reads_the_uf2_back_to_the_same_image() {
        let file = firmware_uf2(xiao_elf()).unwrap();
        let written = uf2::accepted(&file, &XIAO).unwrap();
        let dir = std::env::temp_dir().join(format!("avp-uf2conv-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let (uf2_path, bin_path) = (dir.join("avp.uf2"), dir.join("image.bin"));
        std::fs::write(&uf2_path, &file).unwrap();
        let script = crate::root().join("xtask/test-fixtures/uf2conv/uf2conv.py");
        // No skipping: CI proves the file with Microsoft's own reader, which needs python3.
        let out = Command::new("python3")
            .arg(&script)
            .args(["--convert", "--family", "0xADA52840", "--output"])
            .arg(&bin_path)
            .arg(&uf2_path)
            .output()
            .expect("python3 runs uf2conv.py");
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success(),
            "{stdout}{}",
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(stdout.contains("Family ID is NRF52840"), "{stdout}");
        assert!(
            stdout.contains(&format!("start address: {:#x}", XIAO.app_start)),
            "{stdout}"
        );
        let image = std::fs::read(&bin_path).unwrap();
        let _ = std::fs::remove_dir_all(&dir);
        assert!(
            image == written.bytes,
            "uf2conv.py reads back another image"
        );
    }

    #[test]
    fn program_headers_load_the_same_image_as_the_sections() {
        // probe-rs and QEMU load LOAD segments; the UF2 is cut from sections.
        let qemu = built("edge/boards/qemu-mps2", "avp-qemu-mps2");
        for path in [xiao_elf(), &qemu] {
            let elf = std::fs::read(path).unwrap();
            let segments = flatten(&load_segments(&elf).unwrap()).unwrap();
            let sections = flatten(&load_sections(&elf).unwrap()).unwrap();
            assert!(segments == sections, "{}", path.display());
        }
    }

    #[test]
    fn flash_flags() {
        let args = |a: &[&str]| parse(&a.iter().map(|s| s.to_string()).collect::<Vec<_>>());
        assert_eq!(args(&[]), Some(To::Drive));
        assert_eq!(args(&["--probe"]), Some(To::Probe));
        assert_eq!(args(&["--out", "a.uf2"]), Some(To::File("a.uf2".into())));
        for bad in [
            &["--out"][..],
            &["--out", "--probe"],
            &["--probe", "--out", "a.uf2"],
            &["--out", "a.uf2", "b.uf2"],
            &["--bogus"],
        ] {
            assert_eq!(args(bad), None, "{bad:?}");
        }
    }

    #[test]
    fn a_bad_out_path_is_one_line() {
        let err = write(Path::new("/nonexistent-avp-dir/avp.uf2"), b"").unwrap_err();
        assert!(
            err.starts_with("cannot write /nonexistent-avp-dir/avp.uf2: ") && !err.contains('\n')
        );
    }

    #[test]
    fn only_an_s140_7_board_takes_the_firmware() {
        let info = |sd: &str| {
            format!(
                "UF2 Bootloader 0.6.1\r\nModel: Seeed XIAO nRF52840\r\n{sd}Date: Nov 12 2021\r\n"
            )
        };
        assert!(softdevice_fits(&info("SoftDevice: S140 version 7.3.0\r\n")).is_ok());
        assert!(softdevice_fits(&info("SoftDevice: S140 7.3.0\r\n")).is_ok());
        for other in [
            "SoftDevice: S140 version 6.1.1\r\n",
            "SoftDevice: not found\r\n",
            "",
        ] {
            let err = softdevice_fits(&info(other)).unwrap_err();
            assert!(
                err.contains("linked for S140 7.x") && !err.contains('\n'),
                "{err}"
            );
        }
    }
}

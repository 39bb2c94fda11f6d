//! Durable file operations: what a kill, a crash or a power cut can and cannot leave behind.
//!
//! A write is durable once its data and the directory entry naming it are on disk: the file is
//! fsynced, then the directory that holds it. A file is replaced atomically by writing a
//! temporary file beside it, fsyncing it, renaming it over the old one and fsyncing the
//! directory, so a reader sees the old content or the new one, never a mix or an empty file.
use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};

/// Flush a directory's entries (new, renamed or removed names) to disk.
pub fn sync_dir(dir: &Path) -> std::io::Result<()> {
    File::open(dir)?.sync_all()
}

/// The directory holding `path` (`.` for a bare name).
pub fn parent_dir(path: &Path) -> &Path {
    path.parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."))
}

/// `path` with `suffix` appended to its last component (`a/b` → `a/b.tmp`).
pub fn with_suffix(path: &Path, suffix: &str) -> PathBuf {
    let mut name = path.as_os_str().to_owned();
    name.push(suffix);
    PathBuf::from(name)
}

/// Replace (or create) `path` with `bytes` atomically and durably.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let tmp = with_suffix(path, ".tmp");
    let mut file = File::create(&tmp)?;
    file.write_all(bytes)?;
    file.sync_all()?;
    drop(file);
    std::fs::rename(&tmp, path)?;
    sync_dir(parent_dir(path))
}

/// fsync every file and directory under `dir`, and `dir` itself (for a tree written by a
/// library that does not sync, before it is published by a rename).
pub fn sync_tree(dir: &Path) -> std::io::Result<()> {
    for entry in std::fs::read_dir(dir)? {
        let entry = entry?;
        if entry.file_type()?.is_dir() {
            sync_tree(&entry.path())?;
        } else {
            File::open(entry.path())?.sync_all()?;
        }
    }
    sync_dir(dir)
}

/// Rename `from` to `to` (same file system) and make the new name durable.
pub fn rename(from: &Path, to: &Path) -> std::io::Result<()> {
    std::fs::rename(from, to)?;
    sync_dir(parent_dir(to))?;
    if parent_dir(from) != parent_dir(to) {
        sync_dir(parent_dir(from))?;
    }
    Ok(())
}

/// Remove the directory tree `dir` so that a kill part-way never leaves a damaged tree under
/// its name: it is renamed to `DIR.trash` first, then deleted.
pub fn remove_dir(dir: &Path) -> std::io::Result<()> {
    let trash = with_suffix(dir, ".trash");
    if trash.exists() {
        std::fs::remove_dir_all(&trash)?;
    }
    rename(dir, &trash)?;
    std::fs::remove_dir_all(&trash)
}

/// Publish the complete directory `new` as `dir`, replacing any old `dir` in one atomic step
/// (Linux `renameat2(RENAME_EXCHANGE)`), so that `dir` always names a complete tree, old or
/// new. Where the exchange is not available, the old tree is moved to `DIR.old` first: a kill
/// between the two renames leaves `DIR.old` (complete) and no `dir`. The old tree is deleted.
pub fn replace_dir(new: &Path, dir: &Path) -> std::io::Result<()> {
    if !dir.exists() {
        return rename(new, dir);
    }
    if exchange(new, dir)? {
        sync_dir(parent_dir(dir))?;
        return std::fs::remove_dir_all(new);
    }
    let old = with_suffix(dir, ".old");
    if old.exists() {
        std::fs::remove_dir_all(&old)?;
    }
    rename(dir, &old)?;
    rename(new, dir)?;
    std::fs::remove_dir_all(&old)
}

/// Swap two paths atomically; Ok(false) where the system or file system cannot.
#[cfg(target_os = "linux")]
fn exchange(a: &Path, b: &Path) -> std::io::Result<bool> {
    use std::os::unix::ffi::OsStrExt;
    let c = |p: &Path| {
        std::ffi::CString::new(p.as_os_str().as_bytes())
            .map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidInput, e))
    };
    let (a, b) = (c(a)?, c(b)?);
    // SAFETY: two valid NUL-terminated paths, relative to the working directory.
    let rc = unsafe {
        libc::renameat2(
            libc::AT_FDCWD,
            a.as_ptr(),
            libc::AT_FDCWD,
            b.as_ptr(),
            libc::RENAME_EXCHANGE,
        )
    };
    if rc == 0 {
        return Ok(true);
    }
    let e = std::io::Error::last_os_error();
    match e.raw_os_error() {
        Some(libc::EINVAL) | Some(libc::ENOSYS) | Some(libc::ENOTSUP) => Ok(false),
        _ => Err(e),
    }
}

#[cfg(not(target_os = "linux"))]
fn exchange(_: &Path, _: &Path) -> std::io::Result<bool> {
    Ok(false)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn write_atomic_replaces_and_leaves_no_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("a.json");
        write_atomic(&f, b"one").unwrap();
        write_atomic(&f, b"two").unwrap();
        assert_eq!(std::fs::read(&f).unwrap(), b"two");
        assert!(!with_suffix(&f, ".tmp").exists());
    }

    #[test]
    fn replace_dir_swaps_in_the_new_tree_and_drops_the_old() {
        let dir = tempfile::tempdir().unwrap();
        let (old, new) = (dir.path().join("ckpt"), dir.path().join("ckpt.tmp"));
        for (d, text) in [(&old, "old"), (&new, "new")] {
            std::fs::create_dir(d).unwrap();
            std::fs::write(d.join("f"), text).unwrap();
        }
        replace_dir(&new, &old).unwrap();
        assert_eq!(std::fs::read_to_string(old.join("f")).unwrap(), "new");
        assert!(!new.exists() && !with_suffix(&old, ".old").exists());
    }

    #[test]
    fn remove_dir_leaves_nothing_under_either_name() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path().join("step_1");
        std::fs::create_dir(&d).unwrap();
        std::fs::write(d.join("f"), "x").unwrap();
        remove_dir(&d).unwrap();
        assert!(!d.exists() && !with_suffix(&d, ".trash").exists());
    }
}

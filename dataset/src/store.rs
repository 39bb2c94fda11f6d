//! The zarr store under the replay buffers: zarrs' filesystem store for reading; every write
//! replaces its file atomically (a temporary file under `.avp-tmp/`, fsynced, renamed over the
//! key's file), where zarrs' own store truncates the file and rewrites it in place, so a kill
//! in between left an empty or short chunk. [`DurableStore::sync`] then makes the renames
//! durable (fsyncs the directories they touched): the writer's barrier before it publishes.
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;

use zarrs::filesystem::FilesystemStore;
use zarrs::storage::byte_range::ByteRangeIterator;
use zarrs::storage::{
    store_set_partial_many, AtomicRenameStorageTraits, Bytes, MaybeBytesIterator,
    OffsetBytesIterator, ReadableStorageTraits, StorageError, StoreKey, StorePrefix,
    WritableStorageTraits,
};

use crate::durable;

/// Where writes are staged, inside the store (so the rename stays on one file system).
pub const TMP_DIR: &str = ".avp-tmp";

/// A zarr directory store whose writes are atomic per file; see the module documentation.
pub struct DurableStore {
    root: PathBuf,
    inner: FilesystemStore,
    next_tmp: AtomicU64,
    /// Directories whose entries changed since the last [`sync`](Self::sync).
    dirty: Mutex<BTreeSet<PathBuf>>,
}

impl DurableStore {
    pub fn new(root: &Path) -> std::io::Result<Self> {
        let inner = FilesystemStore::new(root).map_err(std::io::Error::other)?;
        Ok(Self {
            root: root.to_path_buf(),
            inner,
            next_tmp: AtomicU64::new(0),
            dirty: Mutex::new(BTreeSet::new()),
        })
    }

    /// Make every write so far durable: fsync the directories whose entries changed.
    pub fn sync(&self) -> std::io::Result<()> {
        let dirs = std::mem::take(&mut *self.dirty.lock().unwrap_or_else(|e| e.into_inner()));
        dirs.iter().try_for_each(|d| durable::sync_dir(d))
    }

    /// Remove what an interrupted writer left staged.
    pub fn clear_staging(&self) -> std::io::Result<()> {
        match std::fs::remove_dir_all(self.root.join(TMP_DIR)) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(e),
            _ => Ok(()),
        }
    }

    fn touched(&self, path: &Path) {
        let mut dirty = self.dirty.lock().unwrap_or_else(|e| e.into_inner());
        dirty.insert(durable::parent_dir(path).to_path_buf());
    }

    /// Create `dir` and its missing ancestors, recording each parent whose entries changed.
    fn create_dirs(&self, dir: &Path) -> std::io::Result<()> {
        if dir.is_dir() {
            return Ok(());
        }
        self.create_dirs(durable::parent_dir(dir))?;
        std::fs::create_dir(dir).or_else(|e| match e.kind() {
            std::io::ErrorKind::AlreadyExists => Ok(()),
            _ => Err(e),
        })?;
        self.touched(dir);
        Ok(())
    }
}

impl ReadableStorageTraits for DurableStore {
    fn get_partial_many<'a>(
        &'a self,
        key: &StoreKey,
        byte_ranges: ByteRangeIterator<'a>,
    ) -> Result<MaybeBytesIterator<'a>, StorageError> {
        self.inner.get_partial_many(key, byte_ranges)
    }

    fn size_key(&self, key: &StoreKey) -> Result<Option<u64>, StorageError> {
        self.inner.size_key(key)
    }

    fn supports_get_partial(&self) -> bool {
        self.inner.supports_get_partial()
    }
}

impl WritableStorageTraits for DurableStore {
    fn set(&self, key: &StoreKey, value: Bytes) -> Result<(), StorageError> {
        let n = self.next_tmp.fetch_add(1, Ordering::Relaxed);
        let tmp = StoreKey::new(format!("{TMP_DIR}/{}.{n}", std::process::id()))?;
        let path = self.inner.key_to_fspath(key);
        self.create_dirs(durable::parent_dir(&path))?;
        // zarrs' set writes and fsyncs the file; the rename is atomic.
        self.inner.set(&tmp, value)?;
        self.inner.rename(&tmp, key)?;
        self.touched(&path);
        Ok(())
    }

    fn set_partial_many(
        &self,
        key: &StoreKey,
        offset_values: OffsetBytesIterator,
    ) -> Result<(), StorageError> {
        // Read, patch and replace whole: no file is ever written in place.
        store_set_partial_many(self, key, offset_values)
    }

    fn erase(&self, key: &StoreKey) -> Result<(), StorageError> {
        self.inner.erase(key)?;
        self.touched(&self.inner.key_to_fspath(key));
        Ok(())
    }

    fn erase_prefix(&self, prefix: &StorePrefix) -> Result<(), StorageError> {
        self.inner.erase_prefix(prefix)?;
        self.touched(&self.inner.prefix_to_fs_path(prefix));
        Ok(())
    }

    fn supports_set_partial(&self) -> bool {
        false
    }
}

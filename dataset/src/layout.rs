//! What a store may declare: every array's metadata is read and checked (rank, row shape,
//! dtype, sizes) before zarrs opens it, so a hostile or damaged `.zarray` gives a one-line
//! [`DatasetError::Layout`] instead of a panic or a huge allocation. A read allocates at most
//! what the array declares, which is bounded here.
use std::sync::Arc;

use zarrs::array::Array;
use zarrs::metadata::v2::{ArrayMetadataV2, DataTypeMetadataV2};
use zarrs::storage::{ReadableStorageTraits, StoreKey};

use crate::store::DurableStore;
use crate::{zerr, DatasetError};

/// Points per cloud, at most.
pub const MAX_POINTS: usize = 1 << 16;
/// Control steps in a store, at most (about 300 days at 10 Hz).
pub const MAX_STEPS: u64 = 1 << 28;
/// Episodes in a store, at most.
pub const MAX_EPISODES: u64 = 1 << 20;
/// Decoded bytes of one chunk, at most.
pub const MAX_CHUNK_BYTES: u64 = 1 << 28;
/// Bytes one array may declare (rows × row size), at most: the bound on any one read.
pub const MAX_ARRAY_BYTES: u64 = 1 << 34;
/// Bytes of a metadata file (`.zarray`, `.zattrs`, `.zgroup`), at most.
pub const MAX_METADATA_BYTES: u64 = 1 << 26;

/// What an array must look like: dtype (numpy, byte order aside), shape after the time axis,
/// and how many rows it may have.
#[derive(Debug, Clone)]
pub struct Spec<'a> {
    pub dtype: &'a str,
    pub row: &'a [u64],
    pub max_rows: u64,
}

fn layout(array: &str, message: String) -> DatasetError {
    DatasetError::Layout {
        array: array.trim_start_matches('/').to_string(),
        message,
    }
}

/// Refuse a metadata file larger than [`MAX_METADATA_BYTES`] before anything reads it whole.
pub fn check_metadata_size(store: &DurableStore, key: &str) -> Result<(), DatasetError> {
    let k = StoreKey::new(key.trim_start_matches('/')).map_err(zerr)?;
    match store.size_key(&k).map_err(zerr)? {
        Some(n) if n > MAX_METADATA_BYTES => Err(layout(
            key,
            format!("{n} bytes of metadata, at most {MAX_METADATA_BYTES} accepted"),
        )),
        _ => Ok(()),
    }
}

/// The array's v2 metadata, or None when the store has no array there.
pub fn read_metadata(
    store: &DurableStore,
    path: &str,
) -> Result<Option<ArrayMetadataV2>, DatasetError> {
    let key = format!("{}/.zarray", path.trim_start_matches('/'));
    check_metadata_size(store, &key)?;
    let Some(bytes) = store
        .get(&StoreKey::new(key).map_err(zerr)?)
        .map_err(zerr)?
    else {
        return Ok(None);
    };
    serde_json::from_slice(&bytes)
        .map(Some)
        .map_err(|e| layout(path, format!("unreadable .zarray: {e}")))
}

/// numpy dtype without its byte-order mark (`<f4` → `f4`; zarrs converts the byte order).
fn dtype_kind(dtype: &str) -> &str {
    dtype.trim_start_matches(['<', '>', '|', '='])
}

/// Check `meta` against `spec`; see the module documentation.
pub fn check(path: &str, meta: &ArrayMetadataV2, spec: &Spec<'_>) -> Result<(), DatasetError> {
    let shape: &[u64] = &meta.shape;
    let rank = spec.row.len() + 1;
    if shape.len() != rank {
        return Err(layout(
            path,
            format!(
                "rank {} (shape {shape:?}), expected {rank} with time first",
                shape.len()
            ),
        ));
    }
    if shape[1..] != *spec.row {
        return Err(layout(
            path,
            format!("rows of shape {:?}, expected {:?}", &shape[1..], spec.row),
        ));
    }
    let dtype = match &meta.dtype {
        DataTypeMetadataV2::Simple(s) => s.as_str(),
        DataTypeMetadataV2::Structured(_) => "structured",
    };
    if dtype_kind(dtype) != dtype_kind(spec.dtype) {
        return Err(layout(
            path,
            format!("dtype {dtype}, expected {}", spec.dtype),
        ));
    }
    if shape[0] > spec.max_rows {
        return Err(layout(
            path,
            format!("{} rows, at most {} accepted", shape[0], spec.max_rows),
        ));
    }
    let item: u64 = dtype_kind(spec.dtype)[1..].parse().unwrap_or(8);
    let bytes = |dims: &[u64]| {
        dims.iter()
            .try_fold(item, |acc, &d| acc.checked_mul(d))
            .unwrap_or(u64::MAX)
    };
    let chunks: Vec<u64> = meta.chunks.iter().map(|c| c.get()).collect();
    if chunks.len() != rank {
        return Err(layout(
            path,
            format!("chunks {chunks:?} do not match rank {rank}"),
        ));
    }
    let chunk_bytes = bytes(&chunks);
    if chunk_bytes > MAX_CHUNK_BYTES {
        return Err(layout(
            path,
            format!(
                "chunks {chunks:?} hold {chunk_bytes} bytes, at most {MAX_CHUNK_BYTES} accepted"
            ),
        ));
    }
    let array_bytes = bytes(shape);
    if array_bytes > MAX_ARRAY_BYTES {
        return Err(layout(
            path,
            format!("declares {array_bytes} bytes, at most {MAX_ARRAY_BYTES} accepted"),
        ));
    }
    Ok(())
}

/// Open the array at `path` after checking its metadata against `spec`.
pub fn open_checked(
    store: &Arc<DurableStore>,
    path: &str,
    spec: &Spec<'_>,
) -> Result<Array<DurableStore>, DatasetError> {
    let meta =
        read_metadata(store, path)?.ok_or_else(|| DatasetError::MissingArray(path.to_string()))?;
    check(path, &meta, spec)?;
    check_metadata_size(store, &format!("{path}/.zattrs"))?;
    Array::open(store.clone(), path).map_err(zerr)
}

//! avp-dataset: replay buffers, reader and writer of the Zarr v2 Diffusion-Policy / DP3 layout
//! (the root ARCHITECTURE.md, "Contracts"), so the Python tooling of those projects reads what we
//! write; and [`durable`], the crash-safe file operations under them (and under checkpoints).
//! No libtorch: whatever reads or writes a dataset (`avp record`, `avp-hil collect`, training)
//! depends on this crate alone for it.
//!
//! ```text
//! PATH.zarr/
//!   .zgroup  .zattrs            {"avp_format": 1, "n_points": N, "control_rate_hz": 10, ...}
//!   data/point_cloud  (T, N, 3)  float32   robot base frame, metres
//!   data/state        (T, 10)    float32   position (3), 6-D rotation, gripper
//!   data/action       (T, 10)    float32   commanded target, same layout
//!   data/audio_mel    (T, 10, 64) uint8    the ten quantised wire frames of the step
//!   data/onset        (T, 10)    uint8
//!   data/onset_strength (T, 10)  float32
//!   meta/episode_ends (E,)       int64     cumulative exclusive ends
//!   meta/episode_seed (E,)       uint64
//!   meta/episode_outcome (E,)    float64   the episode's headline score (lower is better)
//!   meta/.zattrs                 {"episode_task": [...], "episode_container": [...]}
//! ```
//! Every array is chunked along time and compressed with zstd (numcodecs' `Zstd`, which
//! Python's zarr reads without extra configuration).
//!
//! # Crash safety
//!
//! A store at `PATH` is always complete: the writer works in `PATH.partial` and renames it to
//! `PATH` in [`ReplayBufferWriter::finish`]. Inside the partial store, a kill, crash or power
//! cut at any moment loses at most the episode being appended:
//!
//! - **No file is rewritten in place.** Chunks span episodes (zarr v2 chunks are a regular
//!   grid), so appending rewrites the chunk that holds the previous episode's last rows.
//!   zarrs' filesystem store truncates and rewrites such a file, and a kill in between left an
//!   empty chunk and a store that could not be opened. Our store (`store::DurableStore`)
//!   writes each file as a new one under `.avp-tmp/`, fsyncs it and renames it over the old:
//!   every chunk and metadata file is its old version or its new one.
//! - **An episode is published by one atomic step, after its data is durable.** The published
//!   length of `meta/episode_ends` (its `.zarray` shape) is the single source of truth. An
//!   append writes (1) every chunk, including the new slot of `episode_ends`, all beyond the
//!   published shapes, then fsyncs their directories; (2) the grown `.zarray` shapes of the
//!   data and per-episode arrays and the task names, fsync; (3) `meta/episode_ends/.zarray`,
//!   fsync: the episode exists from that rename on. Readers use the published ends;
//!   [`ReplayBufferWriter::resume`] cuts every array back to them.
//! - A new store's skeleton is built in `PATH.partial.new` and renamed to `PATH.partial`
//!   once complete, so a partial store always opens.
//!
//! Between steps (2) and (3) the data arrays may hold more rows than the published ends (a
//! store in the middle of an append): our reader accepts that, Diffusion Policy's
//! `ReplayBuffer`, which asserts equal lengths, does not; a resumed or finished store has
//! them equal again. Why not a chunk per episode: zarr v2 has no variable chunking, and one
//! row per chunk would mean a file per step and array.
//!
//! # Bounds
//!
//! A store is input: every array's rank, row shape and dtype are checked before it is
//! opened, and its declared size is bounded ([`MAX_POINTS`], [`MAX_STEPS`], [`MAX_EPISODES`],
//! [`MAX_CHUNK_BYTES`], [`MAX_ARRAY_BYTES`], [`MAX_METADATA_BYTES`]); a violation is a
//! one-line [`DatasetError::Layout`]. No read allocates more than [`MAX_ARRAY_BYTES`].
//!
//! ```no_run
//! use avp_dataset::{Episode, EpisodeMeta, ReplayBuffer, ReplayBufferWriter, Step};
//! # fn main() -> Result<(), avp_dataset::DatasetError> {
//! let n_points = 1024;
//! let mut writer = ReplayBufferWriter::create("pour.zarr", n_points)?;
//! let mut episode = Episode::new(n_points);
//! let (cloud, state, action) = (vec![0.0; n_points * 3], [0.0; 10], [0.0; 10]);
//! let (mel, onset, strength) = ([0u8; 640], [0u8; 10], [0.0f32; 10]);
//! episode.push(&Step {
//!     point_cloud: &cloud, state: &state, action: &action,
//!     audio_mel: &mel, onset: &onset, onset_strength: &strength,
//! })?;
//! let meta = EpisodeMeta { task: "pour".into(), container: "cup_i".into(), seed: 7, outcome: 0.018 };
//! writer.append_episode(&episode, &meta)?;
//! writer.finish()?; // `pour.zarr` appears only now
//!
//! let buffer = ReplayBuffer::open("pour.zarr")?;
//! assert_eq!(buffer.n_episodes(), 1);
//! let states = buffer.read_state(buffer.episode_range(0).unwrap())?;
//! # let _ = states; Ok(()) }
//! ```
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde_json::{json, Value};
use sha2::{Digest, Sha256};
use zarrs::array::{Array, ArrayMetadata, ArrayMetadataV2, Element, ElementOwned};
use zarrs::group::Group;
use zarrs::metadata::v2::GroupMetadataV2;
use zarrs::metadata::GroupMetadata;

use store::DurableStore;

pub mod durable;
mod layout;
mod store;

pub use layout::{
    MAX_ARRAY_BYTES, MAX_CHUNK_BYTES, MAX_EPISODES, MAX_METADATA_BYTES, MAX_POINTS, MAX_STEPS,
};

/// Robot state and action width: position 3, 6-D rotation, gripper (`avp_protocol::layout`).
pub const STATE_DIM: usize = avp_protocol::layout::STATE_DIM;
/// Action width (same layout as the state).
pub const ACTION_DIM: usize = avp_protocol::layout::STATE_DIM;
/// Wire frames (10 ms hops) received during one 100 ms control step.
pub const FRAMES_PER_STEP: usize = 10;
/// Mel bands per wire frame.
pub const N_MELS: usize = 64;
/// Control rate of every dataset, Hz.
pub const CONTROL_RATE_HZ: f64 = 10.0;
/// Version of our additions to the layout, recorded in the root attributes.
pub const FORMAT_VERSION: u64 = 1;

/// What can go wrong reading or writing a replay buffer.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("{0}: already exists")]
    Exists(PathBuf),
    #[error("{0}: no replay buffer there")]
    NotFound(PathBuf),
    #[error("{path}: {message}")]
    Io { path: PathBuf, message: String },
    #[error("zarr: {0}")]
    Zarr(String),
    #[error("array `{0}` is missing from the store")]
    MissingArray(String),
    #[error("`{name}` has {got} values for {steps} steps, expected {expected}")]
    BadLength {
        name: &'static str,
        got: usize,
        steps: usize,
        expected: usize,
    },
    #[error("inconsistent store: {0}")]
    Inconsistent(String),
    #[error("non-finite value in `{0}`")]
    NonFinite(&'static str),
    #[error("empty episode")]
    EmptyEpisode,
    #[error("`{array}`: {message}")]
    Layout { array: String, message: String },
}

impl DatasetError {
    /// Whether the store or the request is at fault (exit code 2) rather than the system.
    pub fn is_bad_input(&self) -> bool {
        !matches!(self, DatasetError::Io { .. } | DatasetError::Zarr(_))
    }
}

fn io_err(path: &Path, e: impl std::fmt::Display) -> DatasetError {
    DatasetError::Io {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

fn zerr(e: impl std::fmt::Display) -> DatasetError {
    DatasetError::Zarr(e.to_string())
}

/// One control step, borrowed from the caller's buffers (widths are checked on push).
#[derive(Debug, Clone, Copy)]
pub struct Step<'a> {
    /// N×3 points, row-major.
    pub point_cloud: &'a [f32],
    /// [`STATE_DIM`] values.
    pub state: &'a [f32],
    /// [`ACTION_DIM`] values.
    pub action: &'a [f32],
    /// [`FRAMES_PER_STEP`]×[`N_MELS`] quantised mel values, as on the wire.
    pub audio_mel: &'a [u8],
    /// [`FRAMES_PER_STEP`] onset flags.
    pub onset: &'a [u8],
    /// [`FRAMES_PER_STEP`] onset strengths.
    pub onset_strength: &'a [f32],
}

/// The arrays of one episode (or of several concatenated), row-major, time first.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Episode {
    pub n_points: usize,
    pub point_cloud: Vec<f32>,
    pub state: Vec<f32>,
    pub action: Vec<f32>,
    pub audio_mel: Vec<u8>,
    pub onset: Vec<u8>,
    pub onset_strength: Vec<f32>,
}

/// Per-episode facts recorded under `meta/`.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeMeta {
    /// Task name, e.g. `pour` or `cabinet`.
    pub task: String,
    /// Container (or cabinet) variant, e.g. `cup_i`.
    pub container: String,
    /// Seed of the simulated episode (0 for real ones).
    pub seed: u64,
    /// The episode's headline score, lower is better (pouring in m: the final air column, or
    /// for a failure more than any unspilled pour; the cabinet's S, failures penalised).
    pub outcome: f64,
}

fn check_len(
    name: &'static str,
    got: usize,
    expected: usize,
    steps: usize,
) -> Result<(), DatasetError> {
    if got == expected {
        Ok(())
    } else {
        Err(DatasetError::BadLength {
            name,
            got,
            steps,
            expected,
        })
    }
}

fn check_finite(name: &'static str, values: &[f32]) -> Result<(), DatasetError> {
    if values.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(DatasetError::NonFinite(name))
    }
}

impl Episode {
    /// An empty episode whose clouds have `n_points` points.
    pub fn new(n_points: usize) -> Self {
        Self {
            n_points,
            ..Default::default()
        }
    }

    /// Number of control steps.
    pub fn len(&self) -> usize {
        self.state.len() / STATE_DIM
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Append one step; widths are checked so a wrong-sized buffer never shifts later rows.
    pub fn push(&mut self, step: &Step<'_>) -> Result<(), DatasetError> {
        check_len("point_cloud", step.point_cloud.len(), self.n_points * 3, 1)?;
        check_len("state", step.state.len(), STATE_DIM, 1)?;
        check_len("action", step.action.len(), ACTION_DIM, 1)?;
        check_len(
            "audio_mel",
            step.audio_mel.len(),
            FRAMES_PER_STEP * N_MELS,
            1,
        )?;
        check_len("onset", step.onset.len(), FRAMES_PER_STEP, 1)?;
        check_len(
            "onset_strength",
            step.onset_strength.len(),
            FRAMES_PER_STEP,
            1,
        )?;
        self.point_cloud.extend_from_slice(step.point_cloud);
        self.state.extend_from_slice(step.state);
        self.action.extend_from_slice(step.action);
        self.audio_mel.extend_from_slice(step.audio_mel);
        self.onset.extend_from_slice(step.onset);
        self.onset_strength.extend_from_slice(step.onset_strength);
        Ok(())
    }

    /// Every array has `len()` rows of the right width and the floats are finite.
    pub fn validate(&self) -> Result<(), DatasetError> {
        let t = self.len();
        check_len("state", self.state.len(), t * STATE_DIM, t)?;
        check_len(
            "point_cloud",
            self.point_cloud.len(),
            t * self.n_points * 3,
            t,
        )?;
        check_len("action", self.action.len(), t * ACTION_DIM, t)?;
        check_len(
            "audio_mel",
            self.audio_mel.len(),
            t * FRAMES_PER_STEP * N_MELS,
            t,
        )?;
        check_len("onset", self.onset.len(), t * FRAMES_PER_STEP, t)?;
        check_len(
            "onset_strength",
            self.onset_strength.len(),
            t * FRAMES_PER_STEP,
            t,
        )?;
        check_finite("point_cloud", &self.point_cloud)?;
        check_finite("state", &self.state)?;
        check_finite("action", &self.action)?;
        check_finite("onset_strength", &self.onset_strength)
    }
}

/// The `data/` arrays: name, numpy dtype, row shape (after the time axis).
fn data_arrays(n_points: usize) -> [(&'static str, &'static str, Vec<u64>); 6] {
    let f = FRAMES_PER_STEP as u64;
    [
        ("point_cloud", "<f4", vec![n_points as u64, 3]),
        ("state", "<f4", vec![STATE_DIM as u64]),
        ("action", "<f4", vec![ACTION_DIM as u64]),
        ("audio_mel", "|u1", vec![f, N_MELS as u64]),
        ("onset", "|u1", vec![f]),
        ("onset_strength", "<f4", vec![f]),
    ]
}

/// The per-episode arrays of `meta/`: name, numpy dtype.
const META_ARRAYS: [(&str, &str); 3] = [
    ("episode_ends", "<i8"),
    ("episode_seed", "<u8"),
    ("episode_outcome", "<f8"),
];

/// Rows per chunk: about 1 MiB per chunk, at least 16 and at most 1024 rows.
fn time_chunk(row_bytes: u64) -> u64 {
    ((1 << 20) / row_bytes.max(1)).clamp(16, 1024)
}

fn v2_metadata(dtype: &str, row: &[u64]) -> Result<ArrayMetadata, DatasetError> {
    let row_bytes = row.iter().product::<u64>() * item_bytes(dtype);
    let mut shape = vec![0u64];
    shape.extend_from_slice(row);
    let mut chunks = vec![time_chunk(row_bytes)];
    chunks.extend_from_slice(row);
    let fill = if dtype.contains('f') {
        json!(0.0)
    } else {
        json!(0)
    };
    let meta: ArrayMetadataV2 = serde_json::from_value(json!({
        "zarr_format": 2,
        "shape": shape,
        "chunks": chunks,
        "dtype": dtype,
        "compressor": {"id": "zstd", "level": 3},
        "fill_value": fill,
        "order": "C",
        "filters": null,
    }))
    .map_err(zerr)?;
    Ok(ArrayMetadata::V2(meta))
}

fn item_bytes(dtype: &str) -> u64 {
    dtype[2..].parse().unwrap_or(1)
}

type Store = DurableStore;

fn open_store(path: &Path) -> Result<Arc<Store>, DatasetError> {
    DurableStore::new(path)
        .map(Arc::new)
        .map_err(|e| io_err(path, e))
}

fn sync(store: &Store, path: &Path) -> Result<(), DatasetError> {
    store.sync().map_err(|e| io_err(path, e))
}

fn create_group(
    store: &Arc<Store>,
    path: &str,
    attributes: serde_json::Map<String, Value>,
) -> Result<(), DatasetError> {
    let mut meta = GroupMetadataV2::new();
    meta.attributes = attributes;
    let group =
        Group::new_with_metadata(store.clone(), path, GroupMetadata::V2(meta)).map_err(zerr)?;
    group.store_metadata().map_err(zerr)
}

fn open_group(store: &Arc<Store>, path: &str) -> Result<Group<Store>, DatasetError> {
    layout::check_metadata_size(store, &format!("{path}/.zattrs"))?;
    Group::open(store.clone(), path).map_err(zerr)
}

fn create_array(
    store: &Arc<Store>,
    path: &str,
    dtype: &str,
    row: &[u64],
) -> Result<(), DatasetError> {
    let array =
        Array::new_with_metadata(store.clone(), path, v2_metadata(dtype, row)?).map_err(zerr)?;
    array.store_metadata().map_err(zerr)
}

/// A data array of the layout, checked (see [`layout`]); None when the store lacks it.
fn open_data(
    store: &Arc<Store>,
    name: &str,
    dtype: &str,
    row: &[u64],
) -> Result<Option<Array<Store>>, DatasetError> {
    let spec = layout::Spec {
        dtype,
        row,
        max_rows: MAX_STEPS,
    };
    match layout::open_checked(store, &format!("/data/{name}"), &spec) {
        Ok(a) => Ok(Some(a)),
        Err(DatasetError::MissingArray(_)) => Ok(None),
        Err(e) => Err(e),
    }
}

/// A per-episode array of `meta/`, checked.
fn open_meta(store: &Arc<Store>, name: &str) -> Result<Array<Store>, DatasetError> {
    let (_, dtype) = META_ARRAYS
        .iter()
        .find(|(n, _)| *n == name)
        .ok_or_else(|| DatasetError::MissingArray(name.to_string()))?;
    let spec = layout::Spec {
        dtype,
        row: &[],
        max_rows: MAX_EPISODES,
    };
    layout::open_checked(store, &format!("/meta/{name}"), &spec)
}

/// Points per cloud that `data/point_cloud` declares (None without point clouds).
fn declared_points(store: &Store) -> Result<Option<usize>, DatasetError> {
    let Some(meta) = layout::read_metadata(store, "/data/point_cloud")? else {
        return Ok(None);
    };
    match meta.shape[..] {
        [_, n, 3] if (1..=MAX_POINTS as u64).contains(&n) => Ok(Some(n as usize)),
        _ => Err(DatasetError::Layout {
            array: "data/point_cloud".into(),
            message: format!(
                "shape {:?}, expected (T, N, 3) with 1 ≤ N ≤ {MAX_POINTS}",
                meta.shape
            ),
        }),
    }
}

/// Every data array the store has, checked against the layout for `n_points`, each at least
/// `steps` rows long.
fn open_data_arrays(
    store: &Arc<Store>,
    n_points: usize,
    steps: u64,
) -> Result<Vec<(&'static str, Array<Store>)>, DatasetError> {
    let mut arrays = Vec::new();
    for (name, dtype, row) in data_arrays(n_points) {
        let Some(array) = open_data(store, name, dtype, &row)? else {
            continue;
        };
        if rows(&array) < steps {
            return Err(DatasetError::Inconsistent(format!(
                "data/{name} has {} rows, episode_ends says {steps}",
                rows(&array)
            )));
        }
        arrays.push((name, array));
    }
    Ok(arrays)
}

/// Rows of a checked array (its rank is at least 1).
fn rows(array: &Array<Store>) -> u64 {
    array.shape()[0]
}

fn row_len(array: &Array<Store>) -> u64 {
    array.shape()[1..].iter().product()
}

fn rows_subset(array: &Array<Store>, rows: Range<u64>) -> Vec<Range<u64>> {
    let mut subset = vec![rows];
    subset.extend(array.shape()[1..].iter().map(|&n| 0..n));
    subset
}

/// Write `values` as new rows after the array's end, leaving its stored shape (the rows a
/// reader sees) as it was: [`store_rows`] publishes them.
fn write_rows<T: Element>(array: &mut Array<Store>, values: &[T]) -> Result<(), DatasetError> {
    let start = rows(array);
    let n = values.len() as u64 / row_len(array).max(1);
    resize(array, start + n)?;
    let subset = rows_subset(array, start..start + n);
    array.store_array_subset(&subset, values).map_err(zerr)
}

fn resize(array: &mut Array<Store>, rows: u64) -> Result<(), DatasetError> {
    let mut shape = array.shape().to_vec();
    shape[0] = rows;
    array.set_shape(shape).map_err(zerr)?;
    Ok(())
}

/// Publish the array's current shape.
fn store_rows(array: &Array<Store>) -> Result<(), DatasetError> {
    array.store_metadata().map_err(zerr)
}

/// Cut the array back to `n` rows (a no-op when it has them).
fn truncate(array: &mut Array<Store>, n: u64) -> Result<(), DatasetError> {
    if rows(array) == n {
        return Ok(());
    }
    resize(array, n)?;
    store_rows(array)
}

fn read_rows<T: ElementOwned>(
    array: &Array<Store>,
    rows: Range<u64>,
) -> Result<Vec<T>, DatasetError> {
    if rows.end > self::rows(array) || rows.start > rows.end {
        return Err(DatasetError::Inconsistent(format!(
            "rows {rows:?} outside an array of {} rows",
            self::rows(array)
        )));
    }
    let subset = rows_subset(array, rows);
    array.retrieve_array_subset::<Vec<T>>(&subset).map_err(zerr)
}

/// The published episode ends, checked to increase.
fn read_ends(ends: &Array<Store>) -> Result<Vec<i64>, DatasetError> {
    let values: Vec<i64> = read_rows(ends, 0..rows(ends))?;
    let mut previous = 0i64;
    for &end in &values {
        if end <= previous {
            return Err(DatasetError::Inconsistent(format!(
                "episode_ends not increasing at {end}"
            )));
        }
        previous = end;
    }
    Ok(values)
}

fn string_list(attributes: &serde_json::Map<String, Value>, key: &str) -> Option<Vec<String>> {
    attributes
        .get(key)?
        .as_array()?
        .iter()
        .map(|v| v.as_str().map(str::to_string))
        .collect()
}

/// The per-episode records of the first `n` episodes.
fn read_metas(store: &Arc<Store>, n: usize) -> Result<Vec<EpisodeMeta>, DatasetError> {
    let group = open_group(store, "/meta")?;
    let names = |key: &str| match string_list(group.attributes(), key) {
        None => Err(DatasetError::MissingArray(format!("meta {key}"))),
        Some(l) if l.len() < n => Err(DatasetError::Inconsistent(format!(
            "fewer {key} names than episodes"
        ))),
        Some(l) => Ok(l),
    };
    let (tasks, containers) = (names("episode_task")?, names("episode_container")?);
    let seeds: Vec<u64> = read_rows(&open_meta(store, "episode_seed")?, 0..n as u64)?;
    let outcomes: Vec<f64> = read_rows(&open_meta(store, "episode_outcome")?, 0..n as u64)?;
    Ok((0..n)
        .map(|i| EpisodeMeta {
            task: tasks[i].clone(),
            container: containers[i].clone(),
            seed: seeds[i],
            outcome: outcomes[i],
        })
        .collect())
}

/// The per-episode arrays of `meta/`.
struct MetaArrays {
    ends: Array<Store>,
    seed: Array<Store>,
    outcome: Array<Store>,
}

impl MetaArrays {
    fn open(store: &Arc<Store>) -> Result<Self, DatasetError> {
        Ok(Self {
            ends: open_meta(store, "episode_ends")?,
            seed: open_meta(store, "episode_seed")?,
            outcome: open_meta(store, "episode_outcome")?,
        })
    }
}

/// Writes a replay buffer episode by episode; see the module documentation.
pub struct ReplayBufferWriter {
    final_path: PathBuf,
    partial_path: PathBuf,
    store: Arc<Store>,
    n_points: usize,
    data: Vec<Array<Store>>,
    meta: MetaArrays,
    ends: Vec<i64>,
    metas: Vec<EpisodeMeta>,
}

fn partial_path(path: &Path) -> PathBuf {
    durable::with_suffix(path, ".partial")
}

/// Build an empty store in `dir` (which must not exist) and make it durable.
fn write_skeleton(dir: &Path, n_points: usize) -> Result<(), DatasetError> {
    std::fs::create_dir_all(dir).map_err(|e| io_err(dir, e))?;
    let store = open_store(dir)?;
    let root_attrs = json!({
        "avp_format": FORMAT_VERSION,
        "n_points": n_points,
        "control_rate_hz": CONTROL_RATE_HZ,
        "frames_per_step": FRAMES_PER_STEP,
        "n_mels": N_MELS,
    });
    let object = |v: Value| v.as_object().cloned().unwrap_or_default();
    create_group(&store, "/", object(root_attrs))?;
    create_group(&store, "/data", Default::default())?;
    let meta_attrs = json!({"episode_task": [], "episode_container": []});
    create_group(&store, "/meta", object(meta_attrs))?;
    for (name, dtype, row) in data_arrays(n_points) {
        create_array(&store, &format!("/data/{name}"), dtype, &row)?;
    }
    for (name, dtype) in META_ARRAYS {
        create_array(&store, &format!("/meta/{name}"), dtype, &[])?;
    }
    sync(&store, dir)?;
    durable::sync_dir(dir).map_err(|e| io_err(dir, e))
}

impl ReplayBufferWriter {
    /// Start a new store that will appear at `path` on [`finish`](Self::finish). Fails if `path`
    /// or an unfinished `path.partial` exists (use [`resume`](Self::resume) for the latter).
    pub fn create(path: impl AsRef<Path>, n_points: usize) -> Result<Self, DatasetError> {
        let final_path = path.as_ref().to_path_buf();
        if !(1..=MAX_POINTS).contains(&n_points) {
            return Err(DatasetError::Layout {
                array: "data/point_cloud".into(),
                message: format!("{n_points} points per cloud, expected 1 to {MAX_POINTS}"),
            });
        }
        let partial = partial_path(&final_path);
        for p in [&final_path, &partial] {
            if p.exists() {
                return Err(DatasetError::Exists(p.clone()));
            }
        }
        // A skeleton left by a create that was killed is ours to replace.
        let staging = durable::with_suffix(&partial, ".new");
        if staging.exists() {
            std::fs::remove_dir_all(&staging).map_err(|e| io_err(&staging, e))?;
        }
        write_skeleton(&staging, n_points)?;
        durable::rename(&staging, &partial).map_err(|e| io_err(&partial, e))?;
        Self::resume(final_path)
    }

    /// Continue an interrupted write of `path` (i.e. `path.partial`): the published episodes
    /// are kept, every array is cut back to them (dropping what an unfinished append wrote).
    pub fn resume(path: impl AsRef<Path>) -> Result<Self, DatasetError> {
        let final_path = path.as_ref().to_path_buf();
        let partial = partial_path(&final_path);
        if !partial.join(".zgroup").is_file() {
            return Err(DatasetError::NotFound(partial));
        }
        let store = open_store(&partial)?;
        store.clear_staging().map_err(|e| io_err(&partial, e))?;
        let root = open_group(&store, "/")?;
        let n_points = root
            .attributes()
            .get("n_points")
            .and_then(Value::as_u64)
            .filter(|n| (1..=MAX_POINTS as u64).contains(n))
            .ok_or_else(|| {
                DatasetError::Inconsistent(format!(
                    "root attribute n_points missing or not in 1..={MAX_POINTS}"
                ))
            })? as usize;
        let mut meta = MetaArrays::open(&store)?;
        let ends = read_ends(&meta.ends)?;
        let n = ends.len();
        let metas = read_metas(&store, n)?;
        let steps = ends.last().copied().unwrap_or(0) as u64;
        let mut data = Vec::new();
        for (name, mut array) in open_data_arrays(&store, n_points, steps)? {
            truncate(&mut array, steps)?;
            data.push((name, array));
        }
        if data.len() != data_arrays(n_points).len() {
            return Err(DatasetError::MissingArray("a data/ array".into()));
        }
        for array in [&mut meta.seed, &mut meta.outcome] {
            truncate(array, n as u64)?;
        }
        let writer = Self {
            final_path,
            partial_path: partial,
            store,
            n_points,
            data: data.into_iter().map(|(_, a)| a).collect(),
            meta,
            ends,
            metas,
        };
        writer.store_meta_attributes()?;
        sync(&writer.store, &writer.partial_path)?;
        Ok(writer)
    }

    /// Episodes written so far.
    pub fn n_episodes(&self) -> usize {
        self.ends.len()
    }

    /// Points per cloud of this store.
    pub fn n_points(&self) -> usize {
        self.n_points
    }

    fn store_meta_attributes(&self) -> Result<(), DatasetError> {
        let names =
            |f: fn(&EpisodeMeta) -> &str| json!(self.metas.iter().map(f).collect::<Vec<_>>());
        let mut attrs = serde_json::Map::new();
        attrs.insert("episode_task".into(), names(|m| &m.task));
        attrs.insert("episode_container".into(), names(|m| &m.container));
        create_group(&self.store, "/meta", attrs)
    }

    /// Append one complete episode; when this returns Ok the episode is durable in the partial
    /// store (a later [`resume`](Self::resume) keeps it). See the module documentation for the
    /// order of the writes.
    pub fn append_episode(
        &mut self,
        episode: &Episode,
        meta: &EpisodeMeta,
    ) -> Result<(), DatasetError> {
        if episode.is_empty() {
            return Err(DatasetError::EmptyEpisode);
        }
        if episode.n_points != self.n_points {
            return Err(DatasetError::BadLength {
                name: "point_cloud",
                got: episode.n_points,
                steps: episode.len(),
                expected: self.n_points,
            });
        }
        episode.validate()?;
        let end = self.ends.last().copied().unwrap_or(0) + episode.len() as i64;
        // (1) New rows, beyond every published shape.
        write_rows(&mut self.data[0], &episode.point_cloud)?;
        write_rows(&mut self.data[1], &episode.state)?;
        write_rows(&mut self.data[2], &episode.action)?;
        write_rows(&mut self.data[3], &episode.audio_mel)?;
        write_rows(&mut self.data[4], &episode.onset)?;
        write_rows(&mut self.data[5], &episode.onset_strength)?;
        write_rows(&mut self.meta.seed, &[meta.seed])?;
        write_rows(&mut self.meta.outcome, &[meta.outcome])?;
        write_rows(&mut self.meta.ends, &[end])?;
        sync(&self.store, &self.partial_path)?;
        // (2) The grown shapes and names, still unpublished: episode_ends says where to stop.
        for array in self
            .data
            .iter()
            .chain([&self.meta.seed, &self.meta.outcome])
        {
            store_rows(array)?;
        }
        self.metas.push(meta.clone());
        self.store_meta_attributes()?;
        sync(&self.store, &self.partial_path)?;
        // (3) Publish: one rename.
        store_rows(&self.meta.ends)?;
        sync(&self.store, &self.partial_path)?;
        self.ends.push(end);
        Ok(())
    }

    /// Publish the store at its final path (an atomic rename) and return that path.
    pub fn finish(self) -> Result<PathBuf, DatasetError> {
        if self.final_path.exists() {
            return Err(DatasetError::Exists(self.final_path));
        }
        self.store
            .clear_staging()
            .map_err(|e| io_err(&self.partial_path, e))?;
        durable::rename(&self.partial_path, &self.final_path)
            .map_err(|e| io_err(&self.final_path, e))?;
        Ok(self.final_path)
    }
}

/// A replay buffer opened for reading (ours, or a DP3 / Diffusion-Policy store: arrays or
/// per-episode records that a store lacks give [`DatasetError::MissingArray`] when read; arrays
/// it has must have our layout).
pub struct ReplayBuffer {
    path: PathBuf,
    n_points: usize,
    ends: Vec<usize>,
    metas: Option<Vec<EpisodeMeta>>,
    data: Vec<(&'static str, Array<Store>)>,
}

impl ReplayBuffer {
    /// Open the store at `path` and check its layout and that its episode ends are consistent
    /// with its data.
    pub fn open(path: impl AsRef<Path>) -> Result<Self, DatasetError> {
        let path = path.as_ref().to_path_buf();
        if !path.join(".zgroup").is_file() {
            return Err(DatasetError::NotFound(path));
        }
        let store = open_store(&path)?;
        let ends: Vec<usize> = read_ends(&open_meta(&store, "episode_ends")?)?
            .into_iter()
            .map(|e| e as usize)
            .collect();
        let steps = ends.last().copied().unwrap_or(0) as u64;
        let n_points = declared_points(&store)?;
        let data = open_data_arrays(&store, n_points.unwrap_or(1), steps)?;
        if !data.iter().any(|(name, _)| *name == "state") {
            return Err(DatasetError::MissingArray("/data/state".into()));
        }
        // A foreign store may lack our per-episode records; damaged ones are an error.
        let metas = match read_metas(&store, ends.len()) {
            Ok(m) => Some(m),
            Err(DatasetError::MissingArray(_)) => None,
            Err(e) => return Err(e),
        };
        Ok(Self {
            path,
            n_points: n_points.unwrap_or(0),
            ends,
            metas,
            data,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn n_episodes(&self) -> usize {
        self.ends.len()
    }

    /// Total control steps over all episodes.
    pub fn n_steps(&self) -> usize {
        self.ends.last().copied().unwrap_or(0)
    }

    /// Points per cloud (0 when the store has no point clouds).
    pub fn n_points(&self) -> usize {
        self.n_points
    }

    /// Cumulative exclusive episode ends, as stored.
    pub fn episode_ends(&self) -> &[usize] {
        &self.ends
    }

    /// Rows of episode `i`.
    pub fn episode_range(&self, i: usize) -> Option<Range<usize>> {
        let end = *self.ends.get(i)?;
        let start = if i == 0 { 0 } else { self.ends[i - 1] };
        Some(start..end)
    }

    /// Per-episode records of episode `i` (None for stores written without them).
    pub fn episode_meta(&self, i: usize) -> Option<&EpisodeMeta> {
        self.metas.as_ref()?.get(i)
    }

    fn read<T: ElementOwned>(
        &self,
        name: &str,
        rows: Range<usize>,
    ) -> Result<Vec<T>, DatasetError> {
        let (_, array) = self
            .data
            .iter()
            .find(|(n, _)| *n == name)
            .ok_or_else(|| DatasetError::MissingArray(format!("/data/{name}")))?;
        read_rows(array, rows.start as u64..rows.end as u64)
    }

    /// `rows`×N×3 points.
    pub fn read_point_cloud(&self, rows: Range<usize>) -> Result<Vec<f32>, DatasetError> {
        self.read("point_cloud", rows)
    }
    /// `rows`×[`STATE_DIM`].
    pub fn read_state(&self, rows: Range<usize>) -> Result<Vec<f32>, DatasetError> {
        self.read("state", rows)
    }
    /// `rows`×[`ACTION_DIM`].
    pub fn read_action(&self, rows: Range<usize>) -> Result<Vec<f32>, DatasetError> {
        self.read("action", rows)
    }
    /// `rows`×[`FRAMES_PER_STEP`]×[`N_MELS`] quantised mel values.
    pub fn read_audio_mel(&self, rows: Range<usize>) -> Result<Vec<u8>, DatasetError> {
        self.read("audio_mel", rows)
    }
    /// `rows`×[`FRAMES_PER_STEP`].
    pub fn read_onset(&self, rows: Range<usize>) -> Result<Vec<u8>, DatasetError> {
        self.read("onset", rows)
    }
    /// `rows`×[`FRAMES_PER_STEP`].
    pub fn read_onset_strength(&self, rows: Range<usize>) -> Result<Vec<f32>, DatasetError> {
        self.read("onset_strength", rows)
    }

    /// All arrays of the given rows (an episode range, or `0..n_steps()` for everything).
    pub fn read_rows(&self, rows: Range<usize>) -> Result<Episode, DatasetError> {
        Ok(Episode {
            n_points: self.n_points,
            point_cloud: self.read_point_cloud(rows.clone())?,
            state: self.read_state(rows.clone())?,
            action: self.read_action(rows.clone())?,
            audio_mel: self.read_audio_mel(rows.clone())?,
            onset: self.read_onset(rows.clone())?,
            onset_strength: self.read_onset_strength(rows)?,
        })
    }

    /// Episode `i`, all arrays.
    pub fn read_episode(&self, i: usize) -> Result<Episode, DatasetError> {
        let rows = self.episode_range(i).ok_or_else(|| {
            DatasetError::Inconsistent(format!("no episode {i} (store has {})", self.n_episodes()))
        })?;
        self.read_rows(rows)
    }

    /// A short content fingerprint: sha256 over the array metadata and the episode ends
    /// (cheap; recorded in checkpoints so a model can name the data it was trained on).
    pub fn fingerprint(&self) -> String {
        let mut hasher = Sha256::new();
        for (name, a) in &self.data {
            hasher.update(name.as_bytes());
            for d in a.shape() {
                hasher.update(d.to_le_bytes());
            }
        }
        for e in &self.ends {
            hasher.update((*e as u64).to_le_bytes());
        }
        if let Some(metas) = &self.metas {
            for m in metas {
                hasher.update(m.task.as_bytes());
                hasher.update(m.container.as_bytes());
                hasher.update(m.seed.to_le_bytes());
                hasher.update(m.outcome.to_le_bytes());
            }
        }
        // Sample content too: the first and last state rows, so equal shapes differ by data.
        if self.n_steps() > 0 {
            for row in [0, self.n_steps() - 1] {
                if let Ok(s) = self.read_state(row..row + 1) {
                    for v in s {
                        hasher.update(v.to_le_bytes());
                    }
                }
            }
        }
        let digest = hasher.finalize();
        digest.iter().take(16).map(|b| format!("{b:02x}")).collect()
    }
}

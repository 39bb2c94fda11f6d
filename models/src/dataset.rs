//! Replay buffers: reader and writer of the Zarr v2 Diffusion-Policy / DP3 layout that
//! ARCHITECTURE.md fixes, so the Python tooling of those projects reads what we write.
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
//! Writing is crash-safe: the writer works in `PATH.partial` and renames it to `PATH` in
//! [`ReplayBufferWriter::finish`], so a store at `PATH` is always complete. Inside the partial
//! store `meta/episode_ends` is written last for each episode, so an interrupted append leaves
//! at most some rows past the last end, which [`ReplayBufferWriter::resume`] cuts off.
//!
//! ```no_run
//! use avp_models::dataset::{Episode, EpisodeMeta, ReplayBuffer, ReplayBufferWriter, Step};
//! # fn main() -> Result<(), avp_models::dataset::DatasetError> {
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
use zarrs::filesystem::FilesystemStore;
use zarrs::group::Group;
use zarrs::metadata::v2::GroupMetadataV2;
use zarrs::metadata::GroupMetadata;

/// Robot state and action width: position 3, 6-D rotation, gripper.
pub const STATE_DIM: usize = 10;
/// Action width (same layout as the state).
pub const ACTION_DIM: usize = 10;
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

/// Rows per chunk: about 1 MiB per chunk, at least 16 and at most 1024 rows.
fn time_chunk(row_bytes: u64) -> u64 {
    ((1 << 20) / row_bytes.max(1)).clamp(16, 1024)
}

fn v2_metadata(
    dtype: &str,
    row: &[u64],
    item_bytes: u64,
    fill: Value,
) -> Result<ArrayMetadata, DatasetError> {
    let row_bytes = row.iter().product::<u64>() * item_bytes;
    let mut shape = vec![0u64];
    shape.extend_from_slice(row);
    let mut chunks = vec![time_chunk(row_bytes)];
    chunks.extend_from_slice(row);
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

type Store = FilesystemStore;

fn open_store(path: &Path) -> Result<Arc<Store>, DatasetError> {
    FilesystemStore::new(path)
        .map(Arc::new)
        .map_err(|e| DatasetError::Io {
            path: path.to_path_buf(),
            message: e.to_string(),
        })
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

fn open_array(store: &Arc<Store>, path: &str) -> Result<Array<Store>, DatasetError> {
    Array::open(store.clone(), path).map_err(|e| match e {
        zarrs::array::ArrayCreateError::MissingMetadata => {
            DatasetError::MissingArray(path.to_string())
        }
        other => zerr(other),
    })
}

fn row_len(array: &Array<Store>) -> u64 {
    array.shape()[1..].iter().product()
}

fn rows_subset(array: &Array<Store>, rows: Range<u64>) -> Vec<Range<u64>> {
    let mut subset = vec![rows];
    subset.extend(array.shape()[1..].iter().map(|&n| 0..n));
    subset
}

/// Grow `array` by `values.len() / row_len` rows and write them; the metadata goes last so a
/// crash mid-write leaves the old shape.
fn append_rows<T: Element>(array: &mut Array<Store>, values: &[T]) -> Result<(), DatasetError> {
    let start = array.shape()[0];
    let rows = values.len() as u64 / row_len(array).max(1);
    let mut shape = array.shape().to_vec();
    shape[0] = start + rows;
    array.set_shape(shape).map_err(zerr)?;
    let subset = rows_subset(array, start..start + rows);
    array.store_array_subset(&subset, values).map_err(zerr)?;
    array.store_metadata().map_err(zerr)
}

fn set_rows(array: &mut Array<Store>, rows: u64) -> Result<(), DatasetError> {
    let mut shape = array.shape().to_vec();
    shape[0] = rows;
    array.set_shape(shape).map_err(zerr)?;
    array.store_metadata().map_err(zerr)
}

fn read_rows<T: ElementOwned>(
    array: &Array<Store>,
    rows: Range<u64>,
) -> Result<Vec<T>, DatasetError> {
    if rows.end > array.shape()[0] || rows.start > rows.end {
        return Err(DatasetError::Inconsistent(format!(
            "rows {rows:?} outside an array of {} rows",
            array.shape()[0]
        )));
    }
    let subset = rows_subset(array, rows);
    array.retrieve_array_subset::<Vec<T>>(&subset).map_err(zerr)
}

fn string_list(attributes: &serde_json::Map<String, Value>, key: &str) -> Option<Vec<String>> {
    attributes
        .get(key)?
        .as_array()?
        .iter()
        .map(|v| v.as_str().map(str::to_string))
        .collect()
}

/// The per-episode arrays of `meta/`.
struct MetaArrays {
    ends: Array<Store>,
    seed: Array<Store>,
    outcome: Array<Store>,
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
    let mut name = path.as_os_str().to_owned();
    name.push(".partial");
    PathBuf::from(name)
}

impl ReplayBufferWriter {
    /// Start a new store that will appear at `path` on [`finish`](Self::finish). Fails if `path`
    /// or an unfinished `path.partial` exists (use [`resume`](Self::resume) for the latter).
    pub fn create(path: impl AsRef<Path>, n_points: usize) -> Result<Self, DatasetError> {
        let final_path = path.as_ref().to_path_buf();
        let partial = partial_path(&final_path);
        for p in [&final_path, &partial] {
            if p.exists() {
                return Err(DatasetError::Exists(p.clone()));
            }
        }
        std::fs::create_dir_all(&partial).map_err(|e| DatasetError::Io {
            path: partial.clone(),
            message: e.to_string(),
        })?;
        let store = open_store(&partial)?;
        let root_attrs = json!({
            "avp_format": FORMAT_VERSION,
            "n_points": n_points,
            "control_rate_hz": CONTROL_RATE_HZ,
            "frames_per_step": FRAMES_PER_STEP,
            "n_mels": N_MELS,
        });
        create_group(
            &store,
            "/",
            root_attrs.as_object().cloned().unwrap_or_default(),
        )?;
        create_group(&store, "/data", Default::default())?;
        let meta_attrs = json!({"episode_task": [], "episode_container": []});
        create_group(
            &store,
            "/meta",
            meta_attrs.as_object().cloned().unwrap_or_default(),
        )?;
        let mut data = Vec::new();
        for (name, dtype, row) in data_arrays(n_points) {
            let fill = if dtype.contains('f') {
                json!(0.0)
            } else {
                json!(0)
            };
            let md = v2_metadata(dtype, &row, item_bytes(dtype), fill)?;
            let array = Array::new_with_metadata(store.clone(), &format!("/data/{name}"), md)
                .map_err(zerr)?;
            array.store_metadata().map_err(zerr)?;
            data.push(array);
        }
        let meta_array =
            |name: &str, dtype: &str, fill: Value| -> Result<Array<Store>, DatasetError> {
                let md = v2_metadata(dtype, &[], 8, fill)?;
                let array = Array::new_with_metadata(store.clone(), &format!("/meta/{name}"), md)
                    .map_err(zerr)?;
                array.store_metadata().map_err(zerr)?;
                Ok(array)
            };
        let meta = MetaArrays {
            ends: meta_array("episode_ends", "<i8", json!(0))?,
            seed: meta_array("episode_seed", "<u8", json!(0))?,
            outcome: meta_array("episode_outcome", "<f8", json!(0.0))?,
        };
        Ok(Self {
            final_path,
            partial_path: partial,
            store,
            n_points,
            data,
            meta,
            ends: Vec::new(),
            metas: Vec::new(),
        })
    }

    /// Continue an interrupted write of `path` (i.e. `path.partial`): complete episodes are kept,
    /// rows of an episode whose append did not finish are dropped.
    pub fn resume(path: impl AsRef<Path>) -> Result<Self, DatasetError> {
        let final_path = path.as_ref().to_path_buf();
        let partial = partial_path(&final_path);
        if !partial.exists() {
            return Err(DatasetError::NotFound(partial));
        }
        let store = open_store(&partial)?;
        let root = Group::open(store.clone(), "/").map_err(zerr)?;
        let n_points = root
            .attributes()
            .get("n_points")
            .and_then(Value::as_u64)
            .ok_or_else(|| DatasetError::Inconsistent("root attribute n_points missing".into()))?
            as usize;
        let meta_group = Group::open(store.clone(), "/meta").map_err(zerr)?;
        let tasks = string_list(meta_group.attributes(), "episode_task").unwrap_or_default();
        let containers =
            string_list(meta_group.attributes(), "episode_container").unwrap_or_default();
        let mut meta = MetaArrays {
            ends: open_array(&store, "/meta/episode_ends")?,
            seed: open_array(&store, "/meta/episode_seed")?,
            outcome: open_array(&store, "/meta/episode_outcome")?,
        };
        // An episode counts only once all of its records exist; episode_ends is written last.
        let n = [
            meta.ends.shape()[0],
            meta.seed.shape()[0],
            meta.outcome.shape()[0],
            tasks.len() as u64,
            containers.len() as u64,
        ]
        .into_iter()
        .min()
        .unwrap_or(0);
        let ends: Vec<i64> = read_rows(&meta.ends, 0..n)?;
        let seeds: Vec<u64> = read_rows(&meta.seed, 0..n)?;
        let outcomes: Vec<f64> = read_rows(&meta.outcome, 0..n)?;
        let steps = ends.last().copied().unwrap_or(0) as u64;
        let mut data = Vec::new();
        for (name, _, _) in data_arrays(n_points) {
            let mut array = open_array(&store, &format!("/data/{name}"))?;
            if array.shape()[0] < steps {
                return Err(DatasetError::Inconsistent(format!(
                    "data/{name} is shorter than episode_ends says"
                )));
            }
            set_rows(&mut array, steps)?;
            data.push(array);
        }
        for array in [&mut meta.ends, &mut meta.seed, &mut meta.outcome] {
            set_rows(array, n)?;
        }
        let metas = (0..n as usize)
            .map(|i| EpisodeMeta {
                task: tasks[i].clone(),
                container: containers[i].clone(),
                seed: seeds[i],
                outcome: outcomes[i],
            })
            .collect();
        let mut writer = Self {
            final_path,
            partial_path: partial,
            store,
            n_points,
            data,
            meta,
            ends,
            metas,
        };
        writer.store_meta_attributes()?;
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

    fn store_meta_attributes(&mut self) -> Result<(), DatasetError> {
        let mut attrs = serde_json::Map::new();
        attrs.insert(
            "episode_task".into(),
            json!(self
                .metas
                .iter()
                .map(|m| m.task.as_str())
                .collect::<Vec<_>>()),
        );
        attrs.insert(
            "episode_container".into(),
            json!(self
                .metas
                .iter()
                .map(|m| m.container.as_str())
                .collect::<Vec<_>>()),
        );
        create_group(&self.store, "/meta", attrs)
    }

    /// Append one complete episode; when this returns Ok the episode is durable in the partial
    /// store (a later [`resume`](Self::resume) keeps it).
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
        append_rows(&mut self.data[0], &episode.point_cloud)?;
        append_rows(&mut self.data[1], &episode.state)?;
        append_rows(&mut self.data[2], &episode.action)?;
        append_rows(&mut self.data[3], &episode.audio_mel)?;
        append_rows(&mut self.data[4], &episode.onset)?;
        append_rows(&mut self.data[5], &episode.onset_strength)?;
        append_rows(&mut self.meta.seed, &[meta.seed])?;
        append_rows(&mut self.meta.outcome, &[meta.outcome])?;
        self.metas.push(meta.clone());
        self.store_meta_attributes()?;
        let end = self.ends.last().copied().unwrap_or(0) + episode.len() as i64;
        append_rows(&mut self.meta.ends, &[end])?;
        self.ends.push(end);
        Ok(())
    }

    /// Publish the store at its final path (an atomic rename) and return that path.
    pub fn finish(self) -> Result<PathBuf, DatasetError> {
        if self.final_path.exists() {
            return Err(DatasetError::Exists(self.final_path));
        }
        std::fs::rename(&self.partial_path, &self.final_path).map_err(|e| DatasetError::Io {
            path: self.final_path.clone(),
            message: e.to_string(),
        })?;
        Ok(self.final_path)
    }
}

/// A replay buffer opened for reading (ours, or a DP3 / Diffusion-Policy store: arrays or
/// per-episode records that a store lacks give [`DatasetError::MissingArray`] when read).
pub struct ReplayBuffer {
    path: PathBuf,
    store: Arc<Store>,
    n_points: usize,
    ends: Vec<usize>,
    metas: Option<Vec<EpisodeMeta>>,
}

impl ReplayBuffer {
    /// Open the store at `path` and check that its episode ends are consistent with its data.
    pub fn open(path: impl AsRef<Path>) -> Result<Self, DatasetError> {
        let path = path.as_ref().to_path_buf();
        if !path.join(".zgroup").is_file() {
            return Err(DatasetError::NotFound(path));
        }
        let store = open_store(&path)?;
        let ends_array = open_array(&store, "/meta/episode_ends")?;
        let raw_ends: Vec<i64> = read_rows(&ends_array, 0..ends_array.shape()[0])?;
        let mut ends = Vec::with_capacity(raw_ends.len());
        let mut previous = 0i64;
        for &end in &raw_ends {
            if end <= previous {
                return Err(DatasetError::Inconsistent(format!(
                    "episode_ends not increasing at {end}"
                )));
            }
            previous = end;
            ends.push(end as usize);
        }
        let steps = ends.last().copied().unwrap_or(0) as u64;
        let state = open_array(&store, "/data/state")?;
        if state.shape()[0] < steps {
            return Err(DatasetError::Inconsistent(format!(
                "data/state has {} rows, episode_ends says {steps}",
                state.shape()[0]
            )));
        }
        let n_points = match open_array(&store, "/data/point_cloud") {
            Ok(a) => a.shape().get(1).copied().unwrap_or(0) as usize,
            Err(DatasetError::MissingArray(_)) => 0,
            Err(e) => return Err(e),
        };
        let metas = Self::read_metas(&store, ends.len()).ok();
        Ok(Self {
            path,
            store,
            n_points,
            ends,
            metas,
        })
    }

    fn read_metas(store: &Arc<Store>, n: usize) -> Result<Vec<EpisodeMeta>, DatasetError> {
        let group = Group::open(store.clone(), "/meta").map_err(zerr)?;
        let tasks = string_list(group.attributes(), "episode_task")
            .ok_or_else(|| DatasetError::MissingArray("meta episode_task".into()))?;
        let containers = string_list(group.attributes(), "episode_container")
            .ok_or_else(|| DatasetError::MissingArray("meta episode_container".into()))?;
        let seeds: Vec<u64> = read_rows(&open_array(store, "/meta/episode_seed")?, 0..n as u64)?;
        let outcomes: Vec<f64> =
            read_rows(&open_array(store, "/meta/episode_outcome")?, 0..n as u64)?;
        if tasks.len() < n || containers.len() < n {
            return Err(DatasetError::Inconsistent(
                "fewer task names than episodes".into(),
            ));
        }
        Ok((0..n)
            .map(|i| EpisodeMeta {
                task: tasks[i].clone(),
                container: containers[i].clone(),
                seed: seeds[i],
                outcome: outcomes[i],
            })
            .collect())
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
        let array = open_array(&self.store, &format!("/data/{name}"))?;
        read_rows(&array, rows.start as u64..rows.end as u64)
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
        for name in [
            "point_cloud",
            "state",
            "action",
            "audio_mel",
            "onset",
            "onset_strength",
        ] {
            if let Ok(a) = open_array(&self.store, &format!("/data/{name}")) {
                hasher.update(name.as_bytes());
                for d in a.shape() {
                    hasher.update(d.to_le_bytes());
                }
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

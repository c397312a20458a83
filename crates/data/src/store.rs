//! The episode store: demonstrations on disk as Zarr, one array per key.
//!
//! Layout (Zarr v3, written through `zarrs`, readable by Python's zarr 3):
//!
//! ```text
//! store.zarr/
//!   zarr.json              root group; attributes = the user's attributes + "manirep_store": 1
//!   data/zarr.json         group; attribute "manirep_keys" = {key: {dtype, shape (per frame)}}
//!   data/<key>/            array (N, ...): first dimension is the frame index over all episodes
//!   meta/episode_ends/     array (E,) int64: cumulative exclusive ends, as in Diffusion Policy
//! ```
//!
//! Arrays are chunked along frames (about 2 MiB a chunk, full extent in the other
//! dimensions) and compressed with zstd. [`EpisodeStore::open`] also reads the reference
//! Diffusion Policy layout (Zarr v2, Blosc), e.g. `pusht_cchi_v7_replay.zarr`.
//!
//! Crash safety: [`StoreWriter::append_episode`] writes every array's chunks first, then
//! the arrays' extended shapes, and `meta/episode_ends` last. Every file is written to a
//! temporary name and renamed into place, so a file is always either its old or its new
//! content. A process killed at any point therefore leaves a store whose episode ends
//! describe only complete episodes: readers ignore frames past the last end, and
//! [`StoreWriter::open_append`] truncates them.
//!
//! Adding keys after collection ([`StoreWriter::add_array`], [`StoreWriter::begin_array`],
//! used by `annotate` to store ground truth): the new array is written whole under
//! `data/.tmp-<key>-...` (a name no key can have), renamed to `data/<key>`, and only then
//! recorded in the key set of `data/zarr.json`, which is what readers and [`check`] go by.
//! A process killed at any point leaves the store either without the key or with all of
//! it; the leftovers (a temporary directory, or a renamed directory the key set does not
//! name) are ignored by readers and removed by the next key added. Replacing a key first
//! drops it from the key set, so a crash while replacing leaves the store without the key,
//! never with a mixture. (Other Zarr readers that list `data/` rather than read the key set,
//! such as Python's `group.array_keys()`, do show a leftover `.tmp-` array until then.)
//! Once a key is added, every later [`StoreWriter::append_episode`] must supply it too:
//! annotate after collecting.

use std::collections::BTreeMap;
use std::fmt;
use std::io::Write as _;
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};
use zarrs::array::chunk_cache::{ChunkCache, ChunkCacheDecodedLruSizeLimit};
use zarrs::array::codec::ZstdCodec;
use zarrs::array::data_type::{
    self as zdt, Float32DataType, Float64DataType, Int32DataType, Int64DataType, UInt8DataType,
};
use zarrs::array::{Array, ArrayBuilder, ArraySubset, CodecOptions, DataType};
use zarrs::filesystem::FilesystemStore;
use zarrs::group::{Group, GroupBuilder};
use zarrs::metadata::GroupMetadata;
use zarrs::storage::byte_range::ByteRangeIterator;
use zarrs::storage::{
    Bytes, ListableStorageTraits, MaybeBytes, MaybeBytesIterator, OffsetBytesIterator,
    ReadableStorageTraits, StorageError, StoreKey, StoreKeys, StoreKeysPrefixes, StorePrefix,
    WritableStorageTraits, store_set_partial_many,
};

/// Root attribute that marks a store written by manirep, and its layout version.
pub const STORE_FORMAT_ATTR: &str = "manirep_store";
/// Layout version written by this code.
pub const STORE_FORMAT_VERSION: u64 = 1;
/// Attribute of the `data` group that records the key set (dtype and per-frame shape).
const KEYS_ATTR: &str = "manirep_keys";
/// Aim for chunks of about this many bytes (uncompressed).
const TARGET_CHUNK_BYTES: usize = 2 << 20;
/// Episode ends per chunk of `meta/episode_ends`.
const ENDS_CHUNK: u64 = 4096;
/// zstd level for data chunks.
const ZSTD_LEVEL: i32 = 3;
/// Decoded-chunk cache of the read side, per key.
const CACHE_BYTES_PER_KEY: u64 = 32 << 20;
/// Frames per block when `check` scans an array: about this many bytes.
const CHECK_BLOCK_BYTES: usize = 16 << 20;
const ENDS_KEY: &str = "meta/episode_ends";
/// Directory-name prefix under `data/` of an array being added ([`StoreWriter::begin_array`])
/// before it is renamed into place. Key names cannot start with '.', so it never collides.
const TMP_ARRAY_PREFIX: &str = ".tmp-";

// ---------------------------------------------------------------------------------------------
// Values
// ---------------------------------------------------------------------------------------------

/// Element type of a stored array.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum DType {
    #[serde(rename = "uint8")]
    U8,
    #[serde(rename = "float32")]
    F32,
    #[serde(rename = "int32")]
    I32,
    #[serde(rename = "int64")]
    I64,
    /// Simulator states that must restore exactly (robosuite's MuJoCo state).
    #[serde(rename = "float64")]
    F64,
}

impl DType {
    /// All dtypes, in declaration order.
    pub const ALL: [DType; 5] = [DType::U8, DType::F32, DType::I32, DType::I64, DType::F64];

    /// The numpy / Zarr name: "uint8", "float32", "int32", "int64", "float64".
    pub fn name(self) -> &'static str {
        match self {
            DType::U8 => "uint8",
            DType::F32 => "float32",
            DType::I32 => "int32",
            DType::I64 => "int64",
            DType::F64 => "float64",
        }
    }

    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            DType::U8 => 1,
            DType::F32 | DType::I32 => 4,
            DType::I64 | DType::F64 => 8,
        }
    }

    pub fn is_float(self) -> bool {
        matches!(self, DType::F32 | DType::F64)
    }

    fn to_zarr(self) -> DataType {
        match self {
            DType::U8 => zdt::uint8(),
            DType::F32 => zdt::float32(),
            DType::I32 => zdt::int32(),
            DType::I64 => zdt::int64(),
            DType::F64 => zdt::float64(),
        }
    }

    fn from_zarr(dt: &DataType) -> Option<DType> {
        if dt.is::<UInt8DataType>() {
            Some(DType::U8)
        } else if dt.is::<Float32DataType>() {
            Some(DType::F32)
        } else if dt.is::<Int32DataType>() {
            Some(DType::I32)
        } else if dt.is::<Int64DataType>() {
            Some(DType::I64)
        } else if dt.is::<Float64DataType>() {
            Some(DType::F64)
        } else {
            None
        }
    }
}

impl fmt::Display for DType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for DType {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        DType::ALL
            .into_iter()
            .find(|d| d.name() == s)
            .ok_or_else(|| {
                format!("unknown dtype '{s}' (expected uint8, float32, int32, int64 or float64)")
            })
    }
}

/// The elements of an array, row-major (C order).
#[derive(Clone, Debug, PartialEq)]
pub enum Values {
    U8(Vec<u8>),
    F32(Vec<f32>),
    I32(Vec<i32>),
    I64(Vec<i64>),
    F64(Vec<f64>),
}

impl Values {
    pub fn dtype(&self) -> DType {
        match self {
            Values::U8(_) => DType::U8,
            Values::F32(_) => DType::F32,
            Values::I32(_) => DType::I32,
            Values::I64(_) => DType::I64,
            Values::F64(_) => DType::F64,
        }
    }

    pub fn len(&self) -> usize {
        match self {
            Values::U8(v) => v.len(),
            Values::F32(v) => v.len(),
            Values::I32(v) => v.len(),
            Values::I64(v) => v.len(),
            Values::F64(v) => v.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The values converted to `f32` (`i32`/`i64` beyond 2^24 lose precision, `f64` rounds).
    pub fn to_f32(&self) -> Vec<f32> {
        match self {
            Values::U8(v) => v.iter().map(|&x| f32::from(x)).collect(),
            Values::F32(v) => v.clone(),
            Values::I32(v) => v.iter().map(|&x| x as f32).collect(),
            Values::I64(v) => v.iter().map(|&x| x as f32).collect(),
            Values::F64(v) => v.iter().map(|&x| x as f32).collect(),
        }
    }

    /// Converts to `f32`, reusing the buffer when it already is `f32`.
    pub fn into_f32(self) -> Vec<f32> {
        match self {
            Values::F32(v) => v,
            other => other.to_f32(),
        }
    }

    /// No values of `dtype`.
    pub fn empty(dtype: DType) -> Values {
        match dtype {
            DType::U8 => Values::U8(Vec::new()),
            DType::F32 => Values::F32(Vec::new()),
            DType::I32 => Values::I32(Vec::new()),
            DType::I64 => Values::I64(Vec::new()),
            DType::F64 => Values::F64(Vec::new()),
        }
    }

    /// Appends `other` (same dtype; `false` and nothing appended otherwise).
    fn extend_from(&mut self, other: &Values) -> bool {
        match (self, other) {
            (Values::U8(a), Values::U8(b)) => a.extend_from_slice(b),
            (Values::F32(a), Values::F32(b)) => a.extend_from_slice(b),
            (Values::I32(a), Values::I32(b)) => a.extend_from_slice(b),
            (Values::I64(a), Values::I64(b)) => a.extend_from_slice(b),
            (Values::F64(a), Values::F64(b)) => a.extend_from_slice(b),
            _ => return false,
        }
        true
    }

    /// Removes and returns the first `n` values.
    fn split_front(&mut self, n: usize) -> Values {
        fn take<T>(v: &mut Vec<T>, n: usize) -> Vec<T> {
            let rest = v.split_off(n);
            std::mem::replace(v, rest)
        }
        match self {
            Values::U8(v) => Values::U8(take(v, n)),
            Values::F32(v) => Values::F32(take(v, n)),
            Values::I32(v) => Values::I32(take(v, n)),
            Values::I64(v) => Values::I64(take(v, n)),
            Values::F64(v) => Values::F64(take(v, n)),
        }
    }
}

/// An n-dimensional array: `shape` includes the frame dimension first.
#[derive(Clone, Debug, PartialEq)]
pub struct ArrayData {
    pub shape: Vec<usize>,
    pub values: Values,
}

impl ArrayData {
    pub fn new(shape: Vec<usize>, values: Values) -> Self {
        ArrayData { shape, values }
    }

    pub fn dtype(&self) -> DType {
        self.values.dtype()
    }

    /// Length of the first (frame) dimension; 0 for a 0-d array.
    pub fn num_frames(&self) -> usize {
        self.shape.first().copied().unwrap_or(0)
    }

    /// The shape without the frame dimension.
    pub fn frame_shape(&self) -> &[usize] {
        self.shape.get(1..).unwrap_or(&[])
    }

    /// Stack per-frame arrays (all of one shape and dtype) along a new first dimension.
    pub fn stack(frames: &[ArrayData]) -> Result<ArrayData, String> {
        let first = frames.first().ok_or("no frames to stack")?;
        let mut shape = vec![frames.len()];
        shape.extend(&first.shape);
        macro_rules! gather {
            ($variant:ident) => {{
                let mut out = Vec::with_capacity(first.values.len() * frames.len());
                for (i, f) in frames.iter().enumerate() {
                    match &f.values {
                        Values::$variant(v) if f.shape == first.shape => out.extend_from_slice(v),
                        _ => {
                            return Err(format!(
                                "frame {i} is {} {:?}, frame 0 is {} {:?}",
                                f.dtype(),
                                f.shape,
                                first.dtype(),
                                first.shape
                            ));
                        }
                    }
                }
                Values::$variant(out)
            }};
        }
        let values = match &first.values {
            Values::U8(_) => gather!(U8),
            Values::F32(_) => gather!(F32),
            Values::I32(_) => gather!(I32),
            Values::I64(_) => gather!(I64),
            Values::F64(_) => gather!(F64),
        };
        Ok(ArrayData::new(shape, values))
    }
}

/// One key of a store.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct KeyInfo {
    /// Key name without the `data/` prefix, e.g. "action".
    pub name: String,
    pub dtype: DType,
    /// Full shape, frame dimension first.
    pub shape: Vec<usize>,
}

impl KeyInfo {
    /// The shape without the frame dimension.
    pub fn frame_shape(&self) -> &[usize] {
        self.shape.get(1..).unwrap_or(&[])
    }
}

/// One episode to append: every array has the same first dimension T (its frames).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Episode {
    pub arrays: BTreeMap<String, ArrayData>,
}

impl Episode {
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds (or replaces) one key; returns `self` for chaining.
    pub fn with(mut self, key: impl Into<String>, data: ArrayData) -> Self {
        self.arrays.insert(key.into(), data);
        self
    }

    pub fn insert(&mut self, key: impl Into<String>, data: ArrayData) {
        self.arrays.insert(key.into(), data);
    }

    /// Frames of the episode (first dimension of its first array; 0 if it has none).
    pub fn num_frames(&self) -> usize {
        self.arrays.values().next().map_or(0, ArrayData::num_frames)
    }
}

// ---------------------------------------------------------------------------------------------
// Errors
// ---------------------------------------------------------------------------------------------

/// Errors of the episode store. Every message is one line naming the store's path and,
/// where there is one, the key (as `data/<key>` or `meta/episode_ends`) and index.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("store {}: not found", path.display())]
    NotFound { path: PathBuf },
    #[error("store {}: already exists and is not empty", path.display())]
    AlreadyExists { path: PathBuf },
    #[error("store {}: {what}: {error}", path.display())]
    Io {
        path: PathBuf,
        what: String,
        error: std::io::Error,
    },
    /// The store as a whole is not what it should be (not a Zarr store, not ours, bad metadata).
    #[error("store {}: {msg}", path.display())]
    Invalid { path: PathBuf, msg: String },
    /// A problem with one key: missing, unknown, wrong dtype or shape, unreadable.
    #[error("store {}: key '{key}': {msg}", path.display())]
    Key {
        path: PathBuf,
        key: String,
        msg: String,
    },
    /// A float value that is NaN or infinite.
    #[error("store {}: key '{key}' frame {frame} is {what}", path.display())]
    NonFinite {
        path: PathBuf,
        key: String,
        frame: usize,
        what: &'static str,
    },
    /// A bad entry of `meta/episode_ends`.
    #[error("store {}: meta/episode_ends[{index}] {msg}", path.display())]
    EpisodeEnds {
        path: PathBuf,
        index: usize,
        msg: String,
    },
    /// A test crash point was reached (see `StoreWriter::crash_at`); the writer is unusable.
    #[doc(hidden)]
    #[error("store {}: append interrupted at test crash point {point:?}", path.display())]
    Interrupted { path: PathBuf, point: CrashPoint },
}

/// One line of any error's message (zarrs' messages may hold newlines).
fn one_line(e: impl fmt::Display) -> String {
    let s = e.to_string();
    s.split_whitespace().collect::<Vec<_>>().join(" ")
}

fn data_key(name: &str) -> String {
    format!("data/{name}")
}

fn key_err(path: &Path, key: &str, msg: impl Into<String>) -> StoreError {
    StoreError::Key {
        path: path.to_path_buf(),
        key: key.to_string(),
        msg: msg.into(),
    }
}

fn invalid(path: &Path, msg: impl Into<String>) -> StoreError {
    StoreError::Invalid {
        path: path.to_path_buf(),
        msg: msg.into(),
    }
}

fn io_err(path: &Path, what: impl Into<String>, error: std::io::Error) -> StoreError {
    StoreError::Io {
        path: path.to_path_buf(),
        what: what.into(),
        error,
    }
}

// ---------------------------------------------------------------------------------------------
// Storage: the filesystem store with atomic whole-file writes
// ---------------------------------------------------------------------------------------------

/// `zarrs`' filesystem store, except that every write goes to a temporary file that is
/// synced and renamed over the target: a file is always either old or new, never torn.
#[derive(Debug)]
struct AtomicFsStore {
    inner: FilesystemStore,
    counter: AtomicU64,
    /// fsync each file before renaming it into place (and the directory after a metadata
    /// rename): durability against power loss, not only against a killed process.
    sync: AtomicBool,
}

impl AtomicFsStore {
    fn new(path: &Path) -> Result<Self, StoreError> {
        let inner = FilesystemStore::new(path).map_err(|e| invalid(path, one_line(e)))?;
        Ok(AtomicFsStore {
            inner,
            counter: AtomicU64::new(0),
            sync: AtomicBool::new(true),
        })
    }

    fn fs_path(&self, key: &StoreKey) -> PathBuf {
        self.inner.key_to_fspath(key)
    }

    fn write_atomic(&self, target: &Path, bytes: &[u8]) -> std::io::Result<()> {
        let dir = target.parent().unwrap_or(Path::new("."));
        std::fs::create_dir_all(dir)?;
        let name = target
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let n = self.counter.fetch_add(1, Ordering::Relaxed);
        let tmp = dir.join(format!(".{name}.tmp-{}-{n}", std::process::id()));
        let sync = self.sync.load(Ordering::Relaxed);
        let result = (|| {
            let mut f = std::fs::File::create(&tmp)?;
            f.write_all(bytes)?;
            if sync {
                f.sync_all()?;
            }
            drop(f);
            std::fs::rename(&tmp, target)
        })();
        if result.is_err() {
            let _ = std::fs::remove_file(&tmp);
        }
        result?;
        // Metadata renames are the commit points: make them durable.
        if sync
            && name == "zarr.json"
            && let Ok(d) = std::fs::File::open(dir)
        {
            let _ = d.sync_all();
        }
        Ok(())
    }
}

impl ReadableStorageTraits for AtomicFsStore {
    fn get(&self, key: &StoreKey) -> Result<MaybeBytes, StorageError> {
        self.inner.get(key)
    }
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

impl ListableStorageTraits for AtomicFsStore {
    fn list(&self) -> Result<StoreKeys, StorageError> {
        self.inner.list()
    }
    fn list_prefix(&self, prefix: &StorePrefix) -> Result<StoreKeys, StorageError> {
        self.inner.list_prefix(prefix)
    }
    fn list_dir(&self, prefix: &StorePrefix) -> Result<StoreKeysPrefixes, StorageError> {
        self.inner.list_dir(prefix)
    }
    fn size_prefix(&self, prefix: &StorePrefix) -> Result<u64, StorageError> {
        self.inner.size_prefix(prefix)
    }
}

impl WritableStorageTraits for AtomicFsStore {
    fn set(&self, key: &StoreKey, value: Bytes) -> Result<(), StorageError> {
        Ok(self.write_atomic(&self.fs_path(key), &value)?)
    }
    fn set_partial_many(
        &self,
        key: &StoreKey,
        offset_values: OffsetBytesIterator,
    ) -> Result<(), StorageError> {
        store_set_partial_many(self, key, offset_values)
    }
    fn erase(&self, key: &StoreKey) -> Result<(), StorageError> {
        self.inner.erase(key)
    }
    fn erase_prefix(&self, prefix: &StorePrefix) -> Result<(), StorageError> {
        self.inner.erase_prefix(prefix)
    }
    fn supports_set_partial(&self) -> bool {
        false
    }
}

type ReadArray = Array<dyn ReadableStorageTraits>;
type WriteArray = Array<AtomicFsStore>;

/// A new, empty array for `schema` at `node` (e.g. `/data/action`): chunked along frames
/// (about [`TARGET_CHUNK_BYTES`] a chunk, full extent in the other dimensions), zstd.
/// Nothing is written until chunks or metadata are stored.
fn new_array(
    store: &Arc<AtomicFsStore>,
    node: &str,
    schema: &KeySchema,
    frames: usize,
) -> Result<WriteArray, zarrs::array::ArrayCreateError> {
    let chunk: Vec<u64> = std::iter::once(frames_per_chunk(&schema.shape, schema.dtype))
        .chain(schema.shape.iter().map(|&d| d.max(1) as u64))
        .collect();
    let mut array = ArrayBuilder::new(
        shape_u64(frames, &schema.shape),
        chunk,
        schema.dtype.to_zarr(),
        0u8,
    )
    .bytes_to_bytes_codecs(vec![Arc::new(ZstdCodec::new(ZSTD_LEVEL, false))])
    .build(store.clone(), node)?;
    array.set_codec_options(write_codec_options());
    Ok(array)
}

fn store_values(
    array: &WriteArray,
    sub: &ArraySubset,
    values: &Values,
) -> Result<(), zarrs::array::ArrayError> {
    match values {
        Values::U8(v) => array.store_array_subset(sub, v.as_slice()),
        Values::F32(v) => array.store_array_subset(sub, v.as_slice()),
        Values::I32(v) => array.store_array_subset(sub, v.as_slice()),
        Values::I64(v) => array.store_array_subset(sub, v.as_slice()),
        Values::F64(v) => array.store_array_subset(sub, v.as_slice()),
    }
}

fn write_codec_options() -> CodecOptions {
    // Write every chunk, even all-zero ones, so that `check` can tell a lost chunk file.
    CodecOptions::default().with_store_empty_chunks(true)
}

// ---------------------------------------------------------------------------------------------
// Shared helpers
// ---------------------------------------------------------------------------------------------

fn validate_key_name(path: &Path, name: &str) -> Result<(), StoreError> {
    let ok = !name.is_empty()
        && !name.starts_with('.')
        && !name.starts_with("__")
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.'));
    if ok {
        Ok(())
    } else {
        Err(key_err(
            path,
            &data_key(name),
            "invalid key name (use ASCII letters, digits, '_', '-', '.'; not starting with '.' or '__')",
        ))
    }
}

fn frames_per_chunk(frame_shape: &[usize], dtype: DType) -> u64 {
    let frame_bytes = frame_shape.iter().product::<usize>().max(1) * dtype.size();
    (TARGET_CHUNK_BYTES / frame_bytes).max(1) as u64
}

fn subset(frames: Range<usize>, frame_shape: &[usize]) -> ArraySubset {
    let ranges: Vec<Range<u64>> = std::iter::once(frames.start as u64..frames.end as u64)
        .chain(frame_shape.iter().map(|&d| 0..d as u64))
        .collect();
    ArraySubset::new_with_ranges(&ranges)
}

fn shape_u64(n: usize, frame_shape: &[usize]) -> Vec<u64> {
    std::iter::once(n as u64)
        .chain(frame_shape.iter().map(|&d| d as u64))
        .collect()
}

fn read_values<S: ?Sized + ReadableStorageTraits + 'static>(
    array: &Array<S>,
    dtype: DType,
    sub: &ArraySubset,
) -> Result<Values, zarrs::array::ArrayError> {
    if dtype == DType::F32 && array.data_type().is::<Float64DataType>() {
        let v = array.retrieve_array_subset::<Vec<f64>>(sub)?;
        return Ok(Values::F32(v.into_iter().map(|x| x as f32).collect()));
    }
    Ok(match dtype {
        DType::U8 => Values::U8(array.retrieve_array_subset::<Vec<u8>>(sub)?),
        DType::F32 => Values::F32(array.retrieve_array_subset::<Vec<f32>>(sub)?),
        DType::I32 => Values::I32(array.retrieve_array_subset::<Vec<i32>>(sub)?),
        DType::I64 => Values::I64(array.retrieve_array_subset::<Vec<i64>>(sub)?),
        DType::F64 => Values::F64(array.retrieve_array_subset::<Vec<f64>>(sub)?),
    })
}

/// Reads an integer 1-d array (the episode ends) as `i64`s.
fn read_ends_raw(path: &Path, array: &ReadArray) -> Result<Vec<i64>, StoreError> {
    let shape = array.shape();
    if shape.len() != 1 {
        return Err(key_err(
            path,
            ENDS_KEY,
            format!("must be 1-d, has shape {shape:?}"),
        ));
    }
    let n = shape[0] as usize;
    if n == 0 {
        return Ok(Vec::new());
    }
    let dtype = DType::from_zarr(array.data_type())
        .filter(|d| !d.is_float())
        .ok_or_else(|| key_err(path, ENDS_KEY, "must hold integers (int64)"))?;
    let sub = subset(0..n, &[]);
    let values =
        read_values(array, dtype, &sub).map_err(|e| key_err(path, ENDS_KEY, one_line(e)))?;
    Ok(match values {
        Values::U8(v) => v.into_iter().map(i64::from).collect(),
        Values::I32(v) => v.into_iter().map(i64::from).collect(),
        Values::I64(v) => v,
        Values::F32(_) | Values::F64(_) => unreachable!("filtered above"),
    })
}

/// Validates raw episode ends: strictly increasing from above 0.
fn validate_ends(path: &Path, raw: &[i64]) -> Result<Vec<usize>, StoreError> {
    let mut prev: i64 = 0;
    let mut ends = Vec::with_capacity(raw.len());
    for (i, &e) in raw.iter().enumerate() {
        if e <= prev {
            let msg = if i == 0 {
                format!("= {e} must be positive (episodes are not empty)")
            } else {
                format!(
                    "= {e} is not greater than meta/episode_ends[{}] = {prev}",
                    i - 1
                )
            };
            return Err(StoreError::EpisodeEnds {
                path: path.to_path_buf(),
                index: i,
                msg,
            });
        }
        prev = e;
        ends.push(e as usize);
    }
    Ok(ends)
}

/// Per-frame schema of one key as recorded in the `data` group.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
struct KeySchema {
    dtype: DType,
    shape: Vec<usize>,
}

fn parse_schema(
    path: &Path,
    attrs: &Map<String, Value>,
) -> Result<Option<BTreeMap<String, KeySchema>>, StoreError> {
    match attrs.get(KEYS_ATTR) {
        None => Ok(None),
        Some(v) => serde_json::from_value(v.clone()).map(Some).map_err(|e| {
            invalid(
                path,
                format!(
                    "data/zarr.json attribute '{KEYS_ATTR}' is malformed: {}",
                    one_line(e)
                ),
            )
        }),
    }
}

fn zarr_version_of_group(g: &GroupMetadata) -> u8 {
    match g {
        GroupMetadata::V3(_) => 3,
        GroupMetadata::V2(_) => 2,
    }
}

/// Names of the children of `dir` that hold Zarr array metadata (v3 or v2), sorted.
fn list_array_dirs(path: &Path, dir: &Path) -> Result<Vec<String>, StoreError> {
    let rd = match std::fs::read_dir(dir) {
        Ok(rd) => rd,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(io_err(path, format!("cannot list {}", dir.display()), e)),
    };
    let mut names = Vec::new();
    for entry in rd {
        let entry = entry.map_err(|e| io_err(path, format!("cannot list {}", dir.display()), e))?;
        let p = entry.path();
        // '.'-names are never keys (e.g. an array being added, see `TMP_ARRAY_PREFIX`).
        if !p.is_dir() || entry.file_name().to_string_lossy().starts_with('.') {
            continue;
        }
        let is_array = p.join(".zarray").is_file()
            || std::fs::read(p.join("zarr.json"))
                .ok()
                .and_then(|b| serde_json::from_slice::<Value>(&b).ok())
                .is_some_and(|v| v.get("node_type").and_then(Value::as_str) == Some("array"));
        if is_array {
            names.push(entry.file_name().to_string_lossy().into_owned());
        }
    }
    names.sort();
    Ok(names)
}

// ---------------------------------------------------------------------------------------------
// Read side
// ---------------------------------------------------------------------------------------------

struct KeyArray {
    dtype: DType,
    frame_shape: Vec<usize>,
    /// Frames in the array's metadata (may exceed the last episode end after a crash).
    stored_frames: usize,
    /// Stored as float64 (imported stores only): read as float32.
    from_f64: bool,
    cache: ChunkCacheDecodedLruSizeLimit,
}

impl KeyArray {
    fn array(&self) -> Arc<ReadArray> {
        self.cache.array()
    }
}

/// A store opened for reading: a snapshot of its episodes at open time.
pub struct EpisodeStore {
    path: PathBuf,
    store: Arc<AtomicFsStore>,
    attrs: Map<String, Value>,
    ends: Vec<usize>,
    keys: BTreeMap<String, KeyArray>,
    zarr_version: u8,
    ours: bool,
}

impl fmt::Debug for EpisodeStore {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("EpisodeStore")
            .field("path", &self.path)
            .field("episodes", &self.num_episodes())
            .field("frames", &self.num_frames())
            .field("keys", &self.keys.keys().collect::<Vec<_>>())
            .finish()
    }
}

fn open_root(path: &Path) -> Result<(Arc<AtomicFsStore>, GroupMetadata), StoreError> {
    match std::fs::metadata(path) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(StoreError::NotFound {
                path: path.to_path_buf(),
            });
        }
        Err(e) => return Err(io_err(path, "cannot stat", e)),
        Ok(m) if !m.is_dir() => return Err(invalid(path, "not a directory")),
        Ok(_) => {}
    }
    let store = Arc::new(AtomicFsStore::new(path)?);
    let group = Group::open(store.clone(), "/").map_err(|e| {
        invalid(
            path,
            format!(
                "not a Zarr store (no readable zarr.json or .zgroup at its root): {}",
                one_line(e)
            ),
        )
    })?;
    Ok((store, group.metadata().clone()))
}

fn group_attrs(g: &GroupMetadata) -> &Map<String, Value> {
    match g {
        GroupMetadata::V3(m) => &m.attributes,
        GroupMetadata::V2(m) => &m.attributes,
    }
}

impl EpisodeStore {
    /// Opens a store: one written by [`StoreWriter`] (Zarr v3) or one in Diffusion Policy's
    /// replay-buffer layout (Zarr v2, `data/<key>`, `meta/episode_ends`, Blosc).
    pub fn open(path: &Path) -> Result<Self, StoreError> {
        let (store, root) = open_root(path)?;
        let attrs = group_attrs(&root).clone();
        let zarr_version = zarr_version_of_group(&root);
        let ours = zarr_version == 3 && attrs.contains_key(STORE_FORMAT_ATTR);
        let readable: Arc<dyn ReadableStorageTraits> = store.clone();

        // Episode ends.
        if !path.join("meta/episode_ends/zarr.json").is_file()
            && !path.join("meta/episode_ends/.zarray").is_file()
        {
            return Err(key_err(path, ENDS_KEY, "is missing"));
        }
        let ends_array = Array::open(readable.clone(), "/meta/episode_ends").map_err(|e| {
            key_err(
                path,
                ENDS_KEY,
                format!("unreadable metadata: {}", one_line(e)),
            )
        })?;
        let ends = validate_ends(path, &read_ends_raw(path, &ends_array)?)?;
        let num_frames = ends.last().copied().unwrap_or(0);

        // Key set: the recorded schema where there is one, else the arrays under data/.
        let schema = match Group::open(store.clone(), "/data") {
            Ok(g) => parse_schema(path, g.attributes())?,
            Err(_) => None,
        };
        let names: Vec<String> = match &schema {
            Some(s) => s.keys().cloned().collect(),
            None => list_array_dirs(path, &path.join("data"))?,
        };

        let mut keys = BTreeMap::new();
        for name in names {
            let key = data_key(&name);
            let dir = path.join("data").join(&name);
            if !dir.join("zarr.json").is_file() && !dir.join(".zarray").is_file() {
                return Err(key_err(
                    path,
                    &key,
                    format!("is missing (no array metadata in {})", dir.display()),
                ));
            }
            let array = Array::open(readable.clone(), &format!("/{key}")).map_err(|e| {
                key_err(path, &key, format!("unreadable metadata: {}", one_line(e)))
            })?;
            // float64 (found in some imported stores) is read as float32.
            let from_f64 = !ours && array.data_type().is::<Float64DataType>();
            let dtype = if from_f64 {
                Some(DType::F32)
            } else {
                DType::from_zarr(array.data_type())
            };
            let dtype = dtype.ok_or_else(|| {
                key_err(
                    path,
                    &key,
                    format!(
                        "unsupported dtype {} (supported: uint8, float32, int32, int64, float64)",
                        array.data_type()
                    ),
                )
            })?;
            let shape: Vec<usize> = array.shape().iter().map(|&d| d as usize).collect();
            if shape.is_empty() {
                return Err(key_err(path, &key, "is 0-d; needs a frame dimension"));
            }
            let frame_shape = shape[1..].to_vec();
            if let Some(s) = schema.as_ref().and_then(|s| s.get(&name))
                && (s.dtype != dtype || s.shape != frame_shape)
            {
                return Err(key_err(
                    path,
                    &key,
                    format!(
                        "array is {dtype} {frame_shape:?} per frame but data/zarr.json records {} {:?}",
                        s.dtype, s.shape
                    ),
                ));
            }
            if shape[0] < num_frames {
                return Err(key_err(
                    path,
                    &key,
                    format!(
                        "has {} frames but meta/episode_ends ends at {num_frames}",
                        shape[0]
                    ),
                ));
            }
            let cache = ChunkCacheDecodedLruSizeLimit::new(Arc::new(array), CACHE_BYTES_PER_KEY);
            keys.insert(
                name,
                KeyArray {
                    dtype,
                    frame_shape,
                    stored_frames: shape[0],
                    from_f64,
                    cache,
                },
            );
        }

        Ok(EpisodeStore {
            path: path.to_path_buf(),
            store,
            attrs,
            ends,
            keys,
            zarr_version,
            ours,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The root group's attributes (for a manirep store they include `"manirep_store": 1`).
    pub fn attrs(&self) -> &Map<String, Value> {
        &self.attrs
    }

    /// Cumulative exclusive episode ends.
    pub fn episode_ends(&self) -> &[usize] {
        &self.ends
    }

    pub fn num_episodes(&self) -> usize {
        self.ends.len()
    }

    /// Frames of all finished episodes (the last episode end).
    pub fn num_frames(&self) -> usize {
        self.ends.last().copied().unwrap_or(0)
    }

    /// Frames of episode `i`. Panics if `i >= num_episodes()`.
    pub fn episode_range(&self, i: usize) -> Range<usize> {
        assert!(
            i < self.ends.len(),
            "episode {i} out of range: store {} has {} episodes",
            self.path.display(),
            self.ends.len()
        );
        let start = if i == 0 { 0 } else { self.ends[i - 1] };
        start..self.ends[i]
    }

    /// Zarr format of the store: 3 for ours, 2 for the reference Diffusion Policy layout.
    pub fn zarr_version(&self) -> u8 {
        self.zarr_version
    }

    /// Whether the store was written by manirep (has the `manirep_store` root attribute).
    pub fn is_manirep_store(&self) -> bool {
        self.ours
    }

    /// Keys sorted by name, shapes with first dimension `num_frames()`.
    pub fn keys(&self) -> Vec<KeyInfo> {
        let n = self.num_frames();
        self.keys
            .iter()
            .map(|(name, k)| KeyInfo {
                name: name.clone(),
                dtype: k.dtype,
                shape: std::iter::once(n)
                    .chain(k.frame_shape.iter().copied())
                    .collect(),
            })
            .collect()
    }

    /// Information on one key (`"action"` or `"data/action"`).
    pub fn key(&self, key: &str) -> Option<KeyInfo> {
        let name = key.strip_prefix("data/").unwrap_or(key);
        self.keys.get(name).map(|k| KeyInfo {
            name: name.to_string(),
            dtype: k.dtype,
            shape: std::iter::once(self.num_frames())
                .chain(k.frame_shape.iter().copied())
                .collect(),
        })
    }

    fn key_array(&self, key: &str) -> Result<(&str, &KeyArray), StoreError> {
        let name = key.strip_prefix("data/").unwrap_or(key);
        match self.keys.get_key_value(name) {
            Some((n, k)) => Ok((n.as_str(), k)),
            None => Err(key_err(
                &self.path,
                &data_key(name),
                format!(
                    "no such key (the store has: {})",
                    self.keys.keys().cloned().collect::<Vec<_>>().join(", ")
                ),
            )),
        }
    }

    /// Reads frames `frames` of `key` (`"action"` or `"data/action"`) in its stored dtype
    /// (float64 arrays of imported stores come as float32).
    pub fn read(&self, key: &str, frames: Range<usize>) -> Result<ArrayData, StoreError> {
        let (name, k) = self.key_array(key)?;
        let n = self.num_frames();
        if frames.start > frames.end || frames.end > n {
            return Err(key_err(
                &self.path,
                &data_key(name),
                format!(
                    "frames {}..{} out of range 0..{n}",
                    frames.start, frames.end
                ),
            ));
        }
        let shape: Vec<usize> = std::iter::once(frames.len())
            .chain(k.frame_shape.iter().copied())
            .collect();
        let count: usize = shape.iter().product();
        if count == 0 {
            let values = match k.dtype {
                DType::U8 => Values::U8(Vec::new()),
                DType::F32 => Values::F32(Vec::new()),
                DType::I32 => Values::I32(Vec::new()),
                DType::I64 => Values::I64(Vec::new()),
                DType::F64 => Values::F64(Vec::new()),
            };
            return Ok(ArrayData { shape, values });
        }
        let sub = subset(frames.clone(), &k.frame_shape);
        let opts = CodecOptions::default();
        let err = |e: zarrs::array::ArrayError| {
            key_err(
                &self.path,
                &data_key(name),
                format!(
                    "cannot read frames {}..{}: {}",
                    frames.start,
                    frames.end,
                    one_line(e)
                ),
            )
        };
        let values = match k.dtype {
            DType::F32 if k.from_f64 => Values::F32(
                k.cache
                    .retrieve_array_subset::<Vec<f64>>(&sub, &opts)
                    .map_err(err)?
                    .into_iter()
                    .map(|x| x as f32)
                    .collect(),
            ),
            DType::U8 => Values::U8(
                k.cache
                    .retrieve_array_subset::<Vec<u8>>(&sub, &opts)
                    .map_err(err)?,
            ),
            DType::F32 => Values::F32(
                k.cache
                    .retrieve_array_subset::<Vec<f32>>(&sub, &opts)
                    .map_err(err)?,
            ),
            DType::I32 => Values::I32(
                k.cache
                    .retrieve_array_subset::<Vec<i32>>(&sub, &opts)
                    .map_err(err)?,
            ),
            DType::I64 => Values::I64(
                k.cache
                    .retrieve_array_subset::<Vec<i64>>(&sub, &opts)
                    .map_err(err)?,
            ),
            DType::F64 => Values::F64(
                k.cache
                    .retrieve_array_subset::<Vec<f64>>(&sub, &opts)
                    .map_err(err)?,
            ),
        };
        Ok(ArrayData { shape, values })
    }

    /// Like [`read`](Self::read), converting any dtype to `f32`; returns (shape, values).
    pub fn read_f32(
        &self,
        key: &str,
        frames: Range<usize>,
    ) -> Result<(Vec<usize>, Vec<f32>), StoreError> {
        let a = self.read(key, frames)?;
        Ok((a.shape, a.values.into_f32()))
    }

    /// Reads every key of episode `i`.
    pub fn read_episode(&self, i: usize) -> Result<Episode, StoreError> {
        if i >= self.num_episodes() {
            return Err(invalid(
                &self.path,
                format!(
                    "episode {i} out of range: the store has {} episodes",
                    self.num_episodes()
                ),
            ));
        }
        let r = self.episode_range(i);
        let mut ep = Episode::new();
        for name in self.keys.keys() {
            ep.insert(name.clone(), self.read(name, r.clone())?);
        }
        Ok(ep)
    }
}

// ---------------------------------------------------------------------------------------------
// Write side
// ---------------------------------------------------------------------------------------------

/// Where a test may stop `append_episode` as if the process had been killed there.
#[doc(hidden)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CrashPoint {
    /// After every array's chunks were written, before any shape was extended.
    AfterData,
    /// After the first array's extended shape was written.
    AfterFirstShape,
    /// After every array's extended shape was written, before `meta/episode_ends`.
    AfterShapes,
    /// After the new `meta/episode_ends` chunk, before its extended shape (the commit).
    AfterEndsData,
    /// Adding a key: after the whole array was written under its temporary name, before
    /// it is renamed into place.
    AddBeforeRename,
    /// Adding a key: after the rename, before the key set of `data/zarr.json` names it
    /// (the commit).
    AddAfterRename,
}

struct WriteKey {
    schema: KeySchema,
    array: WriteArray,
}

/// Appends episodes to a store. One writer per store at a time.
pub struct StoreWriter {
    path: PathBuf,
    store: Arc<AtomicFsStore>,
    attrs: Map<String, Value>,
    ends: Vec<usize>,
    ends_array: WriteArray,
    /// Empty until the first episode fixes the key set.
    keys: BTreeMap<String, WriteKey>,
    crash_at: Option<CrashPoint>,
    poisoned: bool,
    /// Exclusive advisory lock on the store directory, held while the writer lives (the OS
    /// drops it when the process dies, so a crash leaves no stale lock).
    _lock: std::fs::File,
}

/// Takes the exclusive writer lock of the store directory.
fn lock_store(path: &Path) -> Result<std::fs::File, StoreError> {
    let dir = std::fs::File::open(path).map_err(|e| io_err(path, "cannot open directory", e))?;
    match dir.try_lock() {
        Ok(()) => Ok(dir),
        Err(std::fs::TryLockError::WouldBlock) => Err(invalid(
            path,
            "another StoreWriter has the store open (one writer at a time)",
        )),
        Err(std::fs::TryLockError::Error(e)) => Err(io_err(path, "cannot lock", e)),
    }
}

impl fmt::Debug for StoreWriter {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("StoreWriter")
            .field("path", &self.path)
            .field("episodes", &self.ends.len())
            .field("keys", &self.keys.keys().collect::<Vec<_>>())
            .finish()
    }
}

fn build_group(
    store: &Arc<AtomicFsStore>,
    node: &str,
    attrs: Map<String, Value>,
) -> Group<AtomicFsStore> {
    GroupBuilder::new()
        .attributes(attrs)
        .build(store.clone(), node)
        .expect("valid group path")
}

impl StoreWriter {
    /// Creates a new, empty store at `path` (a missing or empty directory) with the given
    /// root attributes; `"manirep_store": 1` is added.
    pub fn create(path: &Path, mut attrs: Map<String, Value>) -> Result<Self, StoreError> {
        match std::fs::read_dir(path) {
            Ok(mut rd) => {
                if rd.next().is_some() {
                    return Err(StoreError::AlreadyExists {
                        path: path.to_path_buf(),
                    });
                }
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                std::fs::create_dir_all(path)
                    .map_err(|e| io_err(path, "cannot create directory", e))?;
            }
            Err(_) if path.exists() && !path.is_dir() => {
                return Err(StoreError::AlreadyExists {
                    path: path.to_path_buf(),
                });
            }
            Err(e) => return Err(io_err(path, "cannot read directory", e)),
        }
        let lock = lock_store(path)?;
        attrs.insert(
            STORE_FORMAT_ATTR.to_string(),
            Value::from(STORE_FORMAT_VERSION),
        );
        let store = Arc::new(AtomicFsStore::new(path)?);
        let zerr = |what: &str, e: &dyn fmt::Display| {
            invalid(path, format!("cannot write {what}: {}", one_line(e)))
        };

        build_group(&store, "/meta", Map::new())
            .store_metadata()
            .map_err(|e| zerr("meta/zarr.json", &e))?;
        let mut ends_array = ArrayBuilder::new(vec![0u64], vec![ENDS_CHUNK], zdt::int64(), 0i64)
            .bytes_to_bytes_codecs(vec![Arc::new(ZstdCodec::new(ZSTD_LEVEL, false))])
            .build(store.clone(), "/meta/episode_ends")
            .map_err(|e| zerr(ENDS_KEY, &e))?;
        ends_array.set_codec_options(write_codec_options());
        ends_array
            .store_metadata()
            .map_err(|e| zerr(ENDS_KEY, &e))?;
        build_group(&store, "/data", Map::new())
            .store_metadata()
            .map_err(|e| zerr("data/zarr.json", &e))?;
        // The root metadata last: a store with a root is complete.
        build_group(&store, "/", attrs.clone())
            .store_metadata()
            .map_err(|e| zerr("zarr.json", &e))?;

        Ok(StoreWriter {
            path: path.to_path_buf(),
            store,
            attrs,
            ends: Vec::new(),
            ends_array,
            keys: BTreeMap::new(),
            crash_at: None,
            poisoned: false,
            _lock: lock,
        })
    }

    /// Reopens a store written by manirep to append to it. Frames written past the last
    /// episode end (an append that was cut off) are truncated.
    pub fn open_append(path: &Path) -> Result<Self, StoreError> {
        let (store, root) = open_root(path)?;
        let attrs = group_attrs(&root).clone();
        if zarr_version_of_group(&root) != 3 || !attrs.contains_key(STORE_FORMAT_ATTR) {
            return Err(invalid(
                path,
                format!(
                    "not a manirep store (no '{STORE_FORMAT_ATTR}' root attribute); only stores written by manirep can be appended to"
                ),
            ));
        }
        match attrs.get(STORE_FORMAT_ATTR).and_then(Value::as_u64) {
            Some(STORE_FORMAT_VERSION) => {}
            other => {
                return Err(invalid(
                    path,
                    format!(
                        "unsupported '{STORE_FORMAT_ATTR}' version {other:?} (this build writes {STORE_FORMAT_VERSION})"
                    ),
                ));
            }
        }
        let lock = lock_store(path)?;
        let mut ends_array: WriteArray =
            Array::open(store.clone(), "/meta/episode_ends").map_err(|e| {
                key_err(
                    path,
                    ENDS_KEY,
                    format!("unreadable metadata: {}", one_line(e)),
                )
            })?;
        ends_array.set_codec_options(write_codec_options());
        let readable: Arc<dyn ReadableStorageTraits> = store.clone();
        let ends_read = Array::open(readable, "/meta/episode_ends").map_err(|e| {
            key_err(
                path,
                ENDS_KEY,
                format!("unreadable metadata: {}", one_line(e)),
            )
        })?;
        let ends = validate_ends(path, &read_ends_raw(path, &ends_read)?)?;
        let num_frames = ends.last().copied().unwrap_or(0);

        let data_group = Group::open(store.clone(), "/data")
            .map_err(|e| invalid(path, format!("data/zarr.json unreadable: {}", one_line(e))))?;
        let schema = parse_schema(path, data_group.attributes())?.unwrap_or_default();

        let mut w = StoreWriter {
            path: path.to_path_buf(),
            store: store.clone(),
            attrs,
            ends,
            ends_array,
            keys: BTreeMap::new(),
            crash_at: None,
            poisoned: false,
            _lock: lock,
        };

        if w.ends.is_empty() {
            // No finished episode: whatever is under data/ is debris of a cut-off first
            // append. Clear it so that the next episode fixes the key set afresh: first the
            // recorded key set (so no crash leaves a key set naming erased arrays), then the
            // arrays.
            if !schema.is_empty() {
                build_group(&store, "/data", Map::new())
                    .store_metadata()
                    .map_err(|e| {
                        invalid(
                            path,
                            format!("cannot write data/zarr.json: {}", one_line(e)),
                        )
                    })?;
            }
            for name in list_array_dirs(path, &path.join("data"))? {
                store
                    .erase_prefix(
                        &StorePrefix::new(format!("data/{name}/"))
                            .map_err(|e| invalid(path, one_line(e)))?,
                    )
                    .map_err(|e| {
                        key_err(
                            path,
                            &data_key(&name),
                            format!("cannot erase: {}", one_line(e)),
                        )
                    })?;
            }
            return Ok(w);
        }
        if schema.is_empty() {
            return Err(invalid(
                path,
                format!(
                    "data/zarr.json records no keys ('{KEYS_ATTR}') but the store has episodes"
                ),
            ));
        }

        for (name, s) in schema {
            let key = data_key(&name);
            let mut array: WriteArray =
                Array::open(store.clone(), &format!("/{key}")).map_err(|e| {
                    key_err(
                        path,
                        &key,
                        format!("missing or unreadable: {}", one_line(e)),
                    )
                })?;
            array.set_codec_options(write_codec_options());
            let shape = array.shape().to_vec();
            let stored = shape.first().copied().unwrap_or(0) as usize;
            if DType::from_zarr(array.data_type()) != Some(s.dtype)
                || shape
                    .get(1..)
                    .map(|f| f.iter().map(|&d| d as usize).collect::<Vec<_>>())
                    != Some(s.shape.clone())
            {
                return Err(key_err(
                    path,
                    &key,
                    "array does not match the dtype and shape recorded in data/zarr.json",
                ));
            }
            if stored < num_frames {
                return Err(key_err(
                    path,
                    &key,
                    format!("has {stored} frames but meta/episode_ends ends at {num_frames}"),
                ));
            }
            if stored > num_frames {
                array
                    .set_shape(shape_u64(num_frames, &s.shape))
                    .map_err(|e| key_err(path, &key, one_line(e)))?;
                array.store_metadata().map_err(|e| {
                    key_err(path, &key, format!("cannot truncate: {}", one_line(e)))
                })?;
            }
            w.keys.insert(name, WriteKey { schema: s, array });
        }
        Ok(w)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn num_episodes(&self) -> usize {
        self.ends.len()
    }

    pub fn num_frames(&self) -> usize {
        self.ends.last().copied().unwrap_or(0)
    }

    /// The root attributes as they are now.
    pub fn attrs(&self) -> &Map<String, Value> {
        &self.attrs
    }

    /// Sets one root attribute (written at once). `manirep_store` is reserved.
    pub fn set_attr(&mut self, key: &str, value: Value) -> Result<(), StoreError> {
        self.check_usable()?;
        if key == STORE_FORMAT_ATTR {
            return Err(invalid(
                &self.path,
                format!("root attribute '{STORE_FORMAT_ATTR}' is reserved"),
            ));
        }
        let mut attrs = self.attrs.clone();
        attrs.insert(key.to_string(), value);
        build_group(&self.store, "/", attrs.clone())
            .store_metadata()
            .map_err(|e| {
                invalid(
                    &self.path,
                    format!("cannot write zarr.json: {}", one_line(e)),
                )
            })?;
        self.attrs = attrs;
        Ok(())
    }

    /// Whether every file is fsynced before it is renamed into place (default `true`).
    /// With `false` appends are faster (about twice, for bulk imports) and still safe
    /// against a killed process, since renames stay atomic, but not against power loss or
    /// an operating-system crash.
    pub fn set_sync(&mut self, sync: bool) {
        self.store.sync.store(sync, Ordering::Relaxed);
    }

    /// Test hook: make the next `append_episode` stop at `point` as if killed there.
    #[doc(hidden)]
    pub fn crash_at(&mut self, point: Option<CrashPoint>) {
        self.crash_at = point;
    }

    fn check_usable(&self) -> Result<(), StoreError> {
        if self.poisoned {
            return Err(invalid(
                &self.path,
                "writer was interrupted; reopen the store with StoreWriter::open_append",
            ));
        }
        Ok(())
    }

    fn crash_point(&mut self, here: CrashPoint) -> Result<(), StoreError> {
        if self.crash_at == Some(here) {
            self.poisoned = true;
            return Err(StoreError::Interrupted {
                path: self.path.clone(),
                point: here,
            });
        }
        Ok(())
    }

    /// Validates an episode against itself and against the store's key set.
    fn validate(&self, ep: &Episode) -> Result<usize, StoreError> {
        let path = &self.path;
        if ep.arrays.is_empty() {
            return Err(invalid(path, "episode has no arrays"));
        }
        let mut frames: Option<(&str, usize)> = None;
        for (name, a) in &ep.arrays {
            validate_key_name(path, name)?;
            let key = data_key(name);
            if a.shape.is_empty() {
                return Err(key_err(
                    path,
                    &key,
                    "has shape [] (needs a frame dimension first)",
                ));
            }
            let count: usize = a.shape.iter().product();
            if a.values.len() != count {
                return Err(key_err(
                    path,
                    &key,
                    format!(
                        "has {} values but shape {:?} needs {count}",
                        a.values.len(),
                        a.shape
                    ),
                ));
            }
            match frames {
                None => frames = Some((name, a.shape[0])),
                Some((first, t)) if t != a.shape[0] => {
                    return Err(key_err(
                        path,
                        &key,
                        format!(
                            "has {} frames but key 'data/{first}' has {t} (every key of an episode has the same frames)",
                            a.shape[0]
                        ),
                    ));
                }
                Some(_) => {}
            }
        }
        let t = frames.map_or(0, |(_, t)| t);
        if t == 0 {
            return Err(invalid(path, "episode has 0 frames"));
        }
        if !self.keys.is_empty() {
            for (name, k) in &self.keys {
                let key = data_key(name);
                let Some(a) = ep.arrays.get(name) else {
                    return Err(key_err(
                        path,
                        &key,
                        "is missing from the episode (every episode must supply every key of the store: those of its first episode and any added later, e.g. by annotation; annotate after collecting)",
                    ));
                };
                if a.dtype() != k.schema.dtype {
                    return Err(key_err(
                        path,
                        &key,
                        format!(
                            "episode has dtype {} but the store holds {}",
                            a.dtype(),
                            k.schema.dtype
                        ),
                    ));
                }
                if a.frame_shape() != k.schema.shape.as_slice() {
                    return Err(key_err(
                        path,
                        &key,
                        format!(
                            "episode has per-frame shape {:?} but the store holds {:?}",
                            a.frame_shape(),
                            k.schema.shape
                        ),
                    ));
                }
            }
            if let Some(extra) = ep.arrays.keys().find(|n| !self.keys.contains_key(*n)) {
                return Err(key_err(
                    path,
                    &data_key(extra),
                    format!(
                        "is not in the store (its keys, fixed by the first episode: {})",
                        self.keys.keys().cloned().collect::<Vec<_>>().join(", ")
                    ),
                ));
            }
        }
        Ok(t)
    }

    /// Appends one episode: every array's chunks, then their shapes, then
    /// `meta/episode_ends` (the commit). The first episode fixes the key set, dtypes and
    /// per-frame shapes; later ones must match.
    pub fn append_episode(&mut self, ep: &Episode) -> Result<(), StoreError> {
        self.check_usable()?;
        let t = self.validate(ep)?;
        let first = self.keys.is_empty();
        if first {
            let mut keys = BTreeMap::new();
            for (name, a) in &ep.arrays {
                let key = data_key(name);
                // No episode is finished yet, so anything already there is debris of an
                // earlier failed attempt; clear it so that no old chunk is read back.
                let prefix = StorePrefix::new(format!("{key}/"))
                    .map_err(|e| key_err(&self.path, &key, one_line(e)))?;
                self.store.erase_prefix(&prefix).map_err(|e| {
                    key_err(&self.path, &key, format!("cannot erase: {}", one_line(e)))
                })?;
                let schema = KeySchema {
                    dtype: a.dtype(),
                    shape: a.frame_shape().to_vec(),
                };
                let array =
                    new_array(&self.store, &format!("/{key}"), &schema, 0).map_err(|e| {
                        key_err(
                            &self.path,
                            &key,
                            format!("cannot create array: {}", one_line(e)),
                        )
                    })?;
                keys.insert(name.clone(), WriteKey { schema, array });
            }
            self.keys = keys;
        }
        let result = self.append_validated(ep, t, first);
        if result.is_err() && !self.poisoned {
            // Put the in-memory view back to the last finished episode (the files already
            // are: nothing is committed before meta/episode_ends).
            let n = self.num_frames();
            if first {
                self.keys.clear();
            } else {
                for k in self.keys.values_mut() {
                    let _ = k.array.set_shape(shape_u64(n, &k.schema.shape));
                }
            }
            let _ = self.ends_array.set_shape(vec![self.ends.len() as u64]);
        }
        result
    }

    fn append_validated(&mut self, ep: &Episode, t: usize, first: bool) -> Result<(), StoreError> {
        let n = self.num_frames();
        let path = self.path.clone();

        // 1. Chunks of every array, past the stored shapes (invisible until step 2).
        for (name, k) in self.keys.iter_mut() {
            let key = data_key(name);
            let a = &ep.arrays[name];
            k.array
                .set_shape(shape_u64(n + t, &k.schema.shape))
                .map_err(|e| key_err(&path, &key, one_line(e)))?;
            let sub = subset(n..n + t, &k.schema.shape);
            store_values(&k.array, &sub, &a.values).map_err(|e| {
                key_err(
                    &path,
                    &key,
                    format!("cannot write frames {n}..{}: {}", n + t, one_line(e)),
                )
            })?;
        }
        self.crash_point(CrashPoint::AfterData)?;

        // 2. The extended shapes.
        let mut wrote_first = false;
        for (name, k) in &self.keys {
            k.array.store_metadata().map_err(|e| {
                key_err(
                    &path,
                    &data_key(name),
                    format!("cannot write metadata: {}", one_line(e)),
                )
            })?;
            if !wrote_first {
                wrote_first = true;
                if self.crash_at == Some(CrashPoint::AfterFirstShape) {
                    self.poisoned = true;
                    return Err(StoreError::Interrupted {
                        path,
                        point: CrashPoint::AfterFirstShape,
                    });
                }
            }
        }
        if first {
            self.store_key_set()?;
        }
        self.crash_point(CrashPoint::AfterShapes)?;

        // 3. meta/episode_ends: its chunk, then its shape. The shape is the commit.
        let e = self.ends.len();
        self.ends_array
            .set_shape(vec![e as u64 + 1])
            .map_err(|err| key_err(&path, ENDS_KEY, one_line(err)))?;
        let end = (n + t) as i64;
        self.ends_array
            .store_array_subset(&subset(e..e + 1, &[]), &[end])
            .map_err(|err| key_err(&path, ENDS_KEY, format!("cannot write: {}", one_line(err))))?;
        self.crash_point(CrashPoint::AfterEndsData)?;
        self.ends_array.store_metadata().map_err(|err| {
            key_err(
                &path,
                ENDS_KEY,
                format!("cannot write metadata: {}", one_line(err)),
            )
        })?;
        self.ends.push(n + t);
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------
// Adding keys to a store with episodes
// ---------------------------------------------------------------------------------------------

impl StoreWriter {
    /// Adds a new key holding one value per frame already in the store (`data.shape[0]` must
    /// be [`num_frames`](Self::num_frames)), crash-safely (see the module documentation).
    /// Refuses a key the store has; [`replace_array`](Self::replace_array) overwrites one.
    /// Chunking and compression are those of every other array.
    pub fn add_array(&mut self, key: &str, data: &ArrayData) -> Result<KeyInfo, StoreError> {
        self.put_array(key, data, false)
    }

    /// Like [`add_array`](Self::add_array), but replaces the key if the store has it (its
    /// dtype and per-frame shape may change).
    pub fn replace_array(&mut self, key: &str, data: &ArrayData) -> Result<KeyInfo, StoreError> {
        self.put_array(key, data, true)
    }

    fn put_array(
        &mut self,
        key: &str,
        data: &ArrayData,
        replace: bool,
    ) -> Result<KeyInfo, StoreError> {
        let name = key.strip_prefix("data/").unwrap_or(key);
        let count: usize = data.shape.iter().product();
        if data.shape.is_empty() || data.values.len() != count {
            return Err(key_err(
                &self.path,
                &data_key(name),
                format!(
                    "has {} values but shape {:?} needs {count} (and a frame dimension first)",
                    data.values.len(),
                    data.shape
                ),
            ));
        }
        if data.num_frames() != self.num_frames() {
            return Err(key_err(
                &self.path,
                &data_key(name),
                format!(
                    "has {} frames but the store has {} (one value per frame)",
                    data.num_frames(),
                    self.num_frames()
                ),
            ));
        }
        let mut new = self.begin_array(name, data.dtype(), data.frame_shape(), replace)?;
        new.write(&data.values)?;
        new.finish()
    }

    /// Starts adding key `key` (dtype `dtype`, per-frame shape `frame_shape`) to a store with
    /// episodes, for values produced piece by piece: [`NewArray::write`] them in frame order,
    /// then [`NewArray::finish`] commits the key. Dropping the [`NewArray`] unfinished removes
    /// what it wrote. Refuses an existing key unless `replace`.
    ///
    /// Leftovers of an earlier add that was cut off are removed first (this writer holds the
    /// store's lock, so nothing else is writing them).
    pub fn begin_array(
        &mut self,
        key: &str,
        dtype: DType,
        frame_shape: &[usize],
        replace: bool,
    ) -> Result<NewArray<'_>, StoreError> {
        self.check_usable()?;
        let name = key.strip_prefix("data/").unwrap_or(key).to_string();
        validate_key_name(&self.path, &name)?;
        let dkey = data_key(&name);
        if self.ends.is_empty() || self.keys.is_empty() {
            return Err(key_err(
                &self.path,
                &dkey,
                "cannot be added: the store has no episodes (keys are added after collection)",
            ));
        }
        if self.keys.contains_key(&name) && !replace {
            return Err(key_err(
                &self.path,
                &dkey,
                "already exists (ask to replace it to overwrite)",
            ));
        }
        let elems: usize = frame_shape.iter().product();
        if elems == 0 {
            return Err(key_err(
                &self.path,
                &dkey,
                format!("per-frame shape {frame_shape:?} holds no values"),
            ));
        }
        self.remove_add_leftovers()?;
        let n = self.store.counter.fetch_add(1, Ordering::Relaxed);
        let tmp = format!("{TMP_ARRAY_PREFIX}{name}-{}-{n}", std::process::id());
        let schema = KeySchema {
            dtype,
            shape: frame_shape.to_vec(),
        };
        let total = self.num_frames();
        let array =
            new_array(&self.store, &format!("/data/{tmp}"), &schema, total).map_err(|e| {
                key_err(
                    &self.path,
                    &dkey,
                    format!("cannot create array: {}", one_line(e)),
                )
            })?;
        let chunk_frames = frames_per_chunk(&schema.shape, dtype) as usize;
        Ok(NewArray {
            writer: self,
            name,
            tmp,
            pending: Values::empty(dtype),
            schema,
            array,
            total,
            written: 0,
            flushed: 0,
            elems,
            chunk_frames,
            finished: false,
        })
    }

    /// Removes `data/.tmp-*` directories: arrays whose adding was cut off.
    fn remove_add_leftovers(&self) -> Result<(), StoreError> {
        let dir = self.path.join("data");
        let rd = std::fs::read_dir(&dir)
            .map_err(|e| io_err(&self.path, format!("cannot list {}", dir.display()), e))?;
        for entry in rd.flatten() {
            let fname = entry.file_name().to_string_lossy().into_owned();
            if fname.starts_with(TMP_ARRAY_PREFIX) && entry.path().is_dir() {
                std::fs::remove_dir_all(entry.path()).map_err(|e| {
                    io_err(
                        &self.path,
                        format!("cannot remove leftover {}", entry.path().display()),
                        e,
                    )
                })?;
            }
        }
        Ok(())
    }

    /// Writes the key set of `data/zarr.json` from `self.keys`, keeping its other attributes.
    fn store_key_set(&self) -> Result<(), StoreError> {
        let path = &self.path;
        let mut attrs = Group::open(self.store.clone(), "/data")
            .map(|g| g.attributes().clone())
            .map_err(|e| invalid(path, format!("data/zarr.json unreadable: {}", one_line(e))))?;
        let schema: BTreeMap<&String, &KeySchema> =
            self.keys.iter().map(|(n, k)| (n, &k.schema)).collect();
        attrs.insert(
            KEYS_ATTR.to_string(),
            serde_json::to_value(schema).expect("schema serialises"),
        );
        build_group(&self.store, "/data", attrs)
            .store_metadata()
            .map_err(|e| {
                invalid(
                    path,
                    format!("cannot write data/zarr.json: {}", one_line(e)),
                )
            })
    }

    /// Moves the finished array `data/<tmp>` into place as key `name` and records it.
    fn commit_array(&mut self, name: &str, tmp: &str, schema: KeySchema) -> Result<(), StoreError> {
        let path = self.path.clone();
        let dkey = data_key(name);
        let data_dir = path.join("data");
        let target = data_dir.join(name);
        if self.keys.remove(name).is_some() {
            // Replacing: the key leaves the key set first, so that no crash below leaves a
            // key set naming a missing or half-moved array.
            self.store_key_set()?;
        }
        // The old array, or a directory renamed into place by an add that was cut off before
        // its commit (the key set does not name it).
        if target.exists() {
            std::fs::remove_dir_all(&target)
                .map_err(|e| io_err(&path, format!("cannot remove old {dkey}"), e))?;
        }
        self.crash_point(CrashPoint::AddBeforeRename)?;
        std::fs::rename(data_dir.join(tmp), &target)
            .map_err(|e| io_err(&path, format!("cannot move {dkey} into place"), e))?;
        if self.store.sync.load(Ordering::Relaxed)
            && let Ok(d) = std::fs::File::open(&data_dir)
        {
            let _ = d.sync_all();
        }
        self.crash_point(CrashPoint::AddAfterRename)?;
        let mut array: WriteArray = Array::open(self.store.clone(), &format!("/{dkey}"))
            .map_err(|e| key_err(&path, &dkey, format!("cannot reopen: {}", one_line(e))))?;
        array.set_codec_options(write_codec_options());
        self.keys
            .insert(name.to_string(), WriteKey { schema, array });
        // The commit.
        if let Err(e) = self.store_key_set() {
            self.keys.remove(name);
            return Err(e);
        }
        Ok(())
    }
}

/// A key being added to a store ([`StoreWriter::begin_array`]): values go to a temporary
/// array, chunk by chunk, and [`finish`](Self::finish) moves it into place.
pub struct NewArray<'w> {
    writer: &'w mut StoreWriter,
    name: String,
    /// Directory name under `data/` while being written.
    tmp: String,
    schema: KeySchema,
    array: WriteArray,
    /// Frames to write (the store's).
    total: usize,
    /// Frames received.
    written: usize,
    /// Frames stored to chunks.
    flushed: usize,
    /// Received values not yet stored (less than a chunk).
    pending: Values,
    /// Values per frame.
    elems: usize,
    chunk_frames: usize,
    finished: bool,
}

impl fmt::Debug for NewArray<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("NewArray")
            .field("key", &self.name)
            .field("written", &self.written)
            .field("total", &self.total)
            .finish()
    }
}

impl NewArray<'_> {
    fn err(&self, msg: impl Into<String>) -> StoreError {
        key_err(&self.writer.path, &data_key(&self.name), msg)
    }

    /// Frames written so far.
    pub fn frames_written(&self) -> usize {
        self.written
    }

    /// Appends the values of the next frames (a whole number of frames, row-major).
    pub fn write(&mut self, values: &Values) -> Result<(), StoreError> {
        if values.dtype() != self.schema.dtype {
            return Err(self.err(format!(
                "values are {} but the key is {}",
                values.dtype(),
                self.schema.dtype
            )));
        }
        if !values.len().is_multiple_of(self.elems) {
            return Err(self.err(format!(
                "{} values are not a whole number of frames of {:?}",
                values.len(),
                self.schema.shape
            )));
        }
        let n = values.len() / self.elems;
        if self.written + n > self.total {
            return Err(self.err(format!(
                "has {} frames but the store has {} (one value per frame)",
                self.written + n,
                self.total
            )));
        }
        self.pending.extend_from(values);
        self.written += n;
        while self.pending.len() >= self.chunk_frames * self.elems {
            let chunk = self.pending.split_front(self.chunk_frames * self.elems);
            self.store_frames(&chunk)?;
        }
        Ok(())
    }

    fn store_frames(&mut self, values: &Values) -> Result<(), StoreError> {
        let n = values.len() / self.elems;
        let (a, b) = (self.flushed, self.flushed + n);
        store_values(&self.array, &subset(a..b, &self.schema.shape), values)
            .map_err(|e| self.err(format!("cannot write frames {a}..{b}: {}", one_line(e))))?;
        self.flushed = b;
        Ok(())
    }

    /// Checks that every frame was written, then moves the array into place and records the
    /// key (the commit). The key is in the store once this returns `Ok`.
    pub fn finish(mut self) -> Result<KeyInfo, StoreError> {
        if self.written != self.total {
            return Err(self.err(format!(
                "has {} frames but the store has {} (one value per frame)",
                self.written, self.total
            )));
        }
        if !self.pending.is_empty() {
            let rest = std::mem::replace(&mut self.pending, Values::empty(self.schema.dtype));
            self.store_frames(&rest)?;
        }
        self.array
            .store_metadata()
            .map_err(|e| self.err(format!("cannot write metadata: {}", one_line(e))))?;
        let (name, tmp) = (self.name.clone(), self.tmp.clone());
        let schema = self.schema.clone();
        let result = self.writer.commit_array(&name, &tmp, schema.clone());
        // On success the temporary directory is gone; on failure Drop removes it (unless a
        // test crash point left it as a killed process would).
        self.finished = result.is_ok();
        result?;
        Ok(KeyInfo {
            name,
            dtype: schema.dtype,
            shape: std::iter::once(self.total).chain(schema.shape).collect(),
        })
    }
}

impl Drop for NewArray<'_> {
    fn drop(&mut self) {
        if !self.finished && !self.writer.poisoned {
            let _ = std::fs::remove_dir_all(self.writer.path.join("data").join(&self.tmp));
        }
    }
}

// ---------------------------------------------------------------------------------------------
// check / info
// ---------------------------------------------------------------------------------------------

/// What [`check`] found in a sound store.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct CheckReport {
    pub episodes: usize,
    pub frames: usize,
    pub keys: Vec<KeyInfo>,
}

/// Validates a store: metadata readable, `meta/episode_ends` strictly increasing and within
/// every array, every key's frames readable (and, in a manirep store, every chunk present),
/// float arrays free of NaN and infinities. The error names the first problem found.
pub fn check(path: &Path) -> Result<CheckReport, StoreError> {
    let store = EpisodeStore::open(path)?;
    let n = store.num_frames();
    for (name, k) in &store.keys {
        if n == 0 {
            continue;
        }
        let key = data_key(name);
        let array = k.array();
        let cpf = array
            .chunk_shape(&vec![0; array.dimensionality()])
            .map_err(|e| key_err(path, &key, one_line(e)))?[0]
            .get() as usize;
        if store.ours {
            // Our writer stores every chunk; a missing one is lost data.
            let mut idx = vec![0u64; array.dimensionality()];
            for c in 0..n.div_ceil(cpf) {
                idx[0] = c as u64;
                let ck = array.chunk_key(&idx);
                if !store.store.fs_path(&ck).is_file() {
                    return Err(key_err(
                        path,
                        &key,
                        format!(
                            "chunk {} (frames {}..{}) is missing",
                            ck,
                            c * cpf,
                            ((c + 1) * cpf).min(n)
                        ),
                    ));
                }
            }
        }
        let frame_elems: usize = k.frame_shape.iter().product();
        let block = (CHECK_BLOCK_BYTES / (frame_elems.max(1) * k.dtype.size()))
            .max(1)
            .div_ceil(cpf)
            * cpf;
        let mut start = 0;
        while start < n {
            let end = (start + block).min(n);
            let sub = subset(start..end, &k.frame_shape);
            let values = read_values(&*array, k.dtype, &sub).map_err(|e| {
                key_err(
                    path,
                    &key,
                    format!("cannot read frames {start}..{end}: {}", one_line(e)),
                )
            })?;
            let first_non_finite = match &values {
                Values::F32(v) => v
                    .iter()
                    .position(|x| !x.is_finite())
                    .map(|i| (i, f64::from(v[i]))),
                Values::F64(v) => v.iter().position(|x| !x.is_finite()).map(|i| (i, v[i])),
                _ => None,
            };
            if let Some((i, x)) = first_non_finite {
                let what = if x.is_nan() {
                    "NaN"
                } else if x > 0.0 {
                    "inf"
                } else {
                    "-inf"
                };
                let frame = start + i.checked_div(frame_elems).unwrap_or(0);
                return Err(StoreError::NonFinite {
                    path: path.to_path_buf(),
                    key,
                    frame,
                    what,
                });
            }
            start = end;
        }
    }
    Ok(CheckReport {
        episodes: store.num_episodes(),
        frames: n,
        keys: store.keys(),
    })
}

/// A human summary of a store: path, attributes, episodes, frames, episode lengths, keys.
pub fn info(path: &Path) -> Result<String, StoreError> {
    use std::fmt::Write as _;
    let store = EpisodeStore::open(path)?;
    let mut s = String::new();
    let kind = if store.ours {
        format!(
            "manirep store v{}, zarr v{}",
            store
                .attrs
                .get(STORE_FORMAT_ATTR)
                .map_or(Value::Null, Clone::clone),
            store.zarr_version
        )
    } else {
        format!("zarr v{}", store.zarr_version)
    };
    let _ = writeln!(s, "store: {} ({kind})", path.display());
    let user: Map<String, Value> = store
        .attrs
        .iter()
        .filter(|(k, _)| k.as_str() != STORE_FORMAT_ATTR)
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    if user.is_empty() {
        let _ = writeln!(s, "attrs: (none)");
    } else {
        let _ = writeln!(s, "attrs:");
        for (k, v) in &user {
            let mut text = v.to_string();
            if text.len() > 120 {
                let cut = (0..=117)
                    .rev()
                    .find(|&i| text.is_char_boundary(i))
                    .unwrap_or(0);
                text.truncate(cut);
                text.push_str("...");
            }
            let _ = writeln!(s, "  {k}: {text}");
        }
    }
    let mut lens: Vec<usize> = (0..store.num_episodes())
        .map(|i| store.episode_range(i).len())
        .collect();
    lens.sort_unstable();
    let _ = writeln!(s, "episodes: {}", store.num_episodes());
    let _ = writeln!(s, "frames: {}", store.num_frames());
    if !lens.is_empty() {
        let m = lens.len();
        let median = if m % 2 == 1 {
            lens[m / 2] as f64
        } else {
            (lens[m / 2 - 1] + lens[m / 2]) as f64 / 2.0
        };
        let _ = writeln!(
            s,
            "episode length: min {}, median {median}, max {}",
            lens[0],
            lens[m - 1]
        );
    }
    let keys = store.keys();
    let _ = writeln!(s, "keys: {}", keys.len());
    let width = keys.iter().map(|k| k.name.len()).max().unwrap_or(0);
    for k in &keys {
        let _ = writeln!(
            s,
            "  {:width$}  {:7}  {:?}",
            k.name,
            k.dtype.name(),
            k.shape
        );
    }
    let unfinished: Vec<String> = store
        .keys
        .iter()
        .filter(|(_, k)| k.stored_frames > store.num_frames())
        .map(|(name, k)| format!("data/{name} (+{})", k.stored_frames - store.num_frames()))
        .collect();
    if !unfinished.is_empty() {
        let _ = writeln!(
            s,
            "note: frames past the last episode end (an unfinished append; ignored): {}",
            unfinished.join(", ")
        );
    }
    Ok(s.trim_end().to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dtype_names_round_trip() {
        for d in DType::ALL {
            assert_eq!(d.name().parse::<DType>().unwrap(), d);
            assert_eq!(serde_json::to_value(d).unwrap(), Value::from(d.name()));
        }
    }

    #[test]
    fn ends_validation() {
        let p = Path::new("/s.zarr");
        assert_eq!(validate_ends(p, &[3, 5, 9]).unwrap(), vec![3, 5, 9]);
        let e = validate_ends(p, &[3, 3]).unwrap_err().to_string();
        assert_eq!(
            e,
            "store /s.zarr: meta/episode_ends[1] = 3 is not greater than meta/episode_ends[0] = 3"
        );
        assert!(validate_ends(p, &[0]).is_err());
    }

    #[test]
    fn chunking() {
        assert_eq!(
            frames_per_chunk(&[96, 96, 3], DType::U8),
            (2 << 20) / (96 * 96 * 3)
        );
        assert_eq!(frames_per_chunk(&[4096, 4096], DType::F32), 1);
    }
}

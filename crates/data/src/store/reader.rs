//! The read side: [`EpisodeStore`].

use super::*;

pub(super) struct KeyArray {
    pub(super) dtype: DType,
    pub(super) frame_shape: Vec<usize>,
    /// Frames in the array's metadata (may exceed the last episode end after a crash).
    pub(super) stored_frames: usize,
    /// Stored as float64 (imported stores only): read as float32.
    pub(super) from_f64: bool,
    pub(super) cache: ChunkCacheDecodedLruSizeLimit,
}

impl KeyArray {
    pub(super) fn array(&self) -> Arc<ReadArray> {
        self.cache.array()
    }
}

/// A store opened for reading: a snapshot of its episodes at open time.
pub struct EpisodeStore {
    pub(super) path: PathBuf,
    pub(super) store: Arc<AtomicFsStore>,
    pub(super) attrs: Map<String, Value>,
    pub(super) ends: Vec<usize>,
    pub(super) keys: BTreeMap<String, KeyArray>,
    pub(super) zarr_version: u8,
    pub(super) ours: bool,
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

pub(super) fn open_root(path: &Path) -> Result<(Arc<AtomicFsStore>, GroupMetadata), StoreError> {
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

pub(super) fn group_attrs(g: &GroupMetadata) -> &Map<String, Value> {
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

    pub(super) fn key_array(&self, key: &str) -> Result<(&str, &KeyArray), StoreError> {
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

//! The write side: [`StoreWriter`] creates stores and appends episodes.

use super::*;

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

pub(super) struct WriteKey {
    pub(super) schema: KeySchema,
    pub(super) array: WriteArray,
}

/// Appends episodes to a store. One writer per store at a time.
pub struct StoreWriter {
    pub(super) path: PathBuf,
    pub(super) store: Arc<AtomicFsStore>,
    pub(super) attrs: Map<String, Value>,
    pub(super) ends: Vec<usize>,
    pub(super) ends_array: WriteArray,
    /// Empty until the first episode fixes the key set.
    pub(super) keys: BTreeMap<String, WriteKey>,
    pub(super) crash_at: Option<CrashPoint>,
    pub(super) poisoned: bool,
    /// Exclusive advisory lock on the store directory, held while the writer lives (the OS
    /// drops it when the process dies, so a crash leaves no stale lock).
    pub(super) _lock: std::fs::File,
}

/// Takes the exclusive writer lock of the store directory.
pub(super) fn lock_store(path: &Path) -> Result<std::fs::File, StoreError> {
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

pub(super) fn build_group(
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

    pub(super) fn check_usable(&self) -> Result<(), StoreError> {
        if self.poisoned {
            return Err(invalid(
                &self.path,
                "writer was interrupted; reopen the store with StoreWriter::open_append",
            ));
        }
        Ok(())
    }

    pub(super) fn crash_point(&mut self, here: CrashPoint) -> Result<(), StoreError> {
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
    pub(super) fn validate(&self, ep: &Episode) -> Result<usize, StoreError> {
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

    pub(super) fn append_validated(
        &mut self,
        ep: &Episode,
        t: usize,
        first: bool,
    ) -> Result<(), StoreError> {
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

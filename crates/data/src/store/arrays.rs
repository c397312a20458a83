//! Adding keys to a store with episodes: [`StoreWriter::add_array`], [`StoreWriter::begin_array`].

use super::*;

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

    pub(super) fn put_array(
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
    pub(super) fn remove_add_leftovers(&self) -> Result<(), StoreError> {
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
    pub(super) fn store_key_set(&self) -> Result<(), StoreError> {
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
    pub(super) fn commit_array(
        &mut self,
        name: &str,
        tmp: &str,
        schema: KeySchema,
    ) -> Result<(), StoreError> {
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
    pub(super) writer: &'w mut StoreWriter,
    pub(super) name: String,
    /// Directory name under `data/` while being written.
    pub(super) tmp: String,
    pub(super) schema: KeySchema,
    pub(super) array: WriteArray,
    /// Frames to write (the store's).
    pub(super) total: usize,
    /// Frames received.
    pub(super) written: usize,
    /// Frames stored to chunks.
    pub(super) flushed: usize,
    /// Received values not yet stored (less than a chunk).
    pub(super) pending: Values,
    /// Values per frame.
    pub(super) elems: usize,
    pub(super) chunk_frames: usize,
    pub(super) finished: bool,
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
    pub(super) fn err(&self, msg: impl Into<String>) -> StoreError {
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

    pub(super) fn store_frames(&mut self, values: &Values) -> Result<(), StoreError> {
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

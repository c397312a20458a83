//! The filesystem storage under zarrs, with atomic whole-file writes.

use super::*;

/// `zarrs`' filesystem store, except that every write goes to a temporary file that is
/// synced and renamed over the target: a file is always either old or new, never torn.
#[derive(Debug)]
pub(super) struct AtomicFsStore {
    pub(super) inner: FilesystemStore,
    pub(super) counter: AtomicU64,
    /// fsync each file before renaming it into place (and the directory after a metadata
    /// rename): durability against power loss, not only against a killed process.
    pub(super) sync: AtomicBool,
}

impl AtomicFsStore {
    pub(super) fn new(path: &Path) -> Result<Self, StoreError> {
        let inner = FilesystemStore::new(path).map_err(|e| invalid(path, one_line(e)))?;
        Ok(AtomicFsStore {
            inner,
            counter: AtomicU64::new(0),
            sync: AtomicBool::new(true),
        })
    }

    pub(super) fn fs_path(&self, key: &StoreKey) -> PathBuf {
        self.inner.key_to_fspath(key)
    }

    pub(super) fn write_atomic(&self, target: &Path, bytes: &[u8]) -> std::io::Result<()> {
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

pub(super) type ReadArray = Array<dyn ReadableStorageTraits>;
pub(super) type WriteArray = Array<AtomicFsStore>;

/// A new, empty array for `schema` at `node` (e.g. `/data/action`): chunked along frames
/// (about [`TARGET_CHUNK_BYTES`] a chunk, full extent in the other dimensions), zstd.
/// Nothing is written until chunks or metadata are stored.
pub(super) fn new_array(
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

pub(super) fn store_values(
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

pub(super) fn write_codec_options() -> CodecOptions {
    // Write every chunk, even all-zero ones, so that `check` can tell a lost chunk file.
    CodecOptions::default().with_store_empty_chunks(true)
}

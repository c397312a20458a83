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

//! The files: `values` (element types, buffers, episodes), `error`, `adapter` (the filesystem
//! storage under zarrs), `layout` (what reader and writer share: key names, chunking, episode
//! ends), `reader` ([`EpisodeStore`]), `writer` ([`StoreWriter`]: creating, appending
//! episodes), `arrays` (adding keys), `check` (`data check` / `data info`).

mod adapter;
mod arrays;
mod check;
mod error;
mod layout;
mod reader;
mod values;
mod writer;

use adapter::*;
pub use arrays::*;
pub use check::*;
pub use error::*;
use layout::*;
pub use reader::*;
pub use values::*;
pub use writer::*;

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

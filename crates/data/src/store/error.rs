//! The store's errors: one line each, naming the store and the key.

use super::*;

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

pub(super) use crate::one_line;

pub(super) fn data_key(name: &str) -> String {
    format!("data/{name}")
}

pub(super) fn key_err(path: &Path, key: &str, msg: impl Into<String>) -> StoreError {
    StoreError::Key {
        path: path.to_path_buf(),
        key: key.to_string(),
        msg: msg.into(),
    }
}

pub(super) fn invalid(path: &Path, msg: impl Into<String>) -> StoreError {
    StoreError::Invalid {
        path: path.to_path_buf(),
        msg: msg.into(),
    }
}

pub(super) fn io_err(path: &Path, what: impl Into<String>, error: std::io::Error) -> StoreError {
    StoreError::Io {
        path: path.to_path_buf(),
        what: what.into(),
        error,
    }
}

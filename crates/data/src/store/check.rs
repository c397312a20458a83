//! `manirep data check` and `manirep data info`.

use super::*;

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

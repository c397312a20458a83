//! What the reader and the writer share: key names, chunking, episode ends, key schemas.

use super::*;

pub(super) fn validate_key_name(path: &Path, name: &str) -> Result<(), StoreError> {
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

pub(super) fn frames_per_chunk(frame_shape: &[usize], dtype: DType) -> u64 {
    let frame_bytes = frame_shape.iter().product::<usize>().max(1) * dtype.size();
    (TARGET_CHUNK_BYTES / frame_bytes).max(1) as u64
}

pub(super) fn subset(frames: Range<usize>, frame_shape: &[usize]) -> ArraySubset {
    let ranges: Vec<Range<u64>> = std::iter::once(frames.start as u64..frames.end as u64)
        .chain(frame_shape.iter().map(|&d| 0..d as u64))
        .collect();
    ArraySubset::new_with_ranges(&ranges)
}

pub(super) fn shape_u64(n: usize, frame_shape: &[usize]) -> Vec<u64> {
    std::iter::once(n as u64)
        .chain(frame_shape.iter().map(|&d| d as u64))
        .collect()
}

pub(super) fn read_values<S: ?Sized + ReadableStorageTraits + 'static>(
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
pub(super) fn read_ends_raw(path: &Path, array: &ReadArray) -> Result<Vec<i64>, StoreError> {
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
pub(super) fn validate_ends(path: &Path, raw: &[i64]) -> Result<Vec<usize>, StoreError> {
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
pub(super) struct KeySchema {
    pub(super) dtype: DType,
    pub(super) shape: Vec<usize>,
}

pub(super) fn parse_schema(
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

pub(super) fn zarr_version_of_group(g: &GroupMetadata) -> u8 {
    match g {
        GroupMetadata::V3(_) => 3,
        GroupMetadata::V2(_) => 2,
    }
}

/// Names of the children of `dir` that hold Zarr array metadata (v3 or v2), sorted.
pub(super) fn list_array_dirs(path: &Path, dir: &Path) -> Result<Vec<String>, StoreError> {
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

//! Element types, value buffers, arrays of frames and episodes.

use super::*;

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

    pub(super) fn to_zarr(self) -> DataType {
        match self {
            DType::U8 => zdt::uint8(),
            DType::F32 => zdt::float32(),
            DType::I32 => zdt::int32(),
            DType::I64 => zdt::int64(),
            DType::F64 => zdt::float64(),
        }
    }

    pub(super) fn from_zarr(dt: &DataType) -> Option<DType> {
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

    /// The values converted to `f64` (`i64` beyond 2^53 loses precision).
    pub fn to_f64(&self) -> Vec<f64> {
        match self {
            Values::U8(v) => v.iter().map(|&x| f64::from(x)).collect(),
            Values::F32(v) => v.iter().map(|&x| f64::from(x)).collect(),
            Values::I32(v) => v.iter().map(|&x| f64::from(x)).collect(),
            Values::I64(v) => v.iter().map(|&x| x as f64).collect(),
            Values::F64(v) => v.clone(),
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
    pub(super) fn extend_from(&mut self, other: &Values) -> bool {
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
    pub(super) fn split_front(&mut self, n: usize) -> Values {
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

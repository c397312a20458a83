//! The worker protocol, version 1 (`docs/WORKER.md`): a little-endian `u32` header length, a
//! JSON header object, then the raw bytes of the arrays the header lists under `"arrays"`
//! (`{"name", "dtype", "shape"}` each), concatenated in that order, C order, little-endian.
//! Requests and replies share the framing; no pickle, nothing executable crosses the pipe.

use manirep_data::store::{ArrayData, Values};
use serde_json::{Map, Value, json};
use std::io::{self, Read, Write};

/// The protocol version this side speaks; the worker announces its own in its hello.
pub const VERSION: u64 = 1;

/// Largest header accepted, so a corrupt length cannot make us allocate gigabytes.
const MAX_HEADER: usize = 64 << 20;
/// Largest array accepted (a batch of renders is megabytes); a corrupt shape is refused.
const MAX_ARRAY: usize = 4 << 30;

/// Bytes of `shape` elements of `dtype`; `None` when that overflows.
fn byte_len(dtype: DType, shape: &[usize]) -> Option<usize> {
    shape
        .iter()
        .try_fold(dtype.size(), |acc, &d| acc.checked_mul(d))
}

/// Element types that cross the pipe.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DType {
    Bool,
    U8,
    I8,
    U16,
    I16,
    U32,
    I32,
    U64,
    I64,
    F32,
    F64,
}

impl DType {
    pub const ALL: [DType; 11] = [
        DType::Bool,
        DType::U8,
        DType::I8,
        DType::U16,
        DType::I16,
        DType::U32,
        DType::I32,
        DType::U64,
        DType::I64,
        DType::F32,
        DType::F64,
    ];

    pub fn name(self) -> &'static str {
        match self {
            DType::Bool => "bool",
            DType::U8 => "u8",
            DType::I8 => "i8",
            DType::U16 => "u16",
            DType::I16 => "i16",
            DType::U32 => "u32",
            DType::I32 => "i32",
            DType::U64 => "u64",
            DType::I64 => "i64",
            DType::F32 => "f32",
            DType::F64 => "f64",
        }
    }

    pub fn size(self) -> usize {
        match self {
            DType::Bool | DType::U8 | DType::I8 => 1,
            DType::U16 | DType::I16 => 2,
            DType::U32 | DType::I32 | DType::F32 => 4,
            DType::U64 | DType::I64 | DType::F64 => 8,
        }
    }

    pub fn parse(name: &str) -> Option<DType> {
        DType::ALL.into_iter().find(|d| d.name() == name)
    }
}

/// An n-dimensional array as little-endian bytes.
#[derive(Clone, Debug, PartialEq)]
pub struct Array {
    pub dtype: DType,
    pub shape: Vec<usize>,
    pub bytes: Vec<u8>,
}

macro_rules! typed_access {
    ($from:ident, $to:ident, $t:ty, $dtype:ident) => {
        /// An array of these values.
        pub fn $from(shape: Vec<usize>, values: &[$t]) -> Array {
            let bytes = values.iter().flat_map(|v| v.to_le_bytes()).collect();
            Array::new(DType::$dtype, shape, bytes).expect("length matches shape")
        }
        /// The values, if the array has this dtype.
        pub fn $to(&self) -> Option<Vec<$t>> {
            const N: usize = std::mem::size_of::<$t>();
            (self.dtype == DType::$dtype).then(|| {
                self.bytes
                    .chunks_exact(N)
                    .map(|c| <$t>::from_le_bytes(c.try_into().expect("chunk of N")))
                    .collect()
            })
        }
    };
}

impl Array {
    /// Checks that `bytes` holds exactly `shape`'s elements.
    pub fn new(dtype: DType, shape: Vec<usize>, bytes: Vec<u8>) -> Result<Array, String> {
        let want = byte_len(dtype, &shape)
            .ok_or_else(|| format!("array of {} {shape:?} overflows", dtype.name()))?;
        if bytes.len() != want {
            return Err(format!(
                "array of {} {shape:?} needs {want} bytes, has {}",
                dtype.name(),
                bytes.len()
            ));
        }
        Ok(Array {
            dtype,
            shape,
            bytes,
        })
    }

    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    typed_access!(from_u8, to_u8, u8, U8);
    typed_access!(from_i32, to_i32, i32, I32);
    typed_access!(from_i64, to_i64, i64, I64);
    typed_access!(from_f32, to_f32, f32, F32);
    typed_access!(from_f64, to_f64, f64, F64);

    /// Every numeric dtype read as `f64` (bools as 0/1).
    pub fn to_f64_lossy(&self) -> Vec<f64> {
        let n = self.dtype.size();
        self.bytes
            .chunks_exact(n)
            .map(|c| match self.dtype {
                DType::Bool | DType::U8 => f64::from(c[0]),
                DType::I8 => f64::from(c[0] as i8),
                DType::U16 => f64::from(u16::from_le_bytes([c[0], c[1]])),
                DType::I16 => f64::from(i16::from_le_bytes([c[0], c[1]])),
                DType::U32 => f64::from(u32::from_le_bytes(c.try_into().expect("4"))),
                DType::I32 => f64::from(i32::from_le_bytes(c.try_into().expect("4"))),
                DType::U64 => u64::from_le_bytes(c.try_into().expect("8")) as f64,
                DType::I64 => i64::from_le_bytes(c.try_into().expect("8")) as f64,
                DType::F32 => f64::from(f32::from_le_bytes(c.try_into().expect("4"))),
                DType::F64 => f64::from_le_bytes(c.try_into().expect("8")),
            })
            .collect()
    }

    /// The array as a store array: u8, i32, i64, f32 and f64 keep their values; other
    /// integers widen to i64, bools become u8.
    pub fn to_store(&self) -> ArrayData {
        let values = match self.dtype {
            DType::U8 | DType::Bool => Values::U8(self.bytes.clone()),
            DType::I32 => Values::I32(self.to_i32().expect("i32")),
            DType::F32 => Values::F32(self.to_f32().expect("f32")),
            DType::F64 => Values::F64(self.to_f64().expect("f64")),
            _ => Values::I64(self.to_f64_lossy().iter().map(|&v| v as i64).collect()),
        };
        ArrayData::new(self.shape.clone(), values)
    }
}

/// One message: a JSON header and named arrays.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Message {
    pub header: Map<String, Value>,
    pub arrays: Vec<(String, Array)>,
}

impl Message {
    /// A request for `cmd` with the given header fields (an object).
    pub fn command(cmd: &str, fields: Value) -> Message {
        let mut header = match fields {
            Value::Object(m) => m,
            _ => Map::new(),
        };
        header.insert("cmd".into(), json!(cmd));
        Message {
            header,
            arrays: Vec::new(),
        }
    }

    pub fn with_array(mut self, name: &str, array: Array) -> Message {
        self.arrays.push((name.to_string(), array));
        self
    }

    pub fn array(&self, name: &str) -> Option<&Array> {
        self.arrays.iter().find(|(n, _)| n == name).map(|(_, a)| a)
    }

    pub fn get(&self, key: &str) -> Option<&Value> {
        self.header.get(key)
    }

    /// Writes the message and flushes.
    pub fn write_to(&self, out: &mut impl Write) -> io::Result<()> {
        let mut header = self.header.clone();
        let specs: Vec<Value> = self
            .arrays
            .iter()
            .map(|(name, a)| json!({"name": name, "dtype": a.dtype.name(), "shape": a.shape}))
            .collect();
        header.insert("arrays".into(), Value::Array(specs));
        let body = serde_json::to_vec(&header).map_err(io::Error::other)?;
        out.write_all(&(body.len() as u32).to_le_bytes())?;
        out.write_all(&body)?;
        for (_, a) in &self.arrays {
            out.write_all(&a.bytes)?;
        }
        out.flush()
    }

    /// Reads one message; `Ok(None)` at a clean end of stream (before any byte of a message).
    pub fn read_from(inp: &mut impl Read) -> io::Result<Option<Message>> {
        let mut len = [0u8; 4];
        match inp.read_exact(&mut len) {
            Err(e) if e.kind() == io::ErrorKind::UnexpectedEof => return Ok(None),
            r => r?,
        }
        let len = u32::from_le_bytes(len) as usize;
        if len > MAX_HEADER {
            return Err(bad(format!("header of {len} bytes is over the limit")));
        }
        let mut body = vec![0u8; len];
        inp.read_exact(&mut body)?;
        let header: Value =
            serde_json::from_slice(&body).map_err(|e| bad(format!("header is not JSON: {e}")))?;
        let Value::Object(mut header) = header else {
            return Err(bad("header is not a JSON object".into()));
        };
        let specs = match header.remove("arrays") {
            None => Vec::new(),
            Some(Value::Array(s)) => s,
            Some(_) => return Err(bad("\"arrays\" is not a list".into())),
        };
        let mut arrays = Vec::with_capacity(specs.len());
        for spec in specs {
            let (name, dtype, shape) = parse_spec(&spec)?;
            let want = byte_len(dtype, &shape)
                .filter(|&n| n <= MAX_ARRAY)
                .ok_or_else(|| {
                    bad(format!(
                        "array '{name}': {} {shape:?} is over the {MAX_ARRAY}-byte limit",
                        dtype.name()
                    ))
                })?;
            // Read what arrives rather than allocate what the header claims.
            let mut bytes = Vec::new();
            Read::take(&mut *inp, want as u64).read_to_end(&mut bytes)?;
            if bytes.len() != want {
                return Err(io::Error::new(
                    io::ErrorKind::UnexpectedEof,
                    format!(
                        "array '{name}': the stream ended after {} of {want} bytes",
                        bytes.len()
                    ),
                ));
            }
            arrays.push((name, Array::new(dtype, shape, bytes).map_err(bad)?));
        }
        Ok(Some(Message { header, arrays }))
    }
}

fn parse_spec(spec: &Value) -> io::Result<(String, DType, Vec<usize>)> {
    let name = spec["name"]
        .as_str()
        .ok_or_else(|| bad(format!("array spec without a name: {spec}")))?;
    let dtype = spec["dtype"]
        .as_str()
        .and_then(DType::parse)
        .ok_or_else(|| bad(format!("array '{name}': unknown dtype {}", spec["dtype"])))?;
    let shape = spec["shape"]
        .as_array()
        .and_then(|s| s.iter().map(|d| d.as_u64().map(|d| d as usize)).collect())
        .ok_or_else(|| {
            bad(format!(
                "array '{name}': shape {} is not a list of sizes",
                spec["shape"]
            ))
        })?;
    Ok((name.to_string(), dtype, shape))
}

fn bad(msg: String) -> io::Error {
    io::Error::new(io::ErrorKind::InvalidData, msg)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn message_round_trips_through_bytes() {
        let m = Message::command("step", json!({"render": false}))
            .with_array("action", Array::from_f32(vec![2], &[0.5, -1.0]))
            .with_array("state", Array::from_f64(vec![1, 3], &[1.0, 2.0, 3.0]))
            .with_array("empty", Array::from_u8(vec![0, 4], &[]));
        let mut buf = Vec::new();
        m.write_to(&mut buf).unwrap();
        let back = Message::read_from(&mut buf.as_slice()).unwrap().unwrap();
        assert_eq!(back, m);
        assert!(Message::read_from(&mut &buf[..0]).unwrap().is_none());
    }

    #[test]
    fn corrupt_streams_are_errors() {
        let mut buf = Vec::new();
        Message::command("x", json!({}))
            .with_array("a", Array::from_i32(vec![4], &[1, 2, 3, 4]))
            .write_to(&mut buf)
            .unwrap();
        // Truncated payload.
        assert!(Message::read_from(&mut &buf[..buf.len() - 1]).is_err());
        // Absurd header length.
        let huge = (u32::MAX).to_le_bytes();
        assert!(Message::read_from(&mut &huge[..]).is_err());
        // Unknown dtype.
        let body = br#"{"arrays":[{"name":"a","dtype":"c64","shape":[1]}]}"#;
        let mut bytes = (body.len() as u32).to_le_bytes().to_vec();
        bytes.extend_from_slice(body);
        let err = Message::read_from(&mut bytes.as_slice()).unwrap_err();
        assert!(err.to_string().contains("unknown dtype"), "{err}");
    }
}

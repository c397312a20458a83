//! Parquet files as columns of frames: numbers of one store dtype, or images.

use std::borrow::Cow;
use std::fs::File;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use arrow_array::cast::AsArray;
use arrow_array::types::*;
use arrow_array::{Array, ArrayRef, RecordBatch, StructArray};
use arrow_schema::DataType;
use manirep_data::store::{DType, Values};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

/// One Parquet file, read whole.
pub struct Table {
    pub path: PathBuf,
    batches: Vec<RecordBatch>,
    rows: usize,
}

impl Table {
    pub fn read(path: &Path) -> Result<Table> {
        let file = File::open(path).with_context(|| format!("{}: cannot open", path.display()))?;
        let reader = ParquetRecordBatchReaderBuilder::try_new(file)
            .and_then(|b| b.with_batch_size(8192).build())
            .with_context(|| format!("{}: not a readable Parquet file", path.display()))?;
        let batches = reader
            .collect::<Result<Vec<_>, _>>()
            .with_context(|| format!("{}: corrupt Parquet data", path.display()))?;
        let rows = batches.iter().map(RecordBatch::num_rows).sum();
        Ok(Table {
            path: path.to_path_buf(),
            batches,
            rows,
        })
    }

    pub fn num_rows(&self) -> usize {
        self.rows
    }

    /// The column in each batch; an error names the file and the column.
    pub fn column(&self, name: &str) -> Result<Vec<&ArrayRef>> {
        self.batches
            .iter()
            .map(|b| {
                b.column_by_name(name)
                    .with_context(|| format!("{}: no column '{name}'", self.path.display()))
            })
            .collect()
    }

    /// Batch and row within it of table row `row`.
    fn locate(&self, mut row: usize) -> (usize, usize) {
        for (i, b) in self.batches.iter().enumerate() {
            if row < b.num_rows() {
                return (i, row);
            }
            row -= b.num_rows();
        }
        panic!("row {row} past the end of {}", self.path.display())
    }

    /// An integer column, one value per row.
    pub fn i64s(&self, name: &str) -> Result<Vec<i64>> {
        match self.scalars(name, DType::I64)? {
            Values::I64(v) => Ok(v),
            _ => unreachable!("filled as int64"),
        }
    }

    /// A floating-point column, one value per row.
    pub fn f64s(&self, name: &str) -> Result<Vec<f64>> {
        match self.scalars(name, DType::F64)? {
            Values::F64(v) => Ok(v),
            _ => unreachable!("filled as float64"),
        }
    }

    /// Every row's single value, as `dtype`.
    fn scalars(&self, name: &str, dtype: DType) -> Result<Values> {
        let mut out = Values::empty(dtype);
        let mut row = 0;
        for col in self.column(name)? {
            for r in 0..col.len() {
                leaves(&**col, r, &mut out).with_context(|| self.at(name, row))?;
                row += 1;
                if out.len() != row {
                    bail!("{}: not one {} value", self.at(name, row - 1), dtype.name());
                }
            }
        }
        Ok(out)
    }

    /// A column of strings (`string`, `large_string`), or of lists of strings (each row's list).
    pub fn strings(&self, name: &str) -> Result<Vec<Vec<String>>> {
        let mut out = Vec::with_capacity(self.rows);
        for col in self.column(name)? {
            for r in 0..col.len() {
                out.push(strings_of(&**col, r).with_context(|| self.at(name, r))?);
            }
        }
        Ok(out)
    }

    /// The first string column's values (pandas writes a DataFrame's index as one).
    pub fn first_string_column(&self) -> Result<Vec<String>> {
        let schema = self
            .batches
            .first()
            .with_context(|| format!("{}: no rows", self.path.display()))?
            .schema();
        let field = schema
            .fields()
            .iter()
            .find(|f| matches!(f.data_type(), DataType::Utf8 | DataType::LargeUtf8))
            .with_context(|| format!("{}: no string column", self.path.display()))?;
        Ok(self
            .strings(field.name())?
            .into_iter()
            .map(|mut v| v.pop().unwrap_or_default())
            .collect())
    }

    /// The values of `rows` of a numeric column, `per_row` values each, as `dtype`.
    pub fn numbers(
        &self,
        name: &str,
        rows: &[usize],
        per_row: usize,
        dtype: DType,
    ) -> Result<Values> {
        let cols = self.column(name)?;
        let mut out = Values::empty(dtype);
        for &row in rows {
            let (b, r) = self.locate(row);
            let before = out.len();
            leaves(&**cols[b], r, &mut out).with_context(|| self.at(name, row))?;
            if out.len() - before != per_row {
                bail!(
                    "{}: {} values, info.json's shape has {per_row}",
                    self.at(name, row),
                    out.len() - before
                );
            }
        }
        Ok(out)
    }

    /// The encoded image (PNG, JPEG) of each of `rows` of an `image` column: a struct of
    /// `bytes` and `path`, as the Hugging Face `datasets` library writes it. An image whose
    /// bytes are null is read from its `path` (absolute, or relative to the dataset `root`).
    pub fn image_bytes(
        &self,
        name: &str,
        rows: &[usize],
        root: &Path,
    ) -> Result<Vec<Cow<'_, [u8]>>> {
        let cols = self.column(name)?;
        rows.iter()
            .map(|&row| {
                let (b, r) = self.locate(row);
                let s = cols[b]
                    .as_struct_opt()
                    .with_context(|| format!("{}: not an image struct", self.at(name, row)))?;
                let bytes = s
                    .column_by_name("bytes")
                    .with_context(|| format!("{}: image without 'bytes'", self.at(name, row)))?;
                if bytes.is_null(r) {
                    return self.image_file(s, r, name, row, root).map(Cow::Owned);
                }
                Ok(Cow::Borrowed(match bytes.data_type() {
                    DataType::Binary => bytes.as_binary::<i32>().value(r),
                    DataType::LargeBinary => bytes.as_binary::<i64>().value(r),
                    DataType::BinaryView => bytes.as_binary_view().value(r),
                    other => bail!("{}: image bytes of type {other}", self.at(name, row)),
                }))
            })
            .collect()
    }

    /// The file an image struct's `path` names, for an image whose bytes are null.
    fn image_file(
        &self,
        s: &StructArray,
        r: usize,
        name: &str,
        row: usize,
        root: &Path,
    ) -> Result<Vec<u8>> {
        let path = s
            .column_by_name("path")
            .filter(|p| !p.is_null(r))
            .and_then(|p| strings_of(p.as_ref(), r).ok()?.into_iter().next())
            .with_context(|| {
                format!(
                    "{}: the image has neither bytes nor a path",
                    self.at(name, row)
                )
            })?;
        let file = root.join(&path);
        std::fs::read(&file).with_context(|| {
            format!(
                "{}: the image's bytes are in {}, which cannot be read",
                self.at(name, row),
                file.display()
            )
        })
    }

    fn at(&self, name: &str, row: usize) -> String {
        format!("{}: column '{name}' row {row}", self.path.display())
    }
}

/// Appends the numbers of row `r` of `a` (a number, or nested lists of numbers) to `out`,
/// converted to `out`'s dtype.
fn leaves(a: &dyn Array, r: usize, out: &mut Values) -> Result<()> {
    if a.is_null(r) {
        bail!("null value");
    }
    macro_rules! float {
        ($t:ty) => {
            push_float(out, a.as_primitive::<$t>().value(r) as f64)
        };
    }
    macro_rules! int {
        ($t:ty) => {
            push_int(out, a.as_primitive::<$t>().value(r) as i64)
        };
    }
    match a.data_type() {
        DataType::List(_) => each(&*a.as_list::<i32>().value(r), out),
        DataType::LargeList(_) => each(&*a.as_list::<i64>().value(r), out),
        DataType::FixedSizeList(..) => each(&*a.as_fixed_size_list().value(r), out),
        DataType::Float32 => float!(Float32Type),
        DataType::Float64 => float!(Float64Type),
        DataType::Float16 => push_float(out, f64::from(a.as_primitive::<Float16Type>().value(r))),
        DataType::Int8 => int!(Int8Type),
        DataType::Int16 => int!(Int16Type),
        DataType::Int32 => int!(Int32Type),
        DataType::Int64 => int!(Int64Type),
        DataType::UInt8 => int!(UInt8Type),
        DataType::UInt16 => int!(UInt16Type),
        DataType::UInt32 => int!(UInt32Type),
        DataType::UInt64 => {
            let v = a.as_primitive::<UInt64Type>().value(r);
            push_int(out, i64::try_from(v).context("uint64 beyond int64")?)
        }
        DataType::Boolean => push_int(out, a.as_boolean().value(r) as i64),
        other => bail!("values of type {other} are not numbers"),
    }
}

fn each(list: &dyn Array, out: &mut Values) -> Result<()> {
    (0..list.len()).try_for_each(|i| leaves(list, i, out))
}

fn push_float(out: &mut Values, v: f64) -> Result<()> {
    match out {
        Values::F32(x) => x.push(v as f32),
        Values::F64(x) => x.push(v),
        _ => bail!("a floating-point value in an integer feature"),
    }
    Ok(())
}

fn push_int(out: &mut Values, v: i64) -> Result<()> {
    match out {
        Values::U8(x) => x.push(u8::try_from(v).context("value outside 0..=255")?),
        Values::I32(x) => x.push(i32::try_from(v).context("value outside int32")?),
        Values::I64(x) => x.push(v),
        Values::F32(x) => x.push(v as f32),
        Values::F64(x) => x.push(v as f64),
    }
    Ok(())
}

fn strings_of(a: &dyn Array, r: usize) -> Result<Vec<String>> {
    if a.is_null(r) {
        bail!("null value");
    }
    Ok(match a.data_type() {
        DataType::Utf8 => vec![a.as_string::<i32>().value(r).to_string()],
        DataType::LargeUtf8 => vec![a.as_string::<i64>().value(r).to_string()],
        DataType::Utf8View => vec![a.as_string_view().value(r).to_string()],
        DataType::List(_) => list_strings(&*a.as_list::<i32>().value(r))?,
        DataType::LargeList(_) => list_strings(&*a.as_list::<i64>().value(r))?,
        other => bail!("values of type {other} are not strings"),
    })
}

fn list_strings(list: &dyn Array) -> Result<Vec<String>> {
    let mut out = Vec::new();
    for i in 0..list.len() {
        out.extend(strings_of(list, i)?);
    }
    Ok(out)
}

/// The store dtype a LeRobot numeric dtype is imported as.
pub fn store_dtype(dtype: &str) -> Option<DType> {
    Some(match dtype {
        "float32" | "float16" => DType::F32,
        "float64" => DType::F64,
        "int64" | "uint32" | "uint64" => DType::I64,
        "int32" | "int16" | "int8" | "uint16" => DType::I32,
        "uint8" | "bool" => DType::U8,
        _ => return None,
    })
}

//! Small typed helpers over arrow/parquet: build a table column by column, write it
//! atomically with zstd, read it back and pull typed columns by name.

use crate::error::{Error, Result};
use arrow::array::{
    Array, ArrayRef, Float32Array, Float64Array, Float64Builder, Int32Array, Int64Array,
    ListArray, ListBuilder, StringArray,
};
use arrow::array::RecordBatchReader;
use arrow::datatypes::{DataType, Field, Schema};
use arrow::record_batch::RecordBatch;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::properties::WriterProperties;
use std::path::Path;
use std::sync::Arc;

#[derive(Default)]
pub struct TableBuilder {
    fields: Vec<Field>,
    cols: Vec<ArrayRef>,
}

impl TableBuilder {
    pub fn new() -> Self {
        Self::default()
    }

    fn push(mut self, name: &str, nullable: bool, col: ArrayRef) -> Self {
        self.fields.push(Field::new(name, col.data_type().clone(), nullable));
        self.cols.push(col);
        self
    }

    pub fn str<S: AsRef<str>>(self, name: &str, v: impl IntoIterator<Item = S>) -> Self {
        let a: StringArray = v.into_iter().map(|s| Some(s.as_ref().to_owned())).collect();
        self.push(name, false, Arc::new(a))
    }
    pub fn i64(self, name: &str, v: impl IntoIterator<Item = i64>) -> Self {
        self.push(name, false, Arc::new(Int64Array::from_iter_values(v)))
    }
    pub fn opt_i64(self, name: &str, v: impl IntoIterator<Item = Option<i64>>) -> Self {
        self.push(name, true, Arc::new(v.into_iter().collect::<Int64Array>()))
    }
    pub fn i32(self, name: &str, v: impl IntoIterator<Item = i32>) -> Self {
        self.push(name, false, Arc::new(Int32Array::from_iter_values(v)))
    }
    pub fn f64(self, name: &str, v: impl IntoIterator<Item = f64>) -> Self {
        self.push(name, false, Arc::new(Float64Array::from_iter_values(v)))
    }
    pub fn f32(self, name: &str, v: impl IntoIterator<Item = f32>) -> Self {
        self.push(name, false, Arc::new(Float32Array::from_iter_values(v)))
    }
    pub fn list_f64<L: AsRef<[f64]>>(self, name: &str, v: impl IntoIterator<Item = L>) -> Self {
        let mut b = ListBuilder::new(Float64Builder::new());
        for row in v {
            b.values().append_slice(row.as_ref());
            b.append(true);
        }
        self.push(name, false, Arc::new(b.finish()))
    }

    pub fn finish(self) -> Result<RecordBatch> {
        RecordBatch::try_new(Arc::new(Schema::new(self.fields)), self.cols)
            .map_err(|e| Error::Invalid(format!("inconsistent table: {e}")))
    }
}

fn pq_err(path: &Path, e: impl std::fmt::Display) -> Error {
    Error::Parquet { path: path.to_owned(), reason: e.to_string() }
}

/// Writes one table (zstd, row groups of `row_group` rows) through a temporary file.
pub fn write_table(path: &Path, batch: &RecordBatch, row_group: usize) -> Result<()> {
    crate::io::write_atomic(path, |f| {
        let props = WriterProperties::builder()
            .set_compression(Compression::ZSTD(ZstdLevel::try_new(3).expect("valid level")))
            .set_max_row_group_row_count(Some(row_group.max(1)))
            .build();
        let mut w = ArrowWriter::try_new(f, batch.schema(), Some(props)).map_err(|e| pq_err(path, e))?;
        w.write(batch).map_err(|e| pq_err(path, e))?;
        w.close().map_err(|e| pq_err(path, e))?;
        Ok(())
    })
}

/// Reads a whole Parquet file into one batch, with typed, named column access.
pub fn read_table(path: &Path) -> Result<Table> {
    let f = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let reader = ParquetRecordBatchReaderBuilder::try_new(f)
        .and_then(|b| b.with_batch_size(65536).build())
        .map_err(|e| pq_err(path, e))?;
    let schema = reader.schema();
    let batches = reader.collect::<std::result::Result<Vec<_>, _>>().map_err(|e| pq_err(path, e))?;
    let batch = arrow::compute::concat_batches(&schema, &batches).map_err(|e| pq_err(path, e))?;
    Ok(Table { path: path.to_owned(), batch })
}

pub struct Table {
    pub path: std::path::PathBuf,
    pub batch: RecordBatch,
}

impl Table {
    pub fn num_rows(&self) -> usize {
        self.batch.num_rows()
    }

    fn col<T: 'static>(&self, name: &str, want: &str) -> Result<&T> {
        let c = self
            .batch
            .column_by_name(name)
            .ok_or_else(|| pq_err(&self.path, format!("missing column `{name}`")))?;
        c.as_any()
            .downcast_ref::<T>()
            .ok_or_else(|| pq_err(&self.path, format!("column `{name}` is not {want}")))
    }

    pub fn str(&self, name: &str) -> Result<&StringArray> {
        self.col(name, "utf8")
    }
    pub fn i64(&self, name: &str) -> Result<&Int64Array> {
        self.col(name, "int64")
    }
    pub fn i32(&self, name: &str) -> Result<&Int32Array> {
        self.col(name, "int32")
    }
    pub fn f64(&self, name: &str) -> Result<&Float64Array> {
        self.col(name, "float64")
    }
    /// A list<float64> column as one Vec per row.
    pub fn list_f64(&self, name: &str) -> Result<Vec<Vec<f64>>> {
        let l: &ListArray = self.col(name, "list<float64>")?;
        if !matches!(l.value_type(), DataType::Float64) {
            return Err(pq_err(&self.path, format!("column `{name}` is not list<float64>")));
        }
        Ok((0..l.len())
            .map(|i| {
                let v = l.value(i);
                v.as_any().downcast_ref::<Float64Array>().expect("checked").values().to_vec()
            })
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_every_column_kind_and_deterministic_bytes() {
        let dir = tempfile::tempdir().unwrap();
        let t = || {
            TableBuilder::new()
                .str("s", ["a", "bé"])
                .i64("i", [1, -2])
                .opt_i64("o", [None, Some(5)])
                .i32("j", [3, 4])
                .f64("x", [0.5, -1.25])
                .list_f64("l", [vec![1.0, 2.0], vec![]])
                .finish()
                .unwrap()
        };
        let (p1, p2) = (dir.path().join("a.parquet"), dir.path().join("b.parquet"));
        write_table(&p1, &t(), 1).unwrap();
        write_table(&p2, &t(), 1).unwrap();
        assert_eq!(std::fs::read(&p1).unwrap(), std::fs::read(&p2).unwrap());
        let r = read_table(&p1).unwrap();
        assert_eq!(r.num_rows(), 2);
        assert_eq!(r.str("s").unwrap().value(1), "bé");
        assert_eq!(r.i64("i").unwrap().value(1), -2);
        assert!(r.i64("o").unwrap().is_null(0));
        assert_eq!(r.f64("x").unwrap().value(1), -1.25);
        assert_eq!(r.list_f64("l").unwrap(), vec![vec![1.0, 2.0], vec![]]);
        let err = r.i64("s").err().unwrap().to_string();
        assert!(err.contains("a.parquet") && err.contains("not int64"), "{err}");
    }
}

//! `manifests/<split>.parquet` (schema in docs/FORMATS.md).

use super::PairRecord;
use crate::error::{Error, Result};
use crate::geom::{pose_3x4_row_major, Pose};
use crate::ingest::Dataset;
use crate::io::parquet::{RecordWriter, TableBuilder};
use std::path::Path;

/// A manifest written a pair at a time (memory: one row group of pairs).
pub fn manifest_writer(path: &Path) -> Result<RecordWriter<PairRecord>> {
    RecordWriter::create(path, 65536, manifest_batch)
}

pub fn write_manifest(path: &Path, pairs: Vec<PairRecord>) -> Result<()> {
    let mut w = manifest_writer(path)?;
    w.extend(pairs)?;
    w.finish()
}

fn manifest_batch(pairs: &[PairRecord]) -> Result<arrow::record_batch::RecordBatch> {
    TableBuilder::new()
        .i64("pair_id", pairs.iter().map(|p| p.pair_id as i64))
        .str("dataset", pairs.iter().map(|p| p.dataset.as_str()))
        .str("scene", pairs.iter().map(|p| p.scene.as_str()))
        .str("sequence", pairs.iter().map(|p| p.sequence.as_str()))
        .i64("frame0", pairs.iter().map(|p| p.frame0))
        .i64("frame1", pairs.iter().map(|p| p.frame1))
        .opt_i64("frame0_row", pairs.iter().map(|p| p.row0.map(|r| r as i64)))
        .opt_i64("frame1_row", pairs.iter().map(|p| p.row1.map(|r| r as i64)))
        .list_f64("gt_rt", pairs.iter().map(|p| pose_3x4_row_major(&p.gt)))
        .finish()
}

pub fn read_manifest(path: &Path) -> Result<Vec<PairRecord>> {
    crate::io::parquet::read_records(path, pairs_of)
}

/// A manifest's pairs in row order, a batch at a time.
pub fn stream_manifest(path: &Path) -> Result<impl Iterator<Item = Result<Vec<PairRecord>>>> {
    crate::io::parquet::stream_records(path, pairs_of)
}

/// One batch's pairs; `first` is its first row in the file (for messages).
fn pairs_of(t: &crate::io::parquet::Table, first: usize) -> Result<Vec<PairRecord>> {
    use arrow::array::Array;
    let path = t.path.as_path();
    let (id, ds, scene, seq) = (t.i64("pair_id")?, t.str("dataset")?, t.str("scene")?, t.str("sequence")?);
    let (f0, f1, r0, r1) = (t.i64("frame0")?, t.i64("frame1")?, t.i64("frame0_row")?, t.i64("frame1_row")?);
    let gts = t.list_f64("gt_rt")?;
    (0..t.num_rows())
        .map(|i| {
            let g = &gts[i];
            if g.len() != 12 {
                return Err(Error::format(
                    path,
                    format!("row {}: gt_rt has {} values, expected 12", first + i, g.len()),
                ));
            }
            let mut gt = Pose::identity();
            for r in 0..3 {
                for c in 0..4 {
                    gt[(r, c)] = g[r * 4 + c];
                }
            }
            let row = |a: &arrow::array::Int64Array| (!a.is_null(i)).then(|| a.value(i) as usize);
            Ok(PairRecord {
                pair_id: id.value(i) as u64,
                dataset: Dataset::parse(ds.value(i))
                    .ok_or_else(|| Error::format(path, format!("row {}: unknown dataset", first + i)))?,
                scene: scene.value(i).to_owned(),
                sequence: seq.value(i).to_owned(),
                frame0: f0.value(i),
                frame1: f1.value(i),
                row0: row(r0),
                row1: row(r1),
                gt,
            })
        })
        .collect()
}

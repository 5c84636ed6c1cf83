//! `frames.parquet` and `rejects.parquet` (schemas in docs/FORMATS.md).

use super::{Dataset, FrameRecord, FrameSource, Reject};
use crate::error::{Error, Result};
use crate::geom::{Intrinsics, Pose};
use crate::io::parquet::{read_table, write_table, RecordWriter, TableBuilder};
use std::path::{Path, PathBuf};

fn paths(f: &FrameRecord) -> (String, String, String, Option<i64>) {
    match &f.source {
        FrameSource::Files { color, depth, pose } => {
            (color.display().to_string(), depth.display().to_string(), pose.display().to_string(), None)
        }
        FrameSource::Sens { file, offset, .. } => {
            let s = file.display().to_string();
            (s.clone(), s.clone(), s, Some(*offset as i64))
        }
    }
}

/// Rows per row group of `frames.parquet`.
const FRAMES_ROW_GROUP: usize = 65536;

/// `frames.parquet` written a frame at a time (memory: one row group of records).
pub fn frames_writer(path: &Path) -> Result<RecordWriter<FrameRecord>> {
    RecordWriter::create(path, FRAMES_ROW_GROUP, frames_batch)
}

fn frames_batch(frames: &[FrameRecord]) -> Result<arrow::record_batch::RecordBatch> {
    let p: Vec<_> = frames.iter().map(paths).collect();
    let k = |f: fn(&FrameRecord) -> f64| frames.iter().map(f).collect::<Vec<_>>();
    TableBuilder::new()
        .str("dataset", frames.iter().map(|f| f.dataset.as_str()))
        .str("scene", frames.iter().map(|f| f.scene.as_str()))
        .str("sequence", frames.iter().map(|f| f.sequence.as_str()))
        .i64("frame_id", frames.iter().map(|f| f.frame_id))
        .str("color_path", p.iter().map(|x| x.0.as_str()))
        .str("depth_path", p.iter().map(|x| x.1.as_str()))
        .str("pose_path", p.iter().map(|x| x.2.as_str()))
        .opt_i64("sens_offset", p.iter().map(|x| x.3))
        .i32("color_width", frames.iter().map(|f| f.color_size.0 as i32))
        .i32("color_height", frames.iter().map(|f| f.color_size.1 as i32))
        .i32("depth_width", frames.iter().map(|f| f.depth_size.0 as i32))
        .i32("depth_height", frames.iter().map(|f| f.depth_size.1 as i32))
        .f64("color_fx", k(|f| f.color_k.fx))
        .f64("color_fy", k(|f| f.color_k.fy))
        .f64("color_cx", k(|f| f.color_k.cx))
        .f64("color_cy", k(|f| f.color_k.cy))
        .f64("depth_fx", k(|f| f.depth_k.fx))
        .f64("depth_fy", k(|f| f.depth_k.fy))
        .f64("depth_cx", k(|f| f.depth_k.cx))
        .f64("depth_cy", k(|f| f.depth_k.cy))
        .f64("depth_scale", k(|f| f.depth_scale as f64))
        .list_f64("pose", frames.iter().map(|f| f.pose.transpose().as_slice().to_vec()))
        .finish()
}

pub fn read_frames(path: &Path) -> Result<Vec<FrameRecord>> {
    crate::io::parquet::read_records(path, frames_of)
}

/// The frames of `frames.parquet` in row order, a batch at a time (bounded memory on
/// datasets of millions of frames).
pub fn stream_frames(path: &Path) -> Result<impl Iterator<Item = Result<Vec<FrameRecord>>>> {
    crate::io::parquet::stream_records(path, frames_of)
}

/// One batch's frames; `first` is its first row in the file (for messages).
fn frames_of(t: &crate::io::parquet::Table, first: usize) -> Result<Vec<FrameRecord>> {
    let path = t.path.as_path();
    let (ds, scene, seq) = (t.str("dataset")?, t.str("scene")?, t.str("sequence")?);
    let id = t.i64("frame_id")?;
    let (cp, dp, pp, so) = (t.str("color_path")?, t.str("depth_path")?, t.str("pose_path")?, t.i64("sens_offset")?);
    let (cw, ch, dw, dh) =
        (t.i32("color_width")?, t.i32("color_height")?, t.i32("depth_width")?, t.i32("depth_height")?);
    let kc = [t.f64("color_fx")?, t.f64("color_fy")?, t.f64("color_cx")?, t.f64("color_cy")?];
    let kd = [t.f64("depth_fx")?, t.f64("depth_fy")?, t.f64("depth_cx")?, t.f64("depth_cy")?];
    let scale = t.f64("depth_scale")?;
    let poses = t.list_f64("pose")?;
    use arrow::array::Array;
    (0..t.num_rows())
        .map(|i| {
            let dataset = Dataset::parse(ds.value(i))
                .ok_or_else(|| Error::format(path, format!("row {}: unknown dataset `{}`", first + i, ds.value(i))))?;
            if poses[i].len() != 16 {
                return Err(Error::format(path, format!("row {}: pose has {} values", first + i, poses[i].len())));
            }
            let source = if so.is_null(i) {
                FrameSource::Files { color: cp.value(i).into(), depth: dp.value(i).into(), pose: pp.value(i).into() }
            } else {
                FrameSource::Sens {
                    file: PathBuf::from(cp.value(i)),
                    offset: so.value(i) as u64,
                    index: id.value(i) as u64,
                }
            };
            let k = |v: &[&arrow::array::Float64Array; 4]| Intrinsics {
                fx: v[0].value(i),
                fy: v[1].value(i),
                cx: v[2].value(i),
                cy: v[3].value(i),
            };
            Ok(FrameRecord {
                dataset,
                scene: scene.value(i).to_owned(),
                sequence: seq.value(i).to_owned(),
                frame_id: id.value(i),
                source,
                color_k: k(&kc),
                depth_k: k(&kd),
                color_size: (cw.value(i) as u32, ch.value(i) as u32),
                depth_size: (dw.value(i) as u32, dh.value(i) as u32),
                depth_scale: scale.value(i) as f32,
                pose: Pose::from_row_slice(&poses[i]),
            })
        })
        .collect()
}

pub fn write_rejects(path: &Path, rejects: &[Reject]) -> Result<()> {
    let batch = TableBuilder::new()
        .str("stage", rejects.iter().map(|r| r.stage.as_str()))
        .str("path", rejects.iter().map(|r| r.path.as_str()))
        .opt_i64("frame", rejects.iter().map(|r| r.frame))
        .str("reason", rejects.iter().map(|r| r.reason.as_str()))
        .finish()?;
    write_table(path, &batch, 65536)
}

pub fn read_rejects(path: &Path) -> Result<Vec<Reject>> {
    use arrow::array::Array;
    let t = read_table(path)?;
    let (st, p, fr, re) = (t.str("stage")?, t.str("path")?, t.i64("frame")?, t.str("reason")?);
    Ok((0..t.num_rows())
        .map(|i| Reject {
            stage: st.value(i).to_owned(),
            path: p.value(i).to_owned(),
            frame: (!fr.is_null(i)).then(|| fr.value(i)),
            reason: re.value(i).to_owned(),
        })
        .collect())
}

//! Random access to prepared frames by (sequence, frame id), and an ordered prefetcher
//! that loads ahead on background threads (what train and eval read from).

use super::frame::PreparedFrame;
use super::run::{shards_dir, INDEX_FILE};
use super::shard;
use crate::error::{Error, Result};
use crate::io::parquet::{read_table, Table};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

pub type FrameKey = (String, i64);

pub struct ShardStore {
    dir: PathBuf,
    index: HashMap<FrameKey, (String, usize)>,
}

impl ShardStore {
    pub fn open(work: &Path) -> Result<Self> {
        let dir = shards_dir(work);
        let t = read_table(&dir.join(INDEX_FILE))?;
        let (seq, id, file, row) = (t.str("sequence")?, t.i64("frame_id")?, t.str("file")?, t.i64("row")?);
        let index = (0..t.num_rows())
            .map(|i| ((seq.value(i).to_owned(), id.value(i)), (file.value(i).to_owned(), row.value(i) as usize)))
            .collect();
        Ok(ShardStore { dir, index })
    }

    pub fn len(&self) -> usize {
        self.index.len()
    }
    pub fn is_empty(&self) -> bool {
        self.index.is_empty()
    }
    /// Frame ids restart in every 3DMatch `seq-XX`: the sequence, not the scene, is the key.
    pub fn contains(&self, sequence: &str, frame_id: i64) -> bool {
        self.index.contains_key(&(sequence.to_owned(), frame_id))
    }

    /// Reads one frame: only the row group holding it is decoded.
    pub fn get(&self, sequence: &str, frame_id: i64) -> Result<PreparedFrame> {
        let (file, row) = self.index.get(&(sequence.to_owned(), frame_id)).ok_or_else(|| {
            Error::format(self.dir.join(INDEX_FILE), format!("frame {sequence}/{frame_id} was not prepared"))
        })?;
        let path = self.dir.join(file);
        let pq = |e: parquet::errors::ParquetError| Error::Parquet { path: path.clone(), reason: e.to_string() };
        let f = std::fs::File::open(&path).map_err(|e| Error::io(&path, e))?;
        let b = ParquetRecordBatchReaderBuilder::try_new(f).map_err(pq)?;
        let (mut start, mut group) = (0usize, None);
        for (g, rg) in b.metadata().row_groups().iter().enumerate() {
            let n = rg.num_rows() as usize;
            if *row < start + n {
                group = Some(g);
                break;
            }
            start += n;
        }
        let g = group.ok_or_else(|| Error::format(&path, format!("row {row} is past the end")))?;
        let reader = b.with_row_groups(vec![g]).build().map_err(pq)?;
        let batches = reader
            .collect::<std::result::Result<Vec<_>, _>>()
            .map_err(|e| Error::Parquet { path: path.clone(), reason: e.to_string() })?;
        let batch = arrow::compute::concat_batches(&batches[0].schema(), &batches)
            .map_err(|e| Error::Parquet { path: path.clone(), reason: e.to_string() })?;
        let one = Table { path: path.clone(), batch: batch.slice(row - start, 1) };
        let frame = shard::from_table(&one)?.pop().expect("one row");
        if frame.sequence != sequence || frame.frame_id != frame_id {
            return Err(Error::format(
                &path,
                format!("row {row} holds {}/{}, index says {sequence}/{frame_id}", frame.sequence, frame.frame_id),
            ));
        }
        Ok(frame)
    }

    /// Yields the frames of `keys` in order while up to `ahead` more load in the background.
    pub fn prefetch(
        self: &Arc<Self>,
        keys: Vec<FrameKey>,
        ahead: usize,
    ) -> impl Iterator<Item = Result<PreparedFrame>> {
        let (tx, rx) = std::sync::mpsc::sync_channel(ahead.max(1));
        let store = Arc::clone(self);
        std::thread::spawn(move || {
            use rayon::prelude::*;
            for chunk in keys.chunks(ahead.max(1)) {
                let loaded: Vec<_> = chunk.par_iter().map(|(s, f)| store.get(s, *f)).collect();
                for r in loaded {
                    if tx.send(r).is_err() {
                        return; // the consumer stopped early
                    }
                }
            }
        });
        rx.into_iter()
    }
}

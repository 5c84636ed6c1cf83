//! View-pair manifests: pairs 20 valid frames apart, per split, exactly as the
//! reference's `dict_to_instances` (reference spec 1.4), plus explicit pair lists.

pub mod splits;
pub mod superglue;
pub mod table;

use crate::error::{Error, Result};
use crate::geom::{relative_pose, Pose};
use crate::ingest::{self, Dataset, FrameRecord, Reject};
pub use splits::{ScanNetSplits, Split, SplitMap};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The reference's `--view_spacing`.
pub const VIEW_SPACING: usize = 20;
/// ScanNet validation keeps every 10th pair (reference `instances[::10]`).
pub const SCANNET_VALID_KEEP_EVERY: usize = 10;

/// One view pair. View 0 is the later frame, as in the reference.
#[derive(Clone, Debug, PartialEq)]
pub struct PairRecord {
    pub pair_id: u64,
    pub dataset: Dataset,
    pub scene: String,
    pub sequence: String,
    pub frame0: i64,
    pub frame1: i64,
    /// Rows of the two frames in `frames.parquet` (None in manifests written without them).
    pub row0: Option<usize>,
    pub row1: Option<usize>,
    /// Maps view-0 camera coordinates into view-1 camera coordinates (x1 = R x0 + t).
    pub gt: Pose,
}

/// Positions (into one sequence's sorted valid-frame list) of (view 0, view 1) pairs.
pub fn pair_positions(n: usize, split: Split) -> Vec<(usize, usize)> {
    let s = VIEW_SPACING;
    match split {
        // Candidates i = 0 .. n - 2s (exclusive), pair (i + s, i): the reference's loop
        // bound drops the last s possible pairs.
        Split::Train => (0..n.saturating_sub(2 * s)).map(|i| (i + s, i)).collect(),
        // Strided: G = F[::s]; j = 0 .. |G| - 2 (exclusive): the last pair is dropped.
        Split::Valid | Split::Test => {
            let m = n.div_ceil(s);
            (0..m.saturating_sub(2)).map(|j| ((j + 1) * s, j * s)).collect()
        }
    }
}

/// Builds one split's pairs from frames sorted by (scene, sequence, frame id).
pub fn build_pairs(frames: &[FrameRecord], rows: &[usize], split: Split) -> Vec<PairRecord> {
    let mut by_seq: BTreeMap<&str, Vec<usize>> = BTreeMap::new();
    for &r in rows {
        by_seq.entry(frames[r].sequence.as_str()).or_default().push(r);
    }
    let mut out = Vec::new();
    for seq_rows in by_seq.values_mut() {
        seq_rows.sort_by_key(|&r| frames[r].frame_id);
        for (a, b) in pair_positions(seq_rows.len(), split) {
            let (f0, f1) = (&frames[seq_rows[a]], &frames[seq_rows[b]]);
            out.push(PairRecord {
                pair_id: 0,
                dataset: f0.dataset,
                scene: f0.scene.clone(),
                sequence: f0.sequence.clone(),
                frame0: f0.frame_id,
                frame1: f1.frame_id,
                row0: Some(seq_rows[a]),
                row1: Some(seq_rows[b]),
                gt: relative_pose(&f0.pose, &f1.pose),
            });
        }
    }
    if split == Split::Valid {
        // Only ScanNet's valid pairs are thinned; a mixed root keeps every 3DMatch pair.
        let mut n = 0;
        out.retain(|p| {
            let keep = p.dataset != Dataset::ScanNet || n % SCANNET_VALID_KEEP_EVERY == 0;
            n += (p.dataset == Dataset::ScanNet) as usize;
            keep
        });
    }
    for (i, p) in out.iter_mut().enumerate() {
        p.pair_id = i as u64;
    }
    out
}

#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct PairsOptions {
    pub ingest: ingest::IngestOptions,
    /// A user `TAG, scene` file; overrides `<root>/splits.txt` and the defaults.
    pub split_file: Option<PathBuf>,
    pub scannet_splits: ScanNetSplits,
    /// Explicit pair lists (SuperGlue format) to import as extra manifests.
    pub pair_lists: Vec<PathBuf>,
}

#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct PairsSummary {
    pub split_source: String,
    pub counts: BTreeMap<String, usize>,
    pub rejects: usize,
    /// Fingerprint of what the manifests were built from (options, ingest, split and pair
    /// list files): a rerun with the same is skipped.
    #[serde(default)]
    pub inputs: String,
}

/// Options, the ingest fingerprint, and size and mtime of every file the split comes from.
fn pairs_inputs(root: &Path, opts: &PairsOptions, ingest_fingerprint: &str) -> String {
    let prefix = format!("{}|{ingest_fingerprint}\n", serde_json::to_string(opts).expect("serialisable"));
    let splits = root.join("splits.txt");
    crate::io::files_fingerprint(
        &prefix,
        opts.split_file.iter().chain(&opts.pair_lists).map(PathBuf::as_path).chain([splits.as_path()]),
    )
}

/// Which split each scene belongs to: the user's file, then `<root>/splits.txt`, then
/// ScanNet's `<split>/scans/` folders, then the dataset's published lists.
fn resolve_split(
    root: &Path,
    frames: &[FrameRecord],
    opts: &PairsOptions,
) -> Result<(String, Box<dyn Fn(&FrameRecord) -> Option<Split>>)> {
    let tagged = match &opts.split_file {
        Some(f) => Some(splits::read_tagged(f)?),
        None if root.join("splits.txt").is_file() => Some(splits::read_tagged(&root.join("splits.txt"))?),
        None => None,
    };
    if let Some(m) = tagged {
        return Ok((m.source.clone(), Box::new(move |f| m.get(&f.scene))));
    }
    let from_folder = frames.iter().any(|f| splits::folder_split(&frame_dir(f)).is_some());
    let tdm = splits::three_dmatch_default();
    let sn = splits::scannet_default(opts.scannet_splits);
    let source =
        format!("{}; {}{}", tdm.source, sn.source, if from_folder { "; ScanNet <split>/scans folders" } else { "" });
    Ok((
        source,
        Box::new(move |f| match f.dataset {
            Dataset::ThreeDMatch => tdm.get(&f.scene),
            Dataset::ScanNet => splits::folder_split(&frame_dir(f)).or_else(|| sn.get(&f.scene)),
        }),
    ))
}

fn frame_dir(f: &FrameRecord) -> PathBuf {
    match &f.source {
        ingest::FrameSource::Files { pose, .. } => pose.clone(),
        ingest::FrameSource::Sens { file, .. } => file.clone(),
    }
}

pub fn manifest_path(work: &Path, name: &str) -> PathBuf {
    work.join("manifests").join(format!("{name}.parquet"))
}

/// Ingest (reused when done) and then every split's manifest, plus imported pair lists.
pub fn run(root: &Path, work: &Path, opts: &PairsOptions) -> Result<PairsSummary> {
    let ingested = ingest::run(root, work, &opts.ingest)?;
    let inputs = pairs_inputs(root, opts, &ingested.fingerprint);
    let summary_path = work.join("pairs.json");
    if let Ok(prev) = crate::io::read_json::<PairsSummary>(&summary_path) {
        // pairs.json is written last, so with the same inputs the manifests are complete.
        // A rebuilt ingest rewrote rejects.parquet without the pairs rejects: redo them.
        let complete = prev.counts.keys().all(|name| manifest_path(work, name).is_file());
        if ingested.reused && prev.inputs == inputs && complete {
            return Ok(prev);
        }
    }
    let frames = ingest::table::read_frames(&work.join(ingest::FRAMES_FILE))?;
    let mut rejects: Vec<Reject> = ingest::table::read_rejects(&work.join(ingest::REJECTS_FILE))?
        .into_iter()
        .filter(|r| r.stage == "ingest")
        .collect();
    let (split_source, split_of) = resolve_split(root, &frames, opts)?;
    let mut rows: BTreeMap<Split, Vec<usize>> = BTreeMap::new();
    let mut unassigned = BTreeMap::<&str, PathBuf>::new();
    for (i, f) in frames.iter().enumerate() {
        match split_of(f) {
            Some(s) => rows.entry(s).or_default().push(i),
            None => {
                unassigned.entry(f.scene.as_str()).or_insert_with(|| frame_dir(f));
            }
        }
    }
    for (scene, path) in unassigned {
        rejects.push(Reject::new(
            "pairs",
            &path,
            None,
            format!("scene `{scene}` is in no split list ({split_source}); skipped"),
        ));
    }
    let mut counts = BTreeMap::new();
    for split in Split::ALL {
        let pairs = build_pairs(&frames, rows.get(&split).map(Vec::as_slice).unwrap_or(&[]), split);
        table::write_manifest(&manifest_path(work, split.as_str()), &pairs)?;
        counts.insert(split.as_str().to_owned(), pairs.len());
    }
    for list in &opts.pair_lists {
        let name = list.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "pairs".into());
        if Split::ALL.iter().any(|s| s.as_str() == name) {
            return Err(Error::format(
                list,
                format!("a pair list named `{name}` would replace the {name} split's manifest; rename it"),
            ));
        }
        let (pairs, rej) = superglue::import(list, &frames)?;
        rejects.extend(rej);
        table::write_manifest(&manifest_path(work, &name), &pairs)?;
        counts.insert(name, pairs.len());
    }
    ingest::table::write_rejects(&work.join(ingest::REJECTS_FILE), &rejects)?;
    let summary = PairsSummary { split_source, counts, rejects: rejects.len(), inputs };
    crate::io::write_json_atomic(&summary_path, &summary)?;
    Ok(summary)
}

fn existing_manifest(work: &Path, name: &str) -> Result<PathBuf> {
    let p = manifest_path(work, name);
    if !p.is_file() {
        return Err(Error::io(
            &p,
            std::io::Error::new(std::io::ErrorKind::NotFound, "no such manifest; run `mbf-pipe pairs` first"),
        ));
    }
    Ok(p)
}

/// Loads a manifest written by [`run`].
pub fn read_manifest(work: &Path, name: &str) -> Result<Vec<PairRecord>> {
    table::read_manifest(&existing_manifest(work, name)?)
}

/// A manifest written by [`run`], a batch of pairs at a time.
pub fn stream_manifest(work: &Path, name: &str) -> Result<impl Iterator<Item = Result<Vec<PairRecord>>>> {
    table::stream_manifest(&existing_manifest(work, name)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_follow_the_reference_loop_bounds() {
        // 100 frames: train max(0, N-40) = 60; strided: ceil(100/20)=5 entries -> 3 pairs.
        assert_eq!(pair_positions(100, Split::Train).len(), 60);
        assert_eq!(pair_positions(100, Split::Test), vec![(20, 0), (40, 20), (60, 40)]);
        assert_eq!(pair_positions(100, Split::Train)[0], (20, 0));
        assert_eq!(*pair_positions(100, Split::Train).last().unwrap(), (79, 59));
        // 101 frames: 6 strided entries (0,20,...,100) -> 4 pairs.
        assert_eq!(pair_positions(101, Split::Valid).len(), 4);
        for n in [0, 1, 20, 40] {
            assert!(pair_positions(n, Split::Train).is_empty(), "{n}");
        }
        assert!(pair_positions(40, Split::Test).is_empty());
        assert_eq!(pair_positions(41, Split::Test), vec![(20, 0)]);
    }

    fn frames(dataset: Dataset, sequence: &str, n: usize) -> Vec<FrameRecord> {
        let k = crate::geom::Intrinsics { fx: 1.0, fy: 1.0, cx: 0.0, cy: 0.0 };
        (0..n)
            .map(|i| FrameRecord {
                dataset,
                scene: sequence.into(),
                sequence: sequence.into(),
                frame_id: i as i64,
                source: ingest::FrameSource::Files { color: "c".into(), depth: "d".into(), pose: "p".into() },
                color_k: k,
                depth_k: k,
                color_size: (1, 1),
                depth_size: (1, 1),
                depth_scale: 1000.0,
                pose: Pose::identity(),
            })
            .collect()
    }

    #[test]
    fn only_scannet_valid_pairs_are_thinned() {
        // 3DMatch "a" first: 401 frames -> 21 strided entries -> 19 pairs, all kept;
        // ScanNet "b": 19 pairs -> every 10th: 2 kept (its 1st and 11th).
        let mut f = frames(Dataset::ThreeDMatch, "a", 401);
        f.extend(frames(Dataset::ScanNet, "b", 401));
        let rows: Vec<usize> = (0..f.len()).collect();
        let p = build_pairs(&f, &rows, Split::Valid);
        let count = |d| p.iter().filter(|x| x.dataset == d).count();
        assert_eq!((count(Dataset::ThreeDMatch), count(Dataset::ScanNet)), (19, 2));
        let b: Vec<i64> = p.iter().filter(|x| x.dataset == Dataset::ScanNet).map(|x| x.frame1).collect();
        assert_eq!(b, vec![0, 200]);
        assert_eq!(p.iter().map(|x| x.pair_id).collect::<Vec<_>>(), (0..21).collect::<Vec<u64>>());
    }
}

//! Import of explicit pair lists in the SuperGlue ScanNet test-pair format (Table 8):
//! `path0 path1 rot0 rot1 K0(9) K1(9) T_0to1(16)` per line, paths like
//! `scans_test/<scene>/sens/frame-NNNNNN.color.jpg`.

use super::PairRecord;
use crate::error::{Error, Result};
use crate::ingest::{Dataset, FrameRecord, Reject};
use crate::io::text::pose_from_row_major;
use std::collections::HashMap;
use std::path::Path;

/// (scene, frame id) from a SuperGlue image path.
fn scene_and_frame(path: &Path, tok: &str) -> Result<(String, i64)> {
    let parts: Vec<&str> = tok.split('/').collect();
    let bad = || Error::format(path, format!("cannot read scene and frame from `{tok}`"));
    let scene = parts.iter().find(|p| p.starts_with("scene")).ok_or_else(bad)?;
    let file = parts.last().ok_or_else(bad)?;
    let id =
        file.strip_prefix("frame-").and_then(|r| r.split('.').next()).and_then(|n| n.parse().ok()).ok_or_else(bad)?;
    Ok((scene.to_string(), id))
}

#[derive(Clone, Debug, PartialEq)]
pub struct ListedPair {
    pub scene0: String,
    pub frame0: i64,
    pub scene1: String,
    pub frame1: i64,
    pub gt: crate::geom::Pose,
}

pub fn parse(path: &Path, text: &str) -> Result<Vec<ListedPair>> {
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(n, line)| {
            let at = |e: Error| Error::format(path, format!("line {}: {}", n + 1, e));
            let tok: Vec<&str> = line.split_whitespace().collect();
            if tok.len() != 38 {
                return Err(Error::format(path, format!("line {}: expected 38 fields, found {}", n + 1, tok.len())));
            }
            let (scene0, frame0) = scene_and_frame(path, tok[0]).map_err(at)?;
            let (scene1, frame1) = scene_and_frame(path, tok[1]).map_err(at)?;
            let t: Vec<f64> = tok[22..38]
                .iter()
                .map(|s| {
                    s.parse::<f64>().map_err(|_| Error::format(path, format!("line {}: not a number `{s}`", n + 1)))
                })
                .collect::<Result<_>>()?;
            let gt = pose_from_row_major(path, &t).map_err(at)?;
            Ok(ListedPair { scene0, frame0, scene1, frame1, gt })
        })
        .collect()
}

/// Where a listed frame was found in `frames.parquet`.
#[derive(Debug)]
struct Found {
    row: usize,
    dataset: Dataset,
    sequence: String,
}

/// The frames that pair lists name, filled in from a pass over `frames.parquet`; only
/// those are kept, so memory does not grow with the dataset.
pub struct FrameLookup {
    /// scene -> frame id -> where it was found.
    wanted: HashMap<String, HashMap<i64, Option<Found>>>,
}

impl FrameLookup {
    pub fn new<'a>(listed: impl IntoIterator<Item = &'a ListedPair>) -> Self {
        let mut wanted = HashMap::<String, HashMap<i64, Option<Found>>>::new();
        for p in listed {
            wanted.entry(p.scene0.clone()).or_default().insert(p.frame0, None);
            wanted.entry(p.scene1.clone()).or_default().insert(p.frame1, None);
        }
        FrameLookup { wanted }
    }

    /// Records `f`, at `row` of `frames.parquet`, if a list names it (a later row with the
    /// same scene and frame id replaces an earlier one).
    pub fn offer(&mut self, f: &FrameRecord, row: usize) {
        if let Some(slot) = self.wanted.get_mut(f.scene.as_str()).and_then(|s| s.get_mut(&f.frame_id)) {
            *slot = Some(Found { row, dataset: f.dataset, sequence: f.sequence.clone() });
        }
    }

    fn get(&self, scene: &str, frame: i64) -> Option<&Found> {
        self.wanted.get(scene).and_then(|s| s.get(&frame)).and_then(Option::as_ref)
    }
}

/// Keeps the listed pairs whose two frames were ingested; the others become rejects.
pub fn import(list: &Path, listed: Vec<ListedPair>, frames: &FrameLookup) -> (Vec<PairRecord>, Vec<Reject>) {
    let mut pairs = Vec::new();
    let mut rejects = Vec::new();
    for (n, p) in listed.into_iter().enumerate() {
        match (frames.get(&p.scene0, p.frame0), frames.get(&p.scene1, p.frame1)) {
            (Some(f0), Some(f1)) => pairs.push(PairRecord {
                pair_id: pairs.len() as u64,
                dataset: f0.dataset,
                scene: p.scene0.clone(),
                sequence: f0.sequence.clone(),
                frame0: p.frame0,
                frame1: p.frame1,
                row0: Some(f0.row),
                row1: Some(f1.row),
                gt: p.gt,
            }),
            _ => rejects.push(Reject::new(
                "pairs",
                list,
                None,
                format!("pair {n}: frame {}/{} or {}/{} was not ingested", p.scene0, p.frame0, p.scene1, p.frame1),
            )),
        }
    }
    (pairs, rejects)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_the_shipped_list() {
        let text = include_str!("../../manifests/superglue_scannet_test_pairs_with_gt.txt");
        let pairs = parse(Path::new("sg.txt"), text).unwrap();
        assert_eq!(pairs.len(), 1500);
        let p = &pairs[0];
        assert_eq!((p.scene0.as_str(), p.frame0, p.frame1), ("scene0707_00", 15, 585));
        assert!((p.gt[(0, 0)] - 0.97598).abs() < 1e-12 && (p.gt[(2, 3)] - 0.54255).abs() < 1e-12);
        let e = parse(Path::new("sg.txt"), "a b c").unwrap_err().to_string();
        assert!(e.contains("sg.txt") && e.contains("line 1"), "{e}");
    }

    #[test]
    fn listed_frames_are_found_by_scene_and_id_and_missing_ones_rejected() {
        let frame = |scene: &str, sequence: &str, id| super::super::tests::frame(Dataset::ScanNet, scene, sequence, id);
        let pair = |s0: &str, f0, s1: &str, f1| ListedPair {
            scene0: s0.into(),
            frame0: f0,
            scene1: s1.into(),
            frame1: f1,
            gt: crate::geom::Pose::identity(),
        };
        let listed = vec![pair("a", 5, "a", 9), pair("a", 5, "b", 1), pair("b", 2, "a", 9)];
        let mut lookup = FrameLookup::new(&listed);
        // Row 3 repeats (a, 9) in another sequence: the later row wins.
        let table = [frame("a", "a", 5), frame("a", "a", 9), frame("b", "b", 2), frame("a", "a2", 9)];
        for (row, f) in table.iter().enumerate() {
            lookup.offer(f, row);
        }
        let (pairs, rejects) = import(Path::new("sg.txt"), listed, &lookup);
        let got: Vec<_> = pairs.iter().map(|p| (p.pair_id, p.scene.as_str(), p.row0, p.row1)).collect();
        assert_eq!(got, vec![(0, "a", Some(0), Some(3)), (1, "b", Some(2), Some(3))]);
        assert_eq!(pairs[0].sequence, "a");
        assert_eq!(rejects.len(), 1);
        assert!(rejects[0].reason.contains("pair 1") && rejects[0].reason.contains("b/1"), "{}", rejects[0].reason);
    }
}

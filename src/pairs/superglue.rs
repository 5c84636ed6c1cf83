//! Import of explicit pair lists in the SuperGlue ScanNet test-pair format (Table 8):
//! `path0 path1 rot0 rot1 K0(9) K1(9) T_0to1(16)` per line, paths like
//! `scans_test/<scene>/sens/frame-NNNNNN.color.jpg`.

use super::PairRecord;
use crate::error::{Error, Result};
use crate::ingest::{FrameRecord, Reject};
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

/// Keeps the listed pairs whose two frames were ingested; the others become rejects.
pub fn import(list: &Path, frames: &[FrameRecord]) -> Result<(Vec<PairRecord>, Vec<Reject>)> {
    let listed = parse(list, &crate::io::text::read_text(list)?)?;
    let index: HashMap<(&str, i64), usize> =
        frames.iter().enumerate().map(|(i, f)| ((f.scene.as_str(), f.frame_id), i)).collect();
    let mut pairs = Vec::new();
    let mut rejects = Vec::new();
    for (n, p) in listed.into_iter().enumerate() {
        let r0 = index.get(&(p.scene0.as_str(), p.frame0));
        let r1 = index.get(&(p.scene1.as_str(), p.frame1));
        match (r0, r1) {
            (Some(&r0), Some(&r1)) => pairs.push(PairRecord {
                pair_id: pairs.len() as u64,
                dataset: frames[r0].dataset,
                scene: p.scene0.clone(),
                sequence: frames[r0].sequence.clone(),
                frame0: p.frame0,
                frame1: p.frame1,
                row0: Some(r0),
                row1: Some(r1),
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
    Ok((pairs, rejects))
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
}

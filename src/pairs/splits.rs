//! Scene split lists: `TAG, scene[, first-last]` files (3DMatch's, synth's `splits.txt`, or a user's),
//! ScanNet's one-scan-per-line benchmark lists, and ScanNet's `<split>/scans/` folders.

use crate::error::{Error, Result};
use std::collections::BTreeMap;
use std::path::Path;

#[derive(
    Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize, clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    Train,
    Valid,
    Test,
}

impl Split {
    pub const ALL: [Split; 3] = [Split::Train, Split::Valid, Split::Test];
    pub fn as_str(&self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Valid => "valid",
            Split::Test => "test",
        }
    }
    fn from_tag(tag: &str) -> Option<Self> {
        match tag.to_ascii_uppercase().as_str() {
            "TRAIN" => Some(Split::Train),
            "VALID" | "VAL" => Some(Split::Valid),
            "TEST" => Some(Split::Test),
            _ => None,
        }
    }
}

/// ScanNet's official benchmark lists, embedded (manifests/README.md says what each is).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ScanNetSplits {
    /// UR&R's choice (1045/156/312 scans), hence the paper's.
    #[default]
    V1,
    V2,
}

/// scene -> split (and frame ranges of a scene -> split), and where the assignment came from.
#[derive(Clone, Debug, Default)]
pub struct SplitMap {
    pub scenes: BTreeMap<String, Split>,
    /// `TAG, scene, first-last` lines: inclusive frame-id ranges, which split one sequence by
    /// time (a scene's ranges take precedence over a whole-scene line).
    pub ranges: BTreeMap<String, Vec<(i64, i64, Split)>>,
    pub source: String,
}

impl SplitMap {
    pub fn get(&self, scene: &str) -> Option<Split> {
        self.scenes.get(scene).copied()
    }

    /// The split of one frame: the range holding it, else its scene's line. A frame of a
    /// scene with ranges but outside them is in no split.
    pub fn get_frame(&self, scene: &str, frame_id: i64) -> Option<Split> {
        match self.ranges.get(scene) {
            Some(r) => r.iter().find(|(a, b, _)| (*a..=*b).contains(&frame_id)).map(|x| x.2),
            None => self.get(scene),
        }
    }
}

/// Parses `TAG, scene` and `TAG, scene, first-last` lines; blank lines and `#` comments are
/// skipped.
pub fn parse_tagged(path: &Path, text: &str) -> Result<SplitMap> {
    let mut m = SplitMap { source: path.display().to_string(), ..SplitMap::default() };
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        let range = |r: &str| {
            let (a, b) = r.split_once('-')?;
            let (a, b) = (a.trim().parse::<i64>().ok()?, b.trim().parse::<i64>().ok()?);
            (a <= b).then_some((a, b))
        };
        match (fields.first().and_then(|t| Split::from_tag(t)), &fields[1..]) {
            (Some(split), [scene]) if !scene.is_empty() => {
                m.scenes.insert((*scene).to_owned(), split);
            }
            (Some(split), [scene, r]) if !scene.is_empty() && range(r).is_some() => {
                let (a, b) = range(r).expect("checked");
                let list = m.ranges.entry((*scene).to_owned()).or_default();
                if let Some(o) = list.iter().find(|(c, d, _)| a <= *d && *c <= b) {
                    return Err(Error::format(
                        path,
                        format!("line {}: frames {a}-{b} of `{scene}` overlap {}-{}", n + 1, o.0, o.1),
                    ));
                }
                list.push((a, b, split));
            }
            _ => {
                return Err(Error::format(
                    path,
                    format!("line {}: expected `TRAIN|VALID|TEST, scene[, first-last]`, found `{line}`", n + 1),
                ))
            }
        }
    }
    Ok(m)
}

pub fn read_tagged(path: &Path) -> Result<SplitMap> {
    parse_tagged(path, &crate::io::text::read_text(path)?)
}

pub fn three_dmatch_default() -> SplitMap {
    let text = include_str!("../../manifests/3dmatch_splits.txt");
    let mut m = parse_tagged(Path::new("manifests/3dmatch_splits.txt"), text).expect("embedded list is valid");
    m.source = "embedded manifests/3dmatch_splits.txt".into();
    m
}

pub fn scannet_default(which: ScanNetSplits) -> SplitMap {
    let lists = match which {
        ScanNetSplits::V1 => [
            include_str!("../../manifests/scannetv1_train.txt"),
            include_str!("../../manifests/scannetv1_val.txt"),
            include_str!("../../manifests/scannetv1_test.txt"),
        ],
        ScanNetSplits::V2 => [
            include_str!("../../manifests/scannetv2_train.txt"),
            include_str!("../../manifests/scannetv2_val.txt"),
            include_str!("../../manifests/scannetv2_test.txt"),
        ],
    };
    let mut scenes = BTreeMap::new();
    for (split, text) in Split::ALL.into_iter().zip(lists) {
        for s in text.lines().map(str::trim).filter(|s| !s.is_empty()) {
            scenes.insert(s.to_owned(), split);
        }
    }
    SplitMap { scenes, ranges: BTreeMap::new(), source: format!("embedded ScanNet {which:?} benchmark lists") }
}

/// The split named by a `<split>/scans/<scene>` folder (the reference's ScanNet tree).
pub fn folder_split(path: &Path) -> Option<Split> {
    let comps: Vec<&std::ffi::OsStr> = path.components().map(|c| c.as_os_str()).collect();
    comps.windows(2).find(|w| w[1] == "scans").and_then(|w| Split::from_tag(&w[0].to_string_lossy()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn embedded_lists_have_the_published_sizes() {
        let m = three_dmatch_default();
        let count = |s| m.scenes.values().filter(|&&v| v == s).count();
        assert_eq!((count(Split::Train), count(Split::Valid), count(Split::Test)), (46, 8, 8));
        assert_eq!(m.get("7-scenes-redkitchen"), Some(Split::Test));
        assert_eq!(m.get("7-scenes-fire"), Some(Split::Valid));
        for (which, sizes) in [(ScanNetSplits::V1, (1045, 156, 312)), (ScanNetSplits::V2, (1201, 312, 100))] {
            let m = scannet_default(which);
            let count = |s| m.scenes.values().filter(|&&v| v == s).count();
            assert_eq!((count(Split::Train), count(Split::Valid), count(Split::Test)), sizes, "{which:?}");
        }
    }

    #[test]
    fn tagged_parsing_and_errors() {
        let p = Path::new("s.txt");
        let m = parse_tagged(p, "# comment\nTRAIN, a\n\n  valid ,b \nTEST,c\n").unwrap();
        assert_eq!(
            (m.get("a"), m.get("b"), m.get("c"), m.get("d")),
            (Some(Split::Train), Some(Split::Valid), Some(Split::Test), None)
        );
        let e = parse_tagged(p, "TRAIN, a\nBOGUS, b\n").unwrap_err().to_string();
        assert!(e.contains("s.txt") && e.contains("line 2"), "{e}");
        // Frame ranges split one sequence by time; frames outside them are in no split.
        let m = parse_tagged(p, "TRAIN, t, 0-449\nVALID, t, 500-722\nTEST, u\n").unwrap();
        let at = |f| m.get_frame("t", f);
        assert_eq!(
            (at(0), at(449), at(450), at(499), at(500), at(722), at(723)),
            (Some(Split::Train), Some(Split::Train), None, None, Some(Split::Valid), Some(Split::Valid), None)
        );
        assert_eq!(m.get_frame("u", 5), Some(Split::Test));
        for bad in ["TRAIN, t, 5-3", "TRAIN, t, 0-10\nVALID, t, 10-20", "TRAIN, t, x-3", "TRAIN, t, 1-2, 3"] {
            let e = parse_tagged(p, bad).unwrap_err().to_string();
            assert!(e.contains("s.txt") && e.contains("line"), "{bad}: {e}");
        }
    }

    #[test]
    fn folder_split_from_scannet_tree() {
        assert_eq!(folder_split(Path::new("/d/valid/scans/scene0001_00")), Some(Split::Valid));
        assert_eq!(folder_split(Path::new("/d/scene0001_00")), None);
    }
}

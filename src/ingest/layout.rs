//! Discovery of scenes and frame candidates in the three on-disk layouts:
//! 3DMatch (`<scene>/camera-intrinsics.txt`, `<scene>/seq-XX/frame-NNNNNN.*`),
//! the ScanNet SensReader export (`<scene>/{color,depth,pose,intrinsic}/`, also below
//! `<split>/scans/`) and raw ScanNet `<scene>/<scene>.sens`.

use super::tum::{self, TumIntrinsics};
use super::{Dataset, DatasetChoice, IngestOptions, Reject};
use crate::error::{Error, Result};
use crate::geom::Intrinsics;
use crate::geom::Pose;
use crate::io::text::{parse_intrinsics, read_text};
use std::path::{Path, PathBuf};

#[derive(Clone, Debug)]
pub enum SceneLayout {
    ThreeDMatch { intrinsics: PathBuf, sequences: Vec<PathBuf> },
    Tum { intrinsics: TumIntrinsics, user_k: Option<Intrinsics> },
    ScanNetExport,
    Sens { file: PathBuf },
}

#[derive(Clone, Debug)]
pub struct SceneSource {
    pub dataset: Dataset,
    pub scene: String,
    pub dir: PathBuf,
    pub layout: SceneLayout,
}

/// A frame whose files exist, before anything is decoded.
#[derive(Clone, Debug)]
pub struct Candidate {
    pub dataset: Dataset,
    pub scene: String,
    pub sequence: String,
    pub frame_id: i64,
    pub color: PathBuf,
    pub depth: PathBuf,
    pub pose: PathBuf,
    /// A pose computed at discovery (TUM's interpolated ground truth); else `pose` is parsed.
    pub known_pose: Option<Pose>,
    /// Raw depth units per metre.
    pub depth_scale: f32,
    pub color_k: Intrinsics,
    pub depth_k: Intrinsics,
}

const MAX_DEPTH: usize = 4;

/// 3DMatch and ScanNet store depth PNGs in millimetres.
pub const MM_PER_M: f32 = 1000.0;

fn sorted_entries(dir: &Path) -> Result<Vec<std::fs::DirEntry>> {
    let mut v = std::fs::read_dir(dir)
        .map_err(|e| Error::io(dir, e))?
        .collect::<std::io::Result<Vec<_>>>()
        .map_err(|e| Error::io(dir, e))?;
    v.sort_by_key(|e| e.file_name());
    Ok(v)
}

fn name_of(p: &Path) -> String {
    p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default()
}

fn classify(dir: &Path, opts: &IngestOptions) -> Result<Option<SceneSource>> {
    let scene = name_of(dir);
    let choice = opts.dataset;
    let want_3dm = matches!(choice, DatasetChoice::Auto | DatasetChoice::ThreeDMatch);
    let want_tum = matches!(choice, DatasetChoice::Auto | DatasetChoice::Tum);
    let want_sn = matches!(choice, DatasetChoice::Auto | DatasetChoice::ScanNet);
    let k = dir.join("camera-intrinsics.txt");
    if want_3dm && k.is_file() {
        let sequences = sorted_entries(dir)?
            .into_iter()
            .map(|e| e.path())
            .filter(|p| p.is_dir() && name_of(p).starts_with("seq"))
            .collect();
        let layout = SceneLayout::ThreeDMatch { intrinsics: k, sequences };
        return Ok(Some(SceneSource { dataset: Dataset::ThreeDMatch, scene, dir: dir.to_owned(), layout }));
    }
    if want_tum && tum::is_sequence(dir) {
        let layout = SceneLayout::Tum { intrinsics: opts.tum_intrinsics, user_k: opts.camera };
        return Ok(Some(SceneSource { dataset: Dataset::Tum, scene, dir: dir.to_owned(), layout }));
    }
    if !want_sn {
        return Ok(None);
    }
    // The decoded export is preferred when a scene has both: it is what the user extracted.
    if dir.join("color").is_dir() && dir.join("pose").is_dir() {
        return Ok(Some(SceneSource {
            dataset: Dataset::ScanNet,
            scene,
            dir: dir.to_owned(),
            layout: SceneLayout::ScanNetExport,
        }));
    }
    let own = dir.join(format!("{scene}.sens"));
    let file = if own.is_file() {
        Some(own)
    } else {
        sorted_entries(dir)?.into_iter().map(|e| e.path()).find(|p| p.extension().is_some_and(|x| x == "sens"))
    };
    Ok(file.map(|file| SceneSource {
        dataset: Dataset::ScanNet,
        scene,
        dir: dir.to_owned(),
        layout: SceneLayout::Sens { file },
    }))
}

/// Every scene under `root` (the root itself may be one scene), in sorted path order.
pub fn discover(root: &Path, opts: &IngestOptions) -> Result<Vec<SceneSource>> {
    let mut out = Vec::new();
    let mut stack = vec![(root.to_owned(), 0usize)];
    while let Some((dir, depth)) = stack.pop() {
        if let Some(s) = classify(&dir, opts)? {
            out.push(s);
            continue;
        }
        if depth < MAX_DEPTH {
            let subdirs = sorted_entries(&dir)?
                .into_iter()
                .map(|e| e.path())
                .filter(|p| p.is_dir() && !name_of(p).starts_with('.'));
            let mut subdirs: Vec<_> = subdirs.collect();
            subdirs.reverse(); // stack order: visit in sorted order
            stack.extend(subdirs.into_iter().map(|p| (p, depth + 1)));
        }
    }
    if out.is_empty() {
        return Err(Error::format(root, "no ScanNet (export or .sens), 3DMatch RGB-D or TUM RGB-D scenes found"));
    }
    out.sort_by(|a, b| a.dir.cmp(&b.dir));
    Ok(out)
}

/// FNV-1a over every input file's path, size and mtime plus the options, in sorted path
/// order: a rerun on the same inputs reuses the earlier tables; any changed file
/// invalidates them. Scenes come sorted and never nest, and each folder is walked in name
/// order, so the walk visits files in sorted order without collecting them.
pub fn fingerprint(scenes: &[SceneSource], opts: &IngestOptions) -> Result<String> {
    let mut h = crate::io::Fnv::default();
    h.bytes(env!("CARGO_PKG_VERSION").as_bytes());
    h.bytes(format!("{opts:?}").as_bytes());
    for s in scenes {
        visit_files(&s.dir, &mut |p| {
            let m = std::fs::metadata(p).map_err(|e| Error::io(p, e))?;
            let mtime = m.modified().ok().and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok());
            h.bytes(format!("{}|{}|{:?}\n", p.display(), m.len(), mtime).as_bytes());
            Ok(())
        })?;
    }
    Ok(h.hex())
}

/// Every file below `dir`, depth first in name order, which is sorted path order.
fn visit_files(dir: &Path, f: &mut dyn FnMut(&Path) -> Result<()>) -> Result<()> {
    for e in sorted_entries(dir)? {
        let p = e.path();
        if p.is_dir() {
            visit_files(&p, f)?;
        } else {
            f(&p)?;
        }
    }
    Ok(())
}

/// Frame candidates of a file-based scene, and rejects for incomplete frames, empty
/// sequences and unreadable intrinsics. `.sens` scenes are streamed elsewhere.
pub fn candidates(s: &SceneSource) -> (Vec<Candidate>, Vec<Reject>) {
    let mut rejects = Vec::new();
    let result = match &s.layout {
        SceneLayout::ThreeDMatch { intrinsics, sequences } => three_dmatch(s, intrinsics, sequences, &mut rejects),
        SceneLayout::Tum { intrinsics, user_k } => {
            tum::candidates(&s.scene, &s.dir, *intrinsics, *user_k, &mut rejects)
        }
        SceneLayout::ScanNetExport => scannet_export(s, &mut rejects),
        SceneLayout::Sens { .. } => Ok(Vec::new()),
    };
    match result {
        Ok(c) => (c, rejects),
        Err(e) => {
            rejects.push(Reject::from_error("ingest", &s.dir, None, &e));
            (Vec::new(), rejects)
        }
    }
}

fn three_dmatch(s: &SceneSource, k_path: &Path, seqs: &[PathBuf], rejects: &mut Vec<Reject>) -> Result<Vec<Candidate>> {
    let k = parse_intrinsics(k_path, &read_text(k_path)?)?;
    if seqs.is_empty() {
        rejects.push(Reject::new("ingest", &s.dir, None, "scene has no seq-* directory"));
    }
    let mut out = Vec::new();
    for seq in seqs {
        let mut ids = std::collections::BTreeMap::<i64, [Option<PathBuf>; 3]>::new();
        for e in sorted_entries(seq)? {
            let name = e.file_name().to_string_lossy().into_owned();
            let Some(rest) = name.strip_prefix("frame-") else { continue };
            let Some((num, kind)) = rest.split_once('.') else { continue };
            let Ok(id) = num.parse::<i64>() else { continue };
            let slot = match kind {
                "color.png" | "color.jpg" => 0,
                "depth.png" => 1,
                "pose.txt" => 2,
                _ => continue,
            };
            ids.entry(id).or_default()[slot] = Some(e.path());
        }
        if ids.is_empty() {
            rejects.push(Reject::new("ingest", seq, None, "empty sequence: no frame-NNNNNN files"));
        }
        let sequence = format!("{}_{}", s.scene, name_of(seq));
        for (id, [c, d, p]) in ids {
            match (c, d, p) {
                (Some(color), Some(depth), Some(pose)) => out.push(Candidate {
                    dataset: s.dataset,
                    scene: s.scene.clone(),
                    sequence: sequence.clone(),
                    frame_id: id,
                    color,
                    depth,
                    pose,
                    known_pose: None,
                    depth_scale: MM_PER_M,
                    color_k: k,
                    depth_k: k,
                }),
                (c, d, p) => {
                    let missing: Vec<&str> =
                        [(c.is_none(), "color.png"), (d.is_none(), "depth.png"), (p.is_none(), "pose.txt")]
                            .into_iter()
                            .filter_map(|(m, n)| m.then_some(n))
                            .collect();
                    let path = seq.join(format!("frame-{id:06}"));
                    rejects.push(Reject::new("ingest", &path, Some(id), format!("missing {}", missing.join(", "))));
                }
            }
        }
    }
    Ok(out)
}

fn scannet_export(s: &SceneSource, rejects: &mut Vec<Reject>) -> Result<Vec<Candidate>> {
    let kdir = s.dir.join("intrinsic");
    let kc_path = kdir.join("intrinsic_color.txt");
    let color_k = parse_intrinsics(&kc_path, &read_text(&kc_path)?)?;
    let kd_path = kdir.join("intrinsic_depth.txt");
    let depth_k = parse_intrinsics(&kd_path, &read_text(&kd_path)?)?;
    let mut out = Vec::new();
    for e in sorted_entries(&s.dir.join("color"))? {
        let color = e.path();
        let Some(id) = color.file_stem().and_then(|x| x.to_str()).and_then(|x| x.parse::<i64>().ok()) else { continue };
        let depth = s.dir.join("depth").join(format!("{id}.png"));
        let pose = s.dir.join("pose").join(format!("{id}.txt"));
        let missing: Vec<String> =
            [&depth, &pose].iter().filter(|p| !p.is_file()).map(|p| p.display().to_string()).collect();
        if !missing.is_empty() {
            rejects.push(Reject::new("ingest", &color, Some(id), format!("missing {}", missing.join(", "))));
            continue;
        }
        out.push(Candidate {
            dataset: s.dataset,
            scene: s.scene.clone(),
            sequence: s.scene.clone(),
            frame_id: id,
            color,
            depth,
            pose,
            known_pose: None,
            depth_scale: MM_PER_M,
            color_k,
            depth_k,
        });
    }
    if out.is_empty() && rejects.is_empty() {
        rejects.push(Reject::new("ingest", &s.dir.join("color"), None, "empty sequence: no colour frames"));
    }
    out.sort_by_key(|c| c.frame_id);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn files_are_visited_in_sorted_path_order() {
        let tmp = tempfile::tempdir().unwrap();
        for f in ["a/x", "a/y/z", "a.txt", "a-b", "B", "a0/q", "ab"] {
            let p = tmp.path().join(f);
            std::fs::create_dir_all(p.parent().unwrap()).unwrap();
            std::fs::write(&p, f).unwrap();
        }
        let mut seen = Vec::new();
        visit_files(tmp.path(), &mut |p| Ok(seen.push(p.to_owned()))).unwrap();
        let mut sorted = seen.clone();
        sorted.sort();
        assert_eq!(seen.len(), 7);
        assert_eq!(seen, sorted);
        // Not plain string order: "a-b" < "a/x" as strings, but a folder's files come first.
        assert!(seen.iter().position(|p| p.ends_with("a/x")) < seen.iter().position(|p| p.ends_with("a-b")));
    }
}

//! Ingest and pair manifests end to end: synthetic data in all three layouts (exact
//! poses known), the real SUN3D fixtures (when ../shared is present), and bad input.

use mbf_pipe::geom::relative_pose;
use mbf_pipe::ingest::{self, table, DatasetChoice, FrameSource, IngestOptions};
use mbf_pipe::io::text::{parse_pose, read_text};
use mbf_pipe::pairs::{self, PairsOptions};
use mbf_pipe::synth::{synthesize, SynthConfig, SynthLayout};
use std::path::Path;

fn synth(dir: &Path, layout: SynthLayout, scenes: usize, frames: usize) {
    let cfg = SynthConfig { layout, scenes, frames, seed: 5, depth_size: (160, 120), ..SynthConfig::default() };
    synthesize(&cfg, dir).unwrap();
}

fn split_file(dir: &Path, tag: &str, scenes: &[&str]) -> std::path::PathBuf {
    let p = dir.join(format!("split-{tag}.txt"));
    std::fs::write(&p, scenes.iter().map(|s| format!("{tag}, {s}\n")).collect::<String>()).unwrap();
    p
}

fn pairs_with(root: &Path, work: &Path, split: Option<std::path::PathBuf>) -> pairs::PairsSummary {
    pairs::run(root, work, &PairsOptions { split_file: split, ..PairsOptions::default() }).unwrap()
}

#[test]
fn synthetic_100_frames_give_the_reference_pair_counts_and_exact_relative_poses() {
    let tmp = tempfile::tempdir().unwrap();
    let (data, work) = (tmp.path().join("data"), tmp.path().join("work"));
    synth(&data, SynthLayout::ThreeDMatch, 1, 100);
    let s = pairs_with(&data, &work, Some(split_file(tmp.path(), "TRAIN", &["scene0000_00"])));
    assert_eq!(s.counts["train"], 60);
    let train = pairs::read_manifest(&work, "train").unwrap();
    assert_eq!((train[0].frame0, train[0].frame1), (20, 0), "view 0 is the later frame");
    let frames = table::read_frames(&work.join(ingest::FRAMES_FILE)).unwrap();
    assert_eq!(frames.len(), 100);
    // The manifest's ground truth is inv(P1) P0 of the poses synth wrote.
    for p in &train {
        let pose_of = |id: i64| {
            let f = data.join(format!("scene0000_00/seq-01/frame-{id:06}.pose.txt"));
            parse_pose(&f, &read_text(&f).unwrap()).unwrap()
        };
        let want = relative_pose(&pose_of(p.frame0), &pose_of(p.frame1));
        assert!((p.gt - want).abs().max() < 1e-12);
    }
    let s = pairs_with(&data, &work, Some(split_file(tmp.path(), "TEST", &["scene0000_00"])));
    assert_eq!((s.counts["train"], s.counts["test"]), (0, 3));
    let test = pairs::read_manifest(&work, "test").unwrap();
    let ids: Vec<_> = test.iter().map(|p| (p.frame0, p.frame1)).collect();
    assert_eq!(ids, vec![(20, 0), (40, 20), (60, 40)]);
    // The same inputs again: nothing rebuilt. A changed split file: rebuilt.
    let manifest = pairs::manifest_path(&work, "test");
    let modified = || std::fs::metadata(&manifest).unwrap().modified().unwrap();
    let before = modified();
    let split = tmp.path().join("split-TEST.txt");
    let again = pairs_with(&data, &work, Some(split.clone()));
    assert_eq!((again.counts["test"], modified()), (3, before), "skipped");
    std::fs::write(&split, "TRAIN, scene0000_00\n").unwrap();
    let changed = pairs_with(&data, &work, Some(split));
    assert_eq!((changed.counts["train"], changed.counts["test"]), (60, 0));
    assert_ne!(modified(), before);
}

#[test]
fn scannet_export_and_sens_read_the_same_frames_and_reject_inf_poses() {
    let tmp = tempfile::tempdir().unwrap();
    let mut per_layout = Vec::new();
    for layout in [SynthLayout::ScanNet, SynthLayout::Sens] {
        let data = tmp.path().join(format!("{layout:?}"));
        let work = tmp.path().join(format!("{layout:?}-work"));
        synth(&data, layout, 1, 45);
        let s = ingest::run(&data, &work, &IngestOptions { dataset: DatasetChoice::ScanNet }).unwrap();
        let frames = table::read_frames(&work.join(ingest::FRAMES_FILE)).unwrap();
        let rejects = table::read_rejects(&work.join(ingest::REJECTS_FILE)).unwrap();
        // synth writes all -inf poses on every 37th frame of ScanNet layouts.
        let bad: Vec<i64> = rejects.iter().filter_map(|r| r.frame).collect();
        assert!(!bad.is_empty(), "{layout:?}: no -inf pose rejected");
        for r in &rejects {
            assert!(r.reason.contains("non-finite"), "{r:?}");
            let named = if layout == SynthLayout::Sens { ".sens" } else { "pose" };
            assert!(r.path.contains(named), "{r:?}");
        }
        assert_eq!(s.frames + bad.len(), 45);
        let f = &frames[0];
        assert_eq!(f.depth_size, (160, 120));
        assert_eq!(f.color_size, (1296 / 4, 968 / 4), "ScanNet's colour camera, scaled with the depth size");
        let loaded = ingest::load::load_frame(f).unwrap();
        assert_eq!(loaded.rgb.dimensions(), f.color_size);
        assert_eq!(loaded.depth.width, 160);
        if layout == SynthLayout::Sens {
            assert!(matches!(f.source, FrameSource::Sens { .. }));
        }
        per_layout.push((frames, loaded.depth));
    }
    // Same seed, same scene: the export and the .sens agree on poses, ids and depth.
    let (a, b) = (&per_layout[0], &per_layout[1]);
    assert_eq!(a.0.len(), b.0.len());
    for (x, y) in a.0.iter().zip(&b.0) {
        assert_eq!(x.frame_id, y.frame_id);
        // Export prints poses with %f (6 decimals); .sens stores f32.
        assert!((x.pose - y.pose).abs().max() < 2e-6);
        assert!((x.color_k.fx - y.color_k.fx).abs() < 1e-3);
    }
    assert_eq!(a.1, b.1, "depth is lossless in both layouts");
}

#[test]
fn bad_input_becomes_reject_rows_and_the_run_finishes() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    synth(&data, SynthLayout::ThreeDMatch, 1, 30);
    let seq = data.join("scene0000_00/seq-01");
    std::fs::write(seq.join("frame-000003.color.png"), b"\x89PNG\r\n\x1a\nnot really").unwrap();
    std::fs::write(seq.join("frame-000004.pose.txt"), "1 0 0 nan\n0 1 0 0\n0 0 1 0\n0 0 0 1\n").unwrap();
    std::fs::remove_file(seq.join("frame-000005.depth.png")).unwrap();
    // A depth map of the wrong size.
    let small = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_pixel(8, 6, image::Luma([1000]));
    small.save(seq.join("frame-000006.depth.png")).unwrap();
    std::fs::create_dir(data.join("scene0000_00/seq-02")).unwrap();
    // A truncated .sens scene beside it.
    let sens = tmp.path().join("sens");
    synth(&sens, SynthLayout::Sens, 1, 12);
    let sf = sens.join("scene0000_00/scene0000_00.sens");
    let len = std::fs::metadata(&sf).unwrap().len();
    let f = std::fs::OpenOptions::new().write(true).open(&sf).unwrap();
    f.set_len(len * 2 / 3).unwrap();
    std::fs::rename(sens.join("scene0000_00"), data.join("scene0001_00")).unwrap();
    std::fs::rename(data.join("scene0001_00/scene0000_00.sens"), data.join("scene0001_00/scene0001_00.sens")).unwrap();

    let work = tmp.path().join("work");
    let s = ingest::run(&data, &work, &IngestOptions::default()).unwrap();
    let rejects = table::read_rejects(&work.join(ingest::REJECTS_FILE)).unwrap();
    let find = |needle: &str, reason: &str| {
        rejects
            .iter()
            .find(|r| r.path.contains(needle) && r.reason.contains(reason))
            .unwrap_or_else(|| panic!("no reject for {needle} / {reason}: {rejects:#?}"))
    };
    assert_eq!(find("frame-000003.color.png", "decode").frame, Some(3));
    assert_eq!(find("frame-000004.pose.txt", "non-finite").frame, Some(4));
    assert_eq!(find("frame-000005", "missing depth.png").frame, Some(5));
    assert_eq!(find("frame-000006.depth.png", "wrong size").frame, Some(6));
    find("seq-02", "empty sequence");
    find("scene0001_00.sens", "truncated");
    let frames = table::read_frames(&work.join(ingest::FRAMES_FILE)).unwrap();
    let sens_frames = frames.iter().filter(|f| f.scene == "scene0001_00").count();
    assert!(sens_frames >= 4 && sens_frames < 12, "frames before the truncation are kept: {sens_frames}");
    assert_eq!(frames.iter().filter(|f| f.scene == "scene0000_00").count(), 26);
    assert_eq!(s.frames, frames.len());
}

#[test]
fn rerun_reuses_a_changed_input_invalidates_and_output_is_deterministic() {
    let tmp = tempfile::tempdir().unwrap();
    let (data, work) = (tmp.path().join("data"), tmp.path().join("work"));
    synth(&data, SynthLayout::ThreeDMatch, 1, 25);
    assert!(!ingest::run(&data, &work, &IngestOptions::default()).unwrap().reused);
    let bytes = std::fs::read(work.join(ingest::FRAMES_FILE)).unwrap();
    // Same input, fresh work dir: the same bytes.
    let work2 = tmp.path().join("work2");
    ingest::run(&data, &work2, &IngestOptions::default()).unwrap();
    assert!(bytes == std::fs::read(work2.join(ingest::FRAMES_FILE)).unwrap());
    assert!(ingest::run(&data, &work, &IngestOptions::default()).unwrap().reused);
    std::fs::remove_file(data.join("scene0000_00/seq-01/frame-000010.pose.txt")).unwrap();
    let third = ingest::run(&data, &work, &IngestOptions::default()).unwrap();
    assert!(!third.reused);
    assert_eq!(third.frames, 24);
}

#[test]
fn real_sun3d_fixture_ingests_and_pairs_reproject() {
    let Some(root) = mbf_pipe::shared::shared_path("fixtures/3dmatch") else { return };
    let tmp = tempfile::tempdir().unwrap();
    let work = tmp.path().join("work");
    // Without flags: the scene is in no published list, so it is reported and skipped.
    let s = pairs::run(&root, &work, &PairsOptions::default()).unwrap();
    assert_eq!(s.counts.values().sum::<usize>(), 0);
    let rejects = table::read_rejects(&work.join(ingest::REJECTS_FILE)).unwrap();
    assert!(rejects.iter().any(|r| r.stage == "pairs" && r.reason.contains("sun3d-studyroom-demo")));
    let frames = table::read_frames(&work.join(ingest::FRAMES_FILE)).unwrap();
    assert_eq!(frames.len(), 50);
    assert_eq!(frames[0].frame_id, 3160);
    assert_eq!((frames[0].color_k.fx, frames[0].color_k.cx), (570.342205, 320.0));

    let split = split_file(tmp.path(), "TEST", &["sun3d-studyroom-demo"]);
    let s = pairs_with(&root, &work, Some(split));
    assert_eq!(s.counts["test"], 1, "ceil(50/20) = 3 strided frames -> 1 pair");
    let split = split_file(tmp.path(), "TRAIN", &["sun3d-studyroom-demo"]);
    pairs_with(&root, &work, Some(split));
    let train = pairs::read_manifest(&work, "train").unwrap();
    assert_eq!(train.len(), 10);
    // The ground truth maps view-0 points into view 1: most reprojected depth agrees.
    let p = &train[0];
    let f0 = ingest::load::load_frame(&frames[p.row0.unwrap()]).unwrap();
    let f1 = ingest::load::load_frame(&frames[p.row1.unwrap()]).unwrap();
    let k = frames[0].depth_k;
    let (mut ok, mut n) = (0, 0);
    for v in (0..480).step_by(4) {
        for u in (0..640).step_by(4) {
            let z = f0.depth.at(u, v) as f64;
            if z == 0.0 {
                continue;
            }
            let x0 =
                nalgebra::Vector4::new((u as f64 + 0.5 - k.cx) / k.fx * z, (v as f64 + 0.5 - k.cy) / k.fy * z, z, 1.0);
            let x1 = p.gt * x0;
            let (u1, v1) = (k.fx * x1.x / x1.z + k.cx, k.fy * x1.y / x1.z + k.cy);
            if u1 < 0.0 || v1 < 0.0 || u1 >= 640.0 || v1 >= 480.0 {
                continue;
            }
            let z1 = f1.depth.at(u1 as usize, v1 as usize) as f64;
            if z1 == 0.0 {
                continue;
            }
            n += 1;
            ok += ((z1 - x1.z).abs() < 0.03) as usize;
        }
    }
    let share = ok as f64 / n as f64;
    assert!(share > 0.5, "only {share:.2} of reprojected pixels within 3 cm");
}

//! prepare end to end on synthetic data: tables against brute force, sharded runs equal
//! to a single run, resume after kill -9 byte-identical, verify, and the reader.

use mbf_pipe::pairs::Split;
use mbf_pipe::prep::reader::ShardStore;
use mbf_pipe::prep::run::{self, shards_dir, PrepareOptions};
use mbf_pipe::synth::{synthesize, SynthConfig, SynthLayout};
use std::path::Path;
use std::sync::Arc;

const SIZE: usize = 48;

/// Synthetic 3DMatch scenes at 160x120.
fn scenes(dir: &Path, scenes: usize, frames: usize, seed: u64) {
    let cfg = SynthConfig {
        layout: SynthLayout::ThreeDMatch,
        scenes,
        frames,
        seed,
        depth_size: (160, 120),
        ..SynthConfig::default()
    };
    synthesize(&cfg, dir).unwrap();
}

fn data(dir: &Path, frames: usize) {
    scenes(dir, 3, frames, 11);
}

fn one_scene(root: &Path, frames: usize, seed: u64) {
    scenes(root, 1, frames, seed);
}

fn opts() -> PrepareOptions {
    // The CLI's defaults but for these two, which the kill -9 run passes as flags.
    PrepareOptions { size: SIZE, frames_per_file: 6, ..PrepareOptions::default() }
}

/// Names of the files that differ (or exist on one side only).
fn differing(a: &[(String, Vec<u8>)], b: &[(String, Vec<u8>)]) -> Vec<String> {
    let names: std::collections::BTreeSet<&String> = a.iter().chain(b).map(|x| &x.0).collect();
    let get = |v: &[(String, Vec<u8>)], n: &str| v.iter().find(|x| x.0 == n).map(|x| x.1.clone());
    names.into_iter().filter(|n| get(a, n) != get(b, n)).cloned().collect()
}

/// Every shard file's bytes, by name (markers included: they hash the files).
fn shard_bytes(work: &Path) -> Vec<(String, Vec<u8>)> {
    let mut v: Vec<(String, Vec<u8>)> = std::fs::read_dir(shards_dir(work))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "parquet" || x == "done"))
        .map(|p| (p.file_name().unwrap().to_string_lossy().into_owned(), std::fs::read(&p).unwrap()))
        .collect();
    v.sort();
    v
}

fn sq(a: &[f32; 3], b: &[f32; 3]) -> f32 {
    let (dx, dy, dz) = (a[0] - b[0], a[1] - b[1], a[2] - b[2]);
    dx * dx + dy * dy + dz * dz
}

/// Brute-force radius search: (squared distance, index) strictly inside r, sorted.
fn brute(sup: &[[f32; 3]], q: &[f32; 3], r: f32) -> Vec<(f32, i32)> {
    let mut v: Vec<(f32, i32)> =
        sup.iter().enumerate().map(|(i, s)| (sq(s, q), i as i32)).filter(|x| x.0 < r * r).collect();
    v.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    v
}

#[test]
fn tables_match_brute_force_and_reader_round_trips() {
    let tmp = tempfile::tempdir().unwrap();
    let (root, work) = (tmp.path().join("data"), tmp.path().join("work"));
    data(&root, 45);
    let o = PrepareOptions { splits: vec![Split::Test], ..opts() };
    let s = run::run(&root, &work, &o).unwrap();
    assert!(s.index_complete && s.frames_written > 0, "{s:?}");
    let store = Arc::new(ShardStore::open(&work).unwrap());
    let tables = mbf_pipe::io::parquet::read_table(&shards_dir(&work).join("test-00000.parquet")).unwrap();
    let frames = mbf_pipe::prep::shard::from_table(&tables).unwrap();
    let cfg = &s.settings["test/3dmatch"];
    assert_eq!(cfg.limits, [37, 18, 22]);
    for f in frames.iter().take(2) {
        assert_eq!(store.get(&f.sequence, f.frame_id).unwrap(), *f, "random access equals the table row");
        assert_eq!(f.depth.len(), SIZE * SIZE);
        for l in 0..3 {
            let r = cfg.radii[l];
            let (pts, img) = (&f.pts[l], &f.img_pts[l]);
            assert_eq!(img.len(), (SIZE >> l) * (SIZE >> l));
            for (i, q) in pts.iter().enumerate() {
                // Conv neighbours: exactly the brute-force order (canonical ties), truncated.
                let b = brute(pts, q, r);
                let want: Vec<i32> =
                    b.iter().map(|x| x.1).chain(std::iter::repeat(pts.len() as i32)).take(f.conv[l].width).collect();
                assert_eq!(f.conv[l].row(i), &want[..], "conv l{l} row {i}");
                // V2G: the k nearest image points within r (distances equal; ties may differ at the cut).
                let bi = brute(img, q, r);
                for (j, &s) in f.i2p[l].row(i).iter().enumerate() {
                    match bi.get(j) {
                        Some(&(d, _)) => assert_eq!(sq(&img[s as usize], q), d, "i2p l{l} row {i} col {j}"),
                        None => assert_eq!(s, img.len() as i32),
                    }
                }
            }
            for (i, q) in img.iter().enumerate() {
                let b = brute(pts, q, r);
                let s = f.p2i[l].row(i)[0];
                match b.first() {
                    Some(&(d, _)) => assert_eq!(sq(&pts[s as usize], q), d, "p2i l{l} row {i}"),
                    None => assert_eq!(s, pts.len() as i32),
                }
            }
            if l < 2 {
                for (i, q) in f.pts[l + 1].iter().enumerate() {
                    let b = brute(pts, q, r);
                    let want: Vec<i32> = b
                        .iter()
                        .map(|x| x.1)
                        .chain(std::iter::repeat(pts.len() as i32))
                        .take(f.pool[l].width)
                        .collect();
                    assert_eq!(f.pool[l].row(i), &want[..], "pool l{l} row {i}");
                }
                for (i, q) in pts.iter().enumerate() {
                    let b = brute(&f.pts[l + 1], q, 2.0 * r);
                    let s = f.up[l].row(i)[0];
                    match b.first() {
                        Some(&(d, _)) => assert_eq!(sq(&f.pts[l + 1][s as usize], q), d),
                        None => assert_eq!(s, f.pts[l + 1].len() as i32),
                    }
                }
            }
        }
    }
    // Prefetching yields the same frames in order.
    let keys: Vec<_> = frames.iter().map(|f| (f.sequence.clone(), f.frame_id)).collect();
    let got: Vec<_> = store.prefetch(keys, 2).map(|r| r.unwrap()).collect();
    assert_eq!(got, frames);
    assert!(run::verify(&work).unwrap().contains("all consistent"));
    // A damaged shard is caught by verify.
    let p = shards_dir(&work).join("test-00000.parquet");
    let mut b = std::fs::read(&p).unwrap();
    let mid = b.len() / 2;
    b[mid] ^= 0xff;
    std::fs::write(&p, b).unwrap();
    assert!(run::verify(&work).unwrap_err().to_string().contains("test-00000.parquet"));
}

#[test]
fn three_shards_one_by_one_equal_one_run_and_kill_9_resumes_to_the_same_bytes() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("data");
    data(&root, 45);
    let whole = tmp.path().join("whole");
    run::run(&root, &whole, &opts()).unwrap();
    let reference = shard_bytes(&whole);
    assert!(reference.len() > 6, "several files");

    let sharded = tmp.path().join("sharded");
    for i in 0..3 {
        let s = run::run(&root, &sharded, &PrepareOptions { shard: (i, 3), ..opts() }).unwrap();
        assert_eq!(s.index_complete, i == 2, "the index completes with the last shard");
        if i < 2 {
            let index = shards_dir(&sharded).join(run::INDEX_FILE);
            let leftovers: Vec<_> = std::fs::read_dir(shards_dir(&sharded))
                .unwrap()
                .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
                .filter(|n| n.starts_with(run::INDEX_FILE))
                .collect();
            assert!(!index.exists() && leftovers.is_empty(), "no index while waiting: {leftovers:?}");
        }
    }
    assert_eq!(differing(&shard_bytes(&sharded), &reference), Vec::<String>::new());
    assert!(matches!(run::merge_index(&sharded).unwrap(), run::IndexState::Complete(n) if n > 0));
    let idx = |w: &Path| std::fs::read(shards_dir(w).join(run::INDEX_FILE)).unwrap();
    assert_eq!(idx(&sharded), idx(&whole));

    // kill -9 mid-run, then rerun: the same bytes as the uninterrupted run.
    let killed = tmp.path().join("killed");
    let bin = env!("CARGO_BIN_EXE_mbf-pipe");
    let args = [
        "prepare",
        root.to_str().unwrap(),
        "--out",
        killed.to_str().unwrap(),
        "--size",
        "48",
        "--frames-per-file",
        "6",
    ];
    let mut child = std::process::Command::new(bin).args(args).stderr(std::process::Stdio::null()).spawn().unwrap();
    let t0 = std::time::Instant::now();
    loop {
        let done = std::fs::read_dir(shards_dir(&killed))
            .map(|d| d.filter_map(|e| e.ok()).filter(|e| e.path().extension().is_some_and(|x| x == "done")).count())
            .unwrap_or(0);
        if done >= 1 || t0.elapsed().as_secs() > 300 {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    let partial = shard_bytes(&killed);
    assert!(partial.len() < reference.len(), "killed before the end");
    let out = std::process::Command::new(bin).args(args).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stdout).contains("already done"));
    assert_eq!(differing(&shard_bytes(&killed), &reference), Vec::<String>::new());
    // A killed run's temporaries are not left behind by the rerun.
    assert!(std::fs::read_dir(shards_dir(&killed)).unwrap().all(|e| !e
        .unwrap()
        .file_name()
        .to_string_lossy()
        .contains(".tmp-")));

    // A changed input file redoes exactly the unit that reads it.
    std::thread::sleep(std::time::Duration::from_millis(20));
    let depth = root.join("scene0001_00/seq-01/frame-000020.depth.png");
    std::fs::write(&depth, std::fs::read(&depth).unwrap()).unwrap();
    let s = run::run(&root, &whole, &opts()).unwrap();
    assert_eq!((s.files_written, s.files_skipped), (1, s.files_total - 1));
    // The marker records the new mtime; the tables are the same bytes.
    let redone = differing(&shard_bytes(&whole), &reference);
    assert_eq!(redone, vec!["valid-00000.parquet.done".to_string()]);
}

#[test]
fn frames_of_two_sequences_with_the_same_ids_stay_apart() {
    let tmp = tempfile::tempdir().unwrap();
    let (root, work) = (tmp.path().join("data"), tmp.path().join("work"));
    one_scene(&root, 41, 2);
    // A second sequence whose frame ids restart at 0, with different depth (0.5 m nearer).
    let (a, b) = (root.join("scene0000_00/seq-01"), root.join("scene0000_00/seq-02"));
    std::fs::create_dir(&b).unwrap();
    for e in std::fs::read_dir(&a).unwrap() {
        let p = e.unwrap().path();
        let to = b.join(p.file_name().unwrap());
        if p.to_string_lossy().ends_with("depth.png") {
            let img = image::open(&p).unwrap().into_luma16();
            let nearer = image::ImageBuffer::from_fn(img.width(), img.height(), |x, y| {
                image::Luma([img.get_pixel(x, y)[0].saturating_sub(500)])
            });
            image::DynamicImage::ImageLuma16(nearer).save(&to).unwrap();
        } else {
            std::fs::copy(&p, &to).unwrap();
        }
    }
    let pairs = mbf_pipe::pairs::PairsOptions { split_file: Some(root.join("splits.txt")), ..Default::default() };
    run::run(&root, &work, &PrepareOptions { pairs, splits: vec![Split::Test], ..opts() }).unwrap();
    let store = ShardStore::open(&work).unwrap();
    assert_eq!(store.len(), 4, "frames 20 and 0 of both sequences");
    let f1 = store.get("scene0000_00_seq-01", 0).unwrap();
    let f2 = store.get("scene0000_00_seq-02", 0).unwrap();
    assert_eq!((f1.sequence.as_str(), f2.sequence.as_str()), ("scene0000_00_seq-01", "scene0000_00_seq-02"));
    assert_ne!(f1.depth, f2.depth);
}

#[test]
fn an_unreadable_first_training_pair_is_a_reject_and_the_next_pair_calibrates() {
    let tmp = tempfile::tempdir().unwrap();
    let (root, work) = (tmp.path().join("data"), tmp.path().join("work"));
    one_scene(&root, 45, 4);
    let split = tmp.path().join("split.txt");
    std::fs::write(&split, "TRAIN, scene0000_00\n").unwrap();
    let pairs = mbf_pipe::pairs::PairsOptions { split_file: Some(split), ..Default::default() };
    mbf_pipe::pairs::run(&root, &work, &pairs).unwrap();
    // Corrupted after ingest validated it, keeping size and mtime so that ingest's
    // fingerprint still holds (a disk error, say): frame 20 is view 0 of the first
    // training pair (20, 0).
    let bad = root.join("scene0000_00/seq-01/frame-000020.depth.png");
    let (len, mtime) = (std::fs::metadata(&bad).unwrap().len(), std::fs::metadata(&bad).unwrap().modified().unwrap());
    std::fs::write(&bad, vec![7u8; len as usize]).unwrap();
    std::fs::File::options().write(true).open(&bad).unwrap().set_modified(mtime).unwrap();
    let s = run::run(&root, &work, &PrepareOptions { pairs, splits: vec![Split::Train], ..opts() }).unwrap();
    assert!(s.calibration.starts_with("skipped pair scene0000_00_seq-01/20-0"), "{}", s.calibration);
    assert!(s.calibration.contains("frame-000020.depth.png"), "{}", s.calibration);
    assert!(s.calibration.ends_with("limits from scene0000_00_seq-01 frames 21 and 1"), "{}", s.calibration);
    assert_eq!(s.rejects, 1);
    // 5 training pairs (45 - 40) use frames 0..5 and 20..25; all but the bad one are prepared.
    assert_eq!(s.frames_written, 9);
    let rejects = mbf_pipe::ingest::table::read_rejects(&shards_dir(&work).join("rejects.parquet")).unwrap();
    assert_eq!(rejects.len(), 1);
    assert!(rejects[0].path.ends_with("frame-000020.depth.png") && rejects[0].frame == Some(20), "{:?}", rejects[0]);
}

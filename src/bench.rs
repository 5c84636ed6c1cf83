//! `mbf-pipe bench`: throughput on synthetic frames (record results in docs/BENCHMARKS.md).

use crate::error::Result;
use crate::ingest::{self, load};
use crate::synth::{SynthConfig, SynthLayout};
use rayon::prelude::*;
use std::time::Instant;

#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum Which {
    /// Decode + validate + depth completion of 640x480 frames, all cores.
    Ingest,
    /// The whole prepare stage on 640x480 frames (all cores), and its steps on one thread.
    Prepare,
    /// Correspondences for 16384 x 16384 32-d descriptors, both directions, top-200 each.
    Corr,
    /// PointMBF descriptors for one pair of 128x128 views (eval mode), all cores.
    Features,
    /// Heap of prepare's passes over a ScanNet-sized table (`--frames`, e.g. 2500000), metadata only.
    PrepareMemory,
    /// One training step, batch 2 pairs of 128x128 views (8 does not fit 24 GiB), forward and
    /// backward, with the heap per network stage.
    Train,
}

pub fn run(which: Which, frames: usize) -> Result<String> {
    match which {
        Which::Ingest => bench_ingest(frames),
        Which::Prepare => bench_prepare(frames),
        Which::PrepareMemory => bench_prepare_memory(frames),
        Which::Corr => Ok(format!(
            "bench corr: 16384 x 16384 32-d, both directions, top-200 each, {} threads: {:.1} ms (median of 5)",
            rayon::current_num_threads(),
            crate::register::correspondences::bench_correspondences(16384)
        )),
        Which::Features => crate::model::infer::bench_features(frames.clamp(1, 20)),
        Which::Train => crate::train::bench_step(2, frames.clamp(1, 5)),
    }
}

fn synth_scene(frames: usize) -> Result<std::path::PathBuf> {
    let dir = std::env::temp_dir().join(format!("mbf-bench-{}", std::process::id()));
    let cfg = SynthConfig { layout: SynthLayout::ThreeDMatch, scenes: 1, frames, seed: 1, ..SynthConfig::default() };
    crate::synth::synthesize(&cfg, &dir)?;
    Ok(dir)
}

/// This process's CPU time and the machine's stolen and total CPU time (Linux; zeros
/// elsewhere): on a shared VM the wall-clock rate alone says little.
struct CpuClock {
    process_s: f64,
    steal_s: f64,
    total_s: f64,
}

impl CpuClock {
    fn now() -> CpuClock {
        let process_s = std::fs::read_to_string("/proc/self/stat")
            .ok()
            .and_then(|t| {
                // utime and stime: fields 14 and 15, counted after the parenthesised name.
                let rest = t.rsplit_once(')')?.1;
                let f: Vec<f64> = rest.split_whitespace().skip(11).take(2).map(|x| x.parse().unwrap_or(0.0)).collect();
                Some(f.iter().sum::<f64>() / TICKS)
            })
            .unwrap_or(0.0);
        let cpu: Vec<f64> = std::fs::read_to_string("/proc/stat")
            .ok()
            .and_then(|t| {
                t.lines().next().map(|l| l.split_whitespace().skip(1).map(|x| x.parse().unwrap_or(0.0)).collect())
            })
            .unwrap_or_default();
        CpuClock {
            process_s,
            steal_s: cpu.get(7).copied().unwrap_or(0.0) / TICKS,
            total_s: cpu.iter().sum::<f64>() / TICKS,
        }
    }

    fn since(&self, before: &CpuClock) -> CpuClock {
        CpuClock {
            process_s: self.process_s - before.process_s,
            steal_s: self.steal_s - before.steal_s,
            total_s: self.total_s - before.total_s,
        }
    }

    fn steal_fraction(&self) -> f64 {
        self.steal_s / self.total_s.max(1e-9)
    }
}

/// Linux's USER_HZ, the unit of /proc/stat and /proc/self/stat.
const TICKS: f64 = 100.0;

fn bench_prepare(frames: usize) -> Result<String> {
    use crate::prep::{frame, grid, neighbors, pyramid, resize};
    let dir = synth_scene(frames)?;
    let work = dir.join("work");
    let split = dir.join("split.txt");
    crate::io::write_bytes_atomic(&split, b"TRAIN, scene0000_00\n")?;
    let opts = crate::prep::run::PrepareOptions {
        pairs: crate::pairs::PairsOptions { split_file: Some(split), ..Default::default() },
        splits: vec![crate::pairs::Split::Train],
        ..Default::default()
    };
    crate::pairs::run(&dir, &work, &opts.pairs)?;
    crate::alloc::retain_freed_memory();
    let (t, before) = (Instant::now(), CpuClock::now());
    let s = crate::prep::run::run(&dir, &work, &opts)?;
    let whole = s.frames_written as f64 / t.elapsed().as_secs_f64();
    let used = CpuClock::now().since(&before);
    // One frame's steps on one thread.
    let recs = ingest::table::read_frames(&work.join(ingest::FRAMES_FILE))?;
    let cfg = frame::PrepConfig::for_dataset(recs[0].dataset);
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().expect("pool");
    let steps = pool.install(|| -> Result<Vec<(&str, f64)>> {
        let mut out = Vec::new();
        // The fastest of 5: this VM's neighbours make single runs vary 2-3x.
        let mut time = |name, f: &mut dyn FnMut()| {
            let best = (0..5)
                .map(|_| {
                    let t = Instant::now();
                    f();
                    t.elapsed().as_secs_f64() * 1e3
                })
                .fold(f64::INFINITY, f64::min);
            out.push((name, best));
        };
        let mut loaded = None;
        time("decode colour + depth", &mut || loaded = Some(load::load_frame(&recs[0])));
        let loaded = loaded.expect("ran")?;
        let mut depth = None;
        time("depth completion 640x480", &mut || depth = Some(frame::completed_depth(&loaded, &cfg)));
        let mut d128 = None;
        time("resize rgb + depth", &mut || {
            std::hint::black_box(resize::resize_rgb(&loaded.rgb, 128));
            d128 = Some(resize::crop_resize_depth(depth.as_ref().expect("ran"), 128));
        });
        let d128 = d128.expect("ran");
        let k = resize::adjust_intrinsics(&recs[0].depth_k, 640, 480, 128);
        let mut img = Vec::new();
        time("pyramid", &mut || img = pyramid::point_pyramid(&d128, &k, 3));
        let mut pts = Vec::new();
        time("grid subsampling", &mut || {
            pts = vec![pyramid::filter_holes(&img[0])];
            for dl in cfg.grid_dl {
                let n = grid::grid_subsample(pts.last().expect("level"), dl);
                pts.push(n);
            }
        });
        let r = cfg.radii;
        time("conv tables (3 levels)", &mut || {
            for l in 0..3 {
                std::hint::black_box(neighbors::radius_table(&pts[l], &pts[l], r[l], cfg.limits[l]));
            }
        });
        time("pool tables (2 levels)", &mut || {
            for l in 0..2 {
                std::hint::black_box(neighbors::radius_table(&pts[l], &pts[l + 1], r[l], cfg.limits[l]));
            }
        });
        time("up tables (2 levels)", &mut || {
            for l in 0..2 {
                std::hint::black_box(neighbors::knn_within(&pts[l + 1], &pts[l], 2.0 * r[l], 1));
            }
        });
        time("p2i tables (3 scales)", &mut || {
            for l in 0..3 {
                std::hint::black_box(neighbors::knn_within(&pts[l], &img[l], r[l], 1));
            }
        });
        time("i2p tables (3 scales, k 32)", &mut || {
            for l in 0..3 {
                std::hint::black_box(neighbors::knn_within(&img[l], &pts[l], r[l], cfg.k_v2g));
            }
        });
        time("level-0 conv + p2i + i2p, one search", &mut || {
            std::hint::black_box(neighbors::pixel_level_tables(&img[0], &pts[0], r[0], cfg.limits[0], cfg.k_v2g));
        });
        let mut prepared = None;
        time("prepare_frame (all steps, no I/O)", &mut || {
            prepared = Some(frame::prepare_frame(&recs[0], &loaded, &cfg));
        });
        let group = vec![prepared.expect("ran"); 8];
        let file = dir.join("encode.parquet");
        let mut encode = None;
        time("Arrow + Parquet encoding (group of 8)", &mut || {
            encode =
                Some(crate::prep::shard::to_batch(&group).and_then(|b| crate::io::parquet::write_table(&file, &b, 8)));
        });
        encode.expect("ran")?;
        if let Some(last) = out.last_mut() {
            last.1 /= 8.0;
        }
        Ok(out)
    })?;
    std::fs::remove_dir_all(&dir).ok();
    let n = s.frames_written as f64;
    let mut text = format!(
        "bench prepare: {} frames 640x480 -> shards, {} threads: {:.1} frames/s (train limits {:?})\n  \
         process CPU {:.1} ms/frame; the VM lost {:.0} % of its CPU time to steal meanwhile\n  \
         one frame, one thread, fastest of 5 (encoding per frame):",
        s.frames_written,
        rayon::current_num_threads(),
        whole,
        s.settings.get("train/3dmatch").map(|c| c.limits),
        used.process_s * 1e3 / n.max(1.0),
        used.steal_fraction() * 100.0,
    );
    for (name, ms) in steps {
        text.push_str(&format!("\n    {name:<36} {ms:8.2} ms"));
    }
    Ok(text)
}

/// Heap of prepare's streamed passes over a ScanNet-sized frame table and manifest
/// (metadata only: `--shard 1/1000000` prepares one scene, whose files do not exist, so
/// its frames become rejects). The tables are written first and freed before measuring.
fn bench_prepare_memory(frames: usize) -> Result<String> {
    use crate::ingest::{Dataset, FrameRecord, FrameSource};
    const PER_SCENE: usize = 1700;
    let dir = std::env::temp_dir().join(format!("mbf-bench-memory-{}", std::process::id()));
    let work = dir.join("work");
    let k = crate::geom::Intrinsics { fx: 577.6, fy: 578.7, cx: 318.9, cy: 242.7 };
    {
        let recs: Vec<FrameRecord> = (0..frames)
            .map(|i| {
                let scene = format!("scene{:04}_00", i / PER_SCENE);
                let at = |kind: &str, ext: &str| {
                    format!("/data/scannet/scans/{scene}/{kind}/{}.{ext}", i % PER_SCENE).into()
                };
                FrameRecord {
                    dataset: Dataset::ScanNet,
                    sequence: scene.clone(),
                    frame_id: (i % PER_SCENE) as i64,
                    source: FrameSource::Files {
                        color: at("color", "jpg"),
                        depth: at("depth", "png"),
                        pose: at("pose", "txt"),
                    },
                    scene,
                    color_k: k,
                    depth_k: k,
                    color_size: (1296, 968),
                    depth_size: (640, 480),
                    depth_scale: 1000.0,
                    pose: crate::geom::Pose::identity(),
                }
            })
            .collect();
        ingest::table::write_frames(&work.join(ingest::FRAMES_FILE), &recs)?;
        let rows: Vec<usize> = (0..frames).collect();
        let pairs = crate::pairs::build_pairs(&recs, &rows, crate::pairs::Split::Train);
        // Every frame used, as training pairs are; under `test`, whose limits need no
        // calibration from (here missing) image files.
        crate::pairs::table::write_manifest(&crate::pairs::manifest_path(&work, "test"), &pairs)?;
    }
    let opts = crate::prep::run::PrepareOptions {
        splits: vec![crate::pairs::Split::Test],
        shard: (0, 1_000_000),
        ..Default::default()
    };
    let base = crate::alloc::live();
    crate::alloc::reset_peak();
    let t = Instant::now();
    let s = crate::prep::run::run_on_manifests(&dir, &work, &opts, t)?;
    let peak = crate::alloc::peak().saturating_sub(base);
    std::fs::remove_dir_all(&dir).ok();
    Ok(format!(
        "bench prepare-memory: {frames} frames in {} scenes, {} files planned: heap peak {:.0} MB above the \
         setup ({:.0} bytes per frame), {:.1} s (one scene prepared, {} rejects)",
        frames.div_ceil(PER_SCENE),
        s.files_total,
        peak as f64 / 1e6,
        peak as f64 / frames.max(1) as f64,
        t.elapsed().as_secs_f64(),
        s.rejects
    ))
}

fn bench_ingest(frames: usize) -> Result<String> {
    let dir = synth_scene(frames)?;
    let scenes = ingest::layout::discover(&dir, ingest::DatasetChoice::Auto)?;
    let t = Instant::now();
    let (recs, rejects) = load::validate_all(&scenes);
    let validate_s = t.elapsed().as_secs_f64();
    let comp = crate::depth::CompletionConfig::default();
    let t = Instant::now();
    recs.par_iter().try_for_each(|r| {
        let f = load::load_frame(r)?;
        std::hint::black_box(crate::depth::complete_depth(&f.depth, &comp));
        Ok::<_, crate::error::Error>(())
    })?;
    let full_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let one = load::load_frame(&recs[0])?;
    let n1 = 20;
    for _ in 0..n1 {
        std::hint::black_box(crate::depth::complete_depth(&one.depth, &comp));
    }
    let comp_ms = t.elapsed().as_secs_f64() * 1e3 / n1 as f64;
    std::fs::remove_dir_all(&dir).ok();
    let n = recs.len() as f64;
    Ok(format!(
        "bench ingest: {} frames 640x480 ({} rejects), {} threads\n  validate (decode colour+depth, parse pose): {:.1} frames/s\n  load + depth completion:                   {:.1} frames/s\n  depth completion alone, one thread:        {:.2} ms/frame",
        recs.len(),
        rejects.len(),
        rayon::current_num_threads(),
        n / validate_s,
        n / full_s,
        comp_ms
    ))
}

//! The three on-disk layouts and their text / image encodings.

use std::io::Write;
use std::path::Path;

use nalgebra::Matrix4;
use rayon::prelude::*;

use super::{Rig, SceneJob};
use crate::error::{Error, Result};
use crate::geom::{Intrinsics, Pose};
use crate::image::DepthMap;

/// `.sens` frames encoded in parallel per batch, then appended in order; a batch bounds
/// the memory held for a long sequence.
const SENS_BATCH: usize = 16;
/// Frame spacing in the `.sens` timestamps (microseconds at 30 Hz).
const FRAME_MICROS: u64 = 33_333;
const JPEG_QUALITY: u8 = 90;

pub fn file(path: &Path, bytes: &[u8]) -> Result<()> {
    std::fs::write(path, bytes).map_err(|e| Error::io(path, e))
}

pub fn mkdir(path: &Path) -> Result<()> {
    std::fs::create_dir_all(path).map_err(|e| Error::io(path, e))
}

/// C's `%15.8e` (two-digit signed exponent, right-aligned in 15 columns).
pub fn sci(x: f64) -> String {
    let s = format!("{x:.8e}");
    let (mantissa, exp) = s.split_once('e').expect("Rust's {:e} always has an exponent");
    let exp: i32 = exp.parse().expect("integer exponent");
    let sign = if exp < 0 { '-' } else { '+' };
    format!("{:>15}", format!("{mantissa}e{sign}{:02}", exp.abs()))
}

/// 3DMatch text matrices: every number as `%15.8e` followed by a tab, one row per line.
pub fn sci_rows<const C: usize>(rows: &[[f64; C]]) -> String {
    rows.iter().map(|r| r.iter().map(|&x| sci(x) + "\t").collect::<String>() + "\n").collect()
}

/// SensReader text matrices: `%f`, single spaces, one row per line (`-inf` literally).
pub fn fixed_rows(m: &Matrix4<f64>) -> String {
    (0..4).map(|r| (0..4).map(|c| format!("{:.6}", m[(r, c)])).collect::<Vec<_>>().join(" ") + "\n").collect()
}

fn rows4(m: &Matrix4<f64>) -> [[f64; 4]; 4] {
    std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)]))
}

/// K embedded in a 4x4 identity, as ScanNet stores intrinsics.
pub fn k4(k: &Intrinsics) -> Matrix4<f64> {
    let mut m = Matrix4::identity();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(&k.matrix());
    m
}

/// Metres to the u16 millimetres depth PNGs and `.sens` store (0 stays missing).
pub fn depth_mm(depth: &DepthMap) -> Vec<u16> {
    // Rounds (depth is non-negative); `as` saturates at 65535.
    depth.data.iter().map(|&z| (z as f64 * 1000.0 + 0.5) as u16).collect()
}

fn png(
    path: &Path,
    data: &[u8],
    (w, h): (usize, usize),
    color: png::ColorType,
    depth: png::BitDepth,
) -> Result<Vec<u8>> {
    let fail = |e: png::EncodingError| Error::format(path, format!("png encoding: {e}"));
    let mut buf = Vec::new();
    let mut enc = png::Encoder::new(&mut buf, w as u32, h as u32);
    enc.set_color(color);
    enc.set_depth(depth);
    enc.set_compression(png::Compression::Fast);
    let mut writer = enc.write_header().map_err(fail)?;
    writer.write_image_data(data).map_err(fail)?;
    writer.finish().map_err(fail)?;
    Ok(buf)
}

/// 16-bit grayscale PNG (big-endian samples, as PNG requires).
pub fn png_gray16(path: &Path, mm: &[u16], size: (usize, usize)) -> Result<Vec<u8>> {
    let bytes: Vec<u8> = mm.iter().flat_map(|v| v.to_be_bytes()).collect();
    png(path, &bytes, size, png::ColorType::Grayscale, png::BitDepth::Sixteen)
}

pub fn png_rgb8(path: &Path, rgb: &[u8], size: (usize, usize)) -> Result<Vec<u8>> {
    png(path, rgb, size, png::ColorType::Rgb, png::BitDepth::Eight)
}

pub fn jpeg(path: &Path, rgb: &[u8], (w, h): (usize, usize)) -> Result<Vec<u8>> {
    let mut buf = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut buf, JPEG_QUALITY)
        .encode(rgb, w as u32, h as u32, image::ExtendedColorType::Rgb8)
        .map_err(|e| Error::format(path, format!("jpeg encoding: {e}")))?;
    Ok(buf)
}

/// zlib stream of little-endian u16 samples (`.sens` depth compression 1).
pub fn zlib_u16(path: &Path, mm: &[u16]) -> Result<Vec<u8>> {
    let bytes: Vec<u8> = mm.iter().flat_map(|v| v.to_le_bytes()).collect();
    let mut z = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::fast());
    z.write_all(&bytes).and_then(|_| z.finish()).map_err(|e| Error::io(path, e))
}

/// The recorded pose, or the all -inf matrix ScanNet stores where tracking was lost.
fn recorded_or_lost(job: &SceneJob, i: usize) -> Pose {
    job.recorded_pose(i).copied().unwrap_or_else(|| Pose::from_element(f64::NEG_INFINITY))
}

/// `<dir>/camera-intrinsics.txt` and `<dir>/seq-01/frame-NNNNNN.{color.png,depth.png,pose.txt}`.
pub fn three_d_match(job: &SceneJob, dir: &Path) -> Result<()> {
    let seq = dir.join("seq-01");
    mkdir(&seq)?;
    let cam = job.rig.depth;
    let k = cam.k.matrix();
    let k_rows: [[f64; 3]; 3] = std::array::from_fn(|r| std::array::from_fn(|c| k[(r, c)]));
    file(&dir.join("camera-intrinsics.txt"), sci_rows(&k_rows).as_bytes())?;
    (0..job.poses.len()).into_par_iter().try_for_each(|i| {
        let frame = job.frame(i);
        let stem = seq.join(format!("frame-{i:06}"));
        let color = stem.with_extension("color.png");
        file(&color, &png_rgb8(&color, &frame.rgb, (cam.width, cam.height))?)?;
        let depth = stem.with_extension("depth.png");
        file(&depth, &png_gray16(&depth, &frame.depth_mm, (cam.width, cam.height))?)?;
        file(&stem.with_extension("pose.txt"), sci_rows(&rows4(&job.poses[i])).as_bytes())
    })
}

/// The SensReader export: `color/i.jpg`, `depth/i.png`, `pose/i.txt`, `intrinsic/*.txt`.
pub fn scannet(job: &SceneJob, dir: &Path) -> Result<()> {
    for sub in ["color", "depth", "pose", "intrinsic"] {
        mkdir(&dir.join(sub))?;
    }
    let Rig { depth: dcam, color: ccam } = job.rig;
    let intrinsic = dir.join("intrinsic");
    for (name, m) in [
        ("intrinsic_color", k4(&ccam.k)),
        ("extrinsic_color", Matrix4::identity()),
        ("intrinsic_depth", k4(&dcam.k)),
        ("extrinsic_depth", Matrix4::identity()),
    ] {
        file(&intrinsic.join(format!("{name}.txt")), fixed_rows(&m).as_bytes())?;
    }
    (0..job.poses.len()).into_par_iter().try_for_each(|i| {
        let frame = job.frame(i);
        let color = dir.join(format!("color/{i}.jpg"));
        file(&color, &jpeg(&color, &frame.rgb, (ccam.width, ccam.height))?)?;
        let depth = dir.join(format!("depth/{i}.png"));
        file(&depth, &png_gray16(&depth, &frame.depth_mm, (dcam.width, dcam.height))?)?;
        file(&dir.join(format!("pose/{i}.txt")), fixed_rows(&recorded_or_lost(job, i)).as_bytes())
    })
}

fn push_matrix_f32(buf: &mut Vec<u8>, m: &Matrix4<f64>) {
    for r in 0..4 {
        for c in 0..4 {
            buf.extend_from_slice(&(m[(r, c)] as f32).to_le_bytes());
        }
    }
}

/// A raw ScanNet stream (version 4, JPEG colour, zlib depth, millimetres) written a
/// record at a time.
pub struct SensWriter {
    path: std::path::PathBuf,
    out: std::io::BufWriter<std::fs::File>,
    /// Records the header announced, and records written.
    frames: usize,
    written: usize,
}

impl SensWriter {
    /// Creates `path` with the header for `frames` records from `rig`.
    pub fn create(path: &Path, rig: &Rig, frames: usize) -> Result<Self> {
        let Rig { depth: dcam, color: ccam } = *rig;
        let mut head = Vec::new();
        head.extend_from_slice(&4u32.to_le_bytes());
        let sensor = b"mbf-pipe synthetic";
        head.extend_from_slice(&(sensor.len() as u64).to_le_bytes());
        head.extend_from_slice(sensor);
        for m in [k4(&ccam.k), Matrix4::identity(), k4(&dcam.k), Matrix4::identity()] {
            push_matrix_f32(&mut head, &m);
        }
        head.extend_from_slice(&2i32.to_le_bytes()); // colour: JPEG
        head.extend_from_slice(&1i32.to_le_bytes()); // depth: zlib u16
        for v in [ccam.width, ccam.height, dcam.width, dcam.height] {
            head.extend_from_slice(&(v as u32).to_le_bytes());
        }
        head.extend_from_slice(&1000f32.to_le_bytes()); // depth shift: millimetres
        head.extend_from_slice(&(frames as u64).to_le_bytes());
        let f = std::fs::File::create(path).map_err(|e| Error::io(path, e))?;
        let mut out = std::io::BufWriter::new(f);
        out.write_all(&head).map_err(|e| Error::io(path, e))?;
        Ok(SensWriter { path: path.to_owned(), out, frames, written: 0 })
    }

    /// One frame record: its camera-to-world pose, frame number (for the timestamps) and
    /// the encoded colour (JPEG) and depth ([`zlib_u16`]).
    pub fn record(&mut self, pose: &Pose, index: usize, color: &[u8], depth: &[u8]) -> Result<()> {
        let mut rec = Vec::with_capacity(64 + 32);
        push_matrix_f32(&mut rec, pose);
        let stamp = index as u64 * FRAME_MICROS;
        for v in [stamp, stamp, color.len() as u64, depth.len() as u64] {
            rec.extend_from_slice(&v.to_le_bytes());
        }
        for part in [&rec[..], color, depth] {
            self.out.write_all(part).map_err(|e| Error::io(&self.path, e))?;
        }
        self.written += 1;
        Ok(())
    }

    pub fn finish(mut self) -> Result<()> {
        if self.written != self.frames {
            let why = format!("{} frame records written, the header says {}", self.written, self.frames);
            return Err(Error::format(&self.path, why));
        }
        self.out.flush().map_err(|e| Error::io(&self.path, e))
    }
}

/// `<dir>/<name>.sens`: the scene's frames as a raw ScanNet stream.
pub fn sens(job: &SceneJob, dir: &Path, name: &str) -> Result<()> {
    mkdir(dir)?;
    let path = dir.join(format!("{name}.sens"));
    let ccam = job.rig.color;
    let mut out = SensWriter::create(&path, &job.rig, job.poses.len())?;
    let indices: Vec<usize> = (0..job.poses.len()).collect();
    for batch in indices.chunks(SENS_BATCH) {
        let encoded: Vec<(Vec<u8>, Vec<u8>)> = batch
            .par_iter()
            .map(|&i| {
                let frame = job.frame(i);
                Ok((jpeg(&path, &frame.rgb, (ccam.width, ccam.height))?, zlib_u16(&path, &frame.depth_mm)?))
            })
            .collect::<Result<_>>()?;
        for (&i, (color, depth)) in batch.iter().zip(&encoded) {
            out.record(&recorded_or_lost(job, i), i, color, depth)?;
        }
    }
    out.finish()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn c_style_number_formats() {
        assert_eq!(sci(570.342205), " 5.70342205e+02");
        assert_eq!(sci(0.0), " 0.00000000e+00");
        assert_eq!(sci(-0.00360316999), "-3.60316999e-03");
        assert_eq!(sci(1.0), " 1.00000000e+00");
        assert_eq!(sci_rows(&[[1.0, -2.5]]), " 1.00000000e+00\t-2.50000000e+00\t\n");
        let lost = fixed_rows(&Matrix4::from_element(f64::NEG_INFINITY));
        assert_eq!(lost, "-inf -inf -inf -inf\n".repeat(4));
        let k = k4(&Intrinsics { fx: 577.6, fy: 577.6, cx: 319.5, cy: 239.5 });
        assert_eq!(
            fixed_rows(&k),
            "577.600000 0.000000 319.500000 0.000000\n0.000000 577.600000 239.500000 0.000000\n\
             0.000000 0.000000 1.000000 0.000000\n0.000000 0.000000 0.000000 1.000000\n"
        );
    }

    #[test]
    fn depth_png_round_trips() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("d.png");
        let mm: Vec<u16> = (0..12u16).map(|v| v * 5000).collect();
        file(&path, &png_gray16(&path, &mm, (4, 3)).unwrap()).unwrap();
        let img = image::open(&path).unwrap();
        assert_eq!(img.color(), image::ColorType::L16);
        assert_eq!(img.into_luma16().into_raw(), mm);
        let depth = DepthMap { width: 3, height: 1, data: vec![0.0, 1.234, 6.5] };
        assert_eq!(depth_mm(&depth), vec![0, 1234, 6500]);
    }
}

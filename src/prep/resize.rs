//! Network-input geometry (reference 2.1-2.3): colour resize + centre crop with torchvision /
//! Pillow semantics, depth centre crop + PyTorch nearest resize, and the matching intrinsics.

use crate::geom::Intrinsics;
use crate::image::DepthMap;
use image::RgbImage;

/// Python's `round` (ties to even) of `n / 2`.
fn half_round_even(n: u32) -> u32 {
    (n as f64 / 2.0).round_ties_even() as u32
}

/// Pillow's fixed-point precision for 8-bit resampling.
const PRECISION_BITS: u32 = 32 - 8 - 2;

/// Per output sample along one axis: first input index and fixed-point tap weights.
/// Pillow's `precompute_coeffs` + `normalize_coeffs_8bpc` for the BILINEAR (triangle) filter,
/// whose support widens with the downscale factor (antialiasing).
fn coeffs(in_size: u32, out_size: u32) -> Vec<(usize, Vec<i32>)> {
    let scale = in_size as f64 / out_size as f64;
    let filterscale = scale.max(1.0);
    let support = filterscale; // triangle support 1.0, scaled
    let ss = 1.0 / filterscale;
    let triangle = |x: f64| (1.0 - x.abs()).max(0.0);
    (0..out_size)
        .map(|xx| {
            let center = (xx as f64 + 0.5) * scale;
            // C's (int) truncates towards zero like `as`; a negative start clamps to 0 anyway.
            let xmin = ((center - support + 0.5) as i64).max(0) as usize;
            let xmax = ((center + support + 0.5) as i64).min(in_size as i64) as usize;
            let w: Vec<f64> = (xmin..xmax).map(|x| triangle((x as f64 - center + 0.5) * ss)).collect();
            let total: f64 = w.iter().sum();
            let fixed = w
                .iter()
                .map(|&k| {
                    let k = if total != 0.0 { k / total } else { k };
                    let v = k * (1 << PRECISION_BITS) as f64;
                    (if v < 0.0 { v - 0.5 } else { v + 0.5 }) as i32
                })
                .collect();
            (xmin, fixed)
        })
        .collect()
}

fn clip8(acc: i32) -> u8 {
    (acc >> PRECISION_BITS).clamp(0, 255) as u8
}

/// One Pillow 8-bit pass along x (`horizontal`) or y, to `taps.len()` samples on that axis.
fn resample_axis(src: &RgbImage, taps: &[(usize, Vec<i32>)], horizontal: bool) -> RgbImage {
    let (w, h) = (src.width() as usize, src.height() as usize);
    let n = taps.len();
    let (ow, oh) = if horizontal { (n, h) } else { (w, n) };
    // Bytes between consecutive samples along the axis.
    let step = if horizontal { 3 } else { 3 * w };
    let raw = src.as_raw();
    let mut out = vec![0u8; 3 * ow * oh];
    for (i, px) in out.chunks_exact_mut(3).enumerate() {
        let (x, y) = (i % ow, i / ow);
        let (start, k) = &taps[if horizontal { x } else { y }];
        let first = if horizontal { 3 * (y * w + start) } else { 3 * (start * w + x) };
        let mut acc = [1i32 << (PRECISION_BITS - 1); 3];
        for (t, &kw) in k.iter().enumerate() {
            let p = &raw[first + t * step..][..3];
            for (a, &v) in acc.iter_mut().zip(p) {
                *a += v as i32 * kw;
            }
        }
        px.copy_from_slice(&acc.map(clip8));
    }
    RgbImage::from_raw(ow as u32, oh as u32, out).expect("buffer matches the size")
}

/// Pillow `Image.resize((w, h), BILINEAR)` on RGB: horizontal pass, then vertical, each
/// rounding to 8 bits; an axis whose size is unchanged is skipped, as Pillow does.
fn pil_resize(src: &RgbImage, out_w: u32, out_h: u32) -> RgbImage {
    let (w, h) = src.dimensions();
    let horizontal = (out_w != w).then(|| resample_axis(src, &coeffs(w, out_w), true));
    let cur = horizontal.as_ref().unwrap_or(src);
    if out_h != h {
        resample_axis(cur, &coeffs(h, out_h), false)
    } else {
        cur.clone()
    }
}

/// torchvision `Resize(size)` (shorter side to `size`, longer side truncated) with PIL
/// bilinear, then `CenterCrop(size)`.
pub fn resize_rgb(rgb: &RgbImage, size: u32) -> RgbImage {
    let (w, h) = rgb.dimensions();
    let long = |l: u32, s: u32| (l as u64 * size as u64 / s as u64) as u32;
    let (rw, rh) = if w <= h { (size, long(h, w)) } else { (long(w, h), size) };
    // torchvision returns the image untouched when the short side already fits.
    let resized = if w.min(h) == size { rgb.clone() } else { pil_resize(rgb, rw, rh) };
    let (left, top) = (half_round_even(rw - size), half_round_even(rh - size));
    image::imageops::crop_imm(&resized, left, top, size, size).to_image()
}

/// Centre square crop (columns `[round((W-H)/2), +H)`, or rows when portrait), then
/// `F.interpolate(mode='nearest')` to `size`x`size`: source index `floor(dst * in/out)`, in
/// float32 as PyTorch computes it.
pub fn crop_resize_depth(depth: &DepthMap, size: usize) -> DepthMap {
    let (w, h) = (depth.width, depth.height);
    let side = w.min(h);
    let (x0, y0) = if w >= h {
        (half_round_even((w - h) as u32) as usize, 0)
    } else {
        (0, half_round_even((h - w) as u32) as usize)
    };
    let scale = side as f32 / size as f32;
    let src_index = |i: usize| ((i as f32 * scale).floor() as usize).min(side - 1);
    let mut data = Vec::with_capacity(size * size);
    for y in 0..size {
        let row = &depth.data[(y0 + src_index(y)) * w + x0..];
        data.extend((0..size).map(|x| row[src_index(x)]));
    }
    DepthMap { width: size, height: size, data }
}

/// The intrinsics of the cropped, resized colour image: `cx -= (W - H) / 2`, then the first
/// two rows of K scaled by `size / H` (reference 2.3; always the colour image's size).
pub fn adjust_intrinsics(k: &Intrinsics, rgb_w: u32, rgb_h: u32, size: u32) -> Intrinsics {
    let shifted = Intrinsics { cx: k.cx - (rgb_w as f64 - rgb_h as f64) / 2.0, ..*k };
    shifted.scaled(size as f64 / rgb_h as f64)
}

/// `ToTensor` + `Normalize(0.5, 0.5)`: CHW floats in [-1, 1], computed in float32.
pub fn normalize_rgb(rgb: &RgbImage) -> Vec<f32> {
    let n = (rgb.width() * rgb.height()) as usize;
    let mut out = vec![0.0; 3 * n];
    for (i, p) in rgb.pixels().enumerate() {
        for c in 0..3 {
            out[c * n + i] = (p[c] as f32 / 255.0 - 0.5) / 0.5;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn constant_image_stays_constant() {
        for (w, h) in [(640, 480), (1296, 968), (100, 300)] {
            let img = RgbImage::from_pixel(w, h, image::Rgb([17, 200, 255]));
            let out = resize_rgb(&img, 128);
            assert_eq!(out.dimensions(), (128, 128));
            assert!(out.pixels().all(|p| p.0 == [17, 200, 255]), "{w}x{h}");
        }
    }

    #[test]
    fn crop_offsets_follow_python_rounding() {
        // 640x480 -> 170x128, left 21; 1296x968 -> 171x128, left round(21.5) = 22.
        for (w, h, left) in [(640u32, 480u32, 21u32), (1296, 968, 22)] {
            let rw = (w as u64 * 128 / h as u64) as u32;
            assert_eq!(half_round_even(rw - 128), left);
        }
        assert_eq!(half_round_even(5), 2); // round(2.5) = 2
        assert_eq!(half_round_even(7), 4); // round(3.5) = 4
    }

    #[test]
    fn crop_takes_the_expected_columns() {
        // Left-to-right ramp: the crop window's columns appear in order.
        let img = RgbImage::from_fn(171, 128, |x, _| image::Rgb([x as u8, 0, 0]));
        let out = resize_rgb(&img, 128);
        assert_eq!(out.get_pixel(0, 0)[0], 22);
        assert_eq!(out.get_pixel(127, 5)[0], 149);
    }

    #[test]
    fn pillow_weights_for_a_known_downscale() {
        // 4 -> 2: scale 2, support 2: output 0 centred at 1.0 uses inputs 0..3 with
        // triangle weights 0.75, 0.75, 0.25 (normalised by 1.75).
        let c = coeffs(4, 2);
        assert_eq!(c[0].0, 0);
        let one = (1 << PRECISION_BITS) as f64;
        let expect: Vec<i32> = [0.75, 0.75, 0.25].iter().map(|w| (w / 1.75 * one + 0.5) as i32).collect();
        assert_eq!(c[0].1, expect);
        assert_eq!(c[1].0, 1);
    }

    #[test]
    fn nearest_index_rule() {
        // 640x480 -> columns 80..560, then index floor(i * 3.75).
        let d = DepthMap { width: 640, height: 480, data: (0..640 * 480).map(|i| i as f32).collect() };
        let out = crop_resize_depth(&d, 128);
        assert_eq!((out.width, out.height), (128, 128));
        for (y, x) in [(0, 0), (1, 1), (3, 7), (127, 127)] {
            let (sy, sx) = ((y as f32 * 3.75) as usize, (x as f32 * 3.75) as usize);
            assert_eq!(out.at(x, y), d.at(80 + sx, sy), "({x},{y})");
        }
        assert_eq!(out.at(127, 127), d.at(80 + 476, 476));
        assert_eq!(out.at(1, 0), d.at(83, 0));
    }

    #[test]
    fn intrinsics_for_3dmatch_and_scannet() {
        let k = Intrinsics { fx: 585.0, fy: 585.0, cx: 320.0, cy: 240.0 };
        let a = adjust_intrinsics(&k, 640, 480, 128);
        let s = 128.0 / 480.0;
        assert_eq!(a, Intrinsics { fx: 585.0 * s, fy: 585.0 * s, cx: 240.0 * s, cy: 240.0 * s });
        let k = Intrinsics { fx: 1170.0, fy: 1170.0, cx: 647.5, cy: 483.5 };
        let a = adjust_intrinsics(&k, 1296, 968, 128);
        let s = 128.0 / 968.0;
        assert_eq!(a, Intrinsics { fx: 1170.0 * s, fy: 1170.0 * s, cx: 483.5 * s, cy: 483.5 * s });
    }

    #[test]
    fn normalisation_maps_to_minus_one_one() {
        let img =
            RgbImage::from_fn(2, 1, |x, _| if x == 0 { image::Rgb([0, 255, 51]) } else { image::Rgb([255, 0, 102]) });
        let v = normalize_rgb(&img);
        assert_eq!(v[..2], [-1.0, 1.0]); // channel 0 of both pixels
        assert_eq!(v[2..4], [1.0, -1.0]);
        assert!((v[4] - (51.0 / 255.0 - 0.5) / 0.5).abs() < 1e-7);
    }
}

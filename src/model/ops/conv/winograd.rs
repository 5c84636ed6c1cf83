//! Winograd F(2x2, 3x3) for the stride-1, pad-1 3x3 convolutions (38.8 GFLOP of a 128x128
//! pair's two views, nearly all of the visual branch): each 2x2 output tile is A^T [(G g G^T) ⊙ (B^T d B)] A of
//! its 4x4 input patch d (Lavin & Gray 2016), so the gemms do 16 products per tile where
//! im2col does 36, 2.25x fewer. The backward pass is the exact adjoint of these linear maps,
//! with its own gemms in the transformed domain:
//! dM = A dY A^T, dV = U^T dM, dX = scatter of B dV B^T, dU = dM V^T, dW = G^T dU G.
//! Tensors in the transformed domain are [16][channels][tiles] (tiles row-major), worked in
//! chunks of tile rows so that a chunk stays in cache between its transforms and gemms.

use super::{gemm_into, BwdIo, Geom, Mat, Need, Real};
use gemm::Parallelism;
use rayon::prelude::*;

/// A chunk's transformed input and output together hold at most this many elements (2^18,
/// 2^19 and 2^22 were slower in `bench features`), unless that is fewer than `MIN_TILES`
/// tiles (the gemms' column count; an image or its last chunk may have fewer still).
const CHUNK_ELEMS: usize = 1 << 20;
const MIN_TILES: usize = 128;

/// The 2x2 output tiles of one image and how they are chunked.
#[derive(Clone, Copy, Debug)]
pub(super) struct Tiles {
    ci: usize,
    co: usize,
    h: usize,
    w: usize,
    /// Tile rows and columns: ceil(h / 2), ceil(w / 2).
    th: usize,
    tw: usize,
    /// Tile rows per chunk.
    rows: usize,
}

impl Tiles {
    pub(super) fn new(g: &Geom) -> Tiles {
        let (th, tw) = (g.h.div_ceil(2), g.w.div_ceil(2));
        let per_row = 16 * (g.ci + g.co) * tw;
        let rows = (CHUNK_ELEMS / per_row).max(MIN_TILES.div_ceil(tw)).clamp(1, th);
        Tiles { ci: g.ci, co: g.co, h: g.h, w: g.w, th, tw, rows }
    }

    fn chunks(&self) -> impl Iterator<Item = Chunk> {
        let (rows, th, tw) = (self.rows, self.th, self.tw);
        (0..th).step_by(rows).map(move |i0| {
            let i1 = (i0 + rows).min(th);
            Chunk { i0, i1, tw, tiles: (i1 - i0) * tw }
        })
    }

    fn chunk_tiles(&self) -> usize {
        self.rows * self.tw
    }

    /// Elements of one deinterleaved padded plane: 2 th + 2 rows of even and odd columns.
    fn pad_plane(&self) -> usize {
        (2 * self.th + 2) * 2 * (self.tw + 1)
    }
}

/// Tile rows i0..i1 of an image: `tiles` tiles, row-major.
#[derive(Clone, Copy)]
struct Chunk {
    i0: usize,
    i1: usize,
    tw: usize,
    tiles: usize,
}

impl Chunk {
    /// Where channel k's tile row i starts in a transformed plane [channels][tiles].
    fn at(&self, k: usize, i: usize) -> usize {
        k * self.tiles + (i - self.i0) * self.tw
    }
}

/// G g: the weight transform.
#[inline(always)]
fn gt<T: Real>([g0, g1, g2]: [T; 3]) -> [T; 4] {
    let half = T::from(0.5).unwrap();
    [g0, (g0 + g1 + g2) * half, (g0 - g1 + g2) * half, g2]
}

/// G^T u: its adjoint.
#[inline(always)]
fn gt_adj<T: Real>([u0, u1, u2, u3]: [T; 4]) -> [T; 3] {
    let half = T::from(0.5).unwrap();
    [u0 + (u1 + u2) * half, (u1 - u2) * half, (u1 + u2) * half + u3]
}

/// U[ξ][co][ci] = (G g G^T)[ξ] of every 3x3 kernel g = w[co][ci].
fn weights<T: Real>(w: &[T], co: usize, ci: usize) -> Vec<T> {
    let n = co * ci;
    let mut u = vec![T::zero(); 16 * n];
    for (k, g) in w.chunks_exact(9).enumerate() {
        let rows: [[T; 4]; 3] = std::array::from_fn(|r| gt([g[3 * r], g[3 * r + 1], g[3 * r + 2]]));
        for b in 0..4 {
            for (a, v) in gt([rows[0][b], rows[1][b], rows[2][b]]).into_iter().enumerate() {
                u[(4 * a + b) * n + k] = v;
            }
        }
    }
    u
}

/// dW[co][ci] = G^T dU[..][co][ci] G: the adjoint of [`weights`].
fn weights_adj<T: Real>(du: &[T], co: usize, ci: usize) -> Vec<T> {
    let n = co * ci;
    let mut dw = vec![T::zero(); 9 * n];
    for (k, g) in dw.chunks_exact_mut(9).enumerate() {
        let cols: [[T; 3]; 4] = std::array::from_fn(|b| gt_adj(std::array::from_fn(|a| du[(4 * a + b) * n + k])));
        for r in 0..3 {
            g[3 * r..3 * r + 3].copy_from_slice(&gt_adj([cols[0][r], cols[1][r], cols[2][r], cols[3][r]]));
        }
    }
    dw
}

// The data transforms, on streams of `tw` values (one per tile of a tile row): one store
// stream per loop, so that every loop vectorises.

#[inline(always)]
fn map2<T: Copy>(dst: &mut [T], x: &[T], y: &[T], f: impl Fn(T, T) -> T) {
    dst.iter_mut().zip(x).zip(y).for_each(|((d, &x), &y)| *d = f(x, y));
}

#[inline(always)]
fn map3<T: Copy>(dst: &mut [T], x: &[T], y: &[T], z: &[T], f: impl Fn(T, T, T) -> T) {
    dst.iter_mut().zip(x).zip(y).zip(z).for_each(|(((d, &x), &y), &z)| *d = f(x, y, z));
}

#[inline(always)]
fn add_into<T: Real>(dst: &mut [T], x: &[T]) {
    dst.iter_mut().zip(x).for_each(|(d, &x)| *d += x);
}

/// B^T d, the input transform: (d0 - d2, d1 + d2, d2 - d1, d1 - d3).
#[inline(always)]
fn bt<T: Real>([o0, o1, o2, o3]: [&mut [T]; 4], [d0, d1, d2, d3]: [&[T]; 4]) {
    map2(o0, d0, d2, |a, b| a - b);
    map2(o1, d1, d2, |a, b| a + b);
    map2(o2, d2, d1, |a, b| a - b);
    map2(o3, d1, d3, |a, b| a - b);
}

/// B v, its adjoint: (v0, v1 - v2 + v3, v1 + v2 - v0, -v3).
#[inline(always)]
fn bt_adj<T: Real>([o0, o1, o2, o3]: [&mut [T]; 4], [v0, v1, v2, v3]: [&[T]; 4]) {
    o0.copy_from_slice(v0);
    map3(o1, v1, v2, v3, |a, b, c| a - b + c);
    map3(o2, v1, v2, v0, |a, b, c| a + b - c);
    o3.iter_mut().zip(v3).for_each(|(d, &x)| *d = -x);
}

/// A^T m, the output transform: (m0 + m1 + m2, m1 - m2 - m3).
#[inline(always)]
fn at<T: Real>([o0, o1]: [&mut [T]; 2], [m0, m1, m2, m3]: [&[T]; 4]) {
    map3(o0, m0, m1, m2, |a, b, c| a + b + c);
    map3(o1, m1, m2, m3, |a, b, c| a - b - c);
}

/// A y, its adjoint: (y0, y0 + y1, y0 - y1, -y1).
#[inline(always)]
fn at_adj<T: Real>([o0, o1, o2, o3]: [&mut [T]; 4], [y0, y1]: [&[T]; 2]) {
    o0.copy_from_slice(y0);
    map2(o1, y0, y1, |a, b| a + b);
    map2(o2, y0, y1, |a, b| a - b);
    o3.iter_mut().zip(y1).for_each(|(d, &x)| *d = -x);
}

/// a[k], b[k] = x[2k], x[2k + 1], zero past the end of x (all zero for a row outside the
/// image, None). Whole pairs first, apart from an odd last value, so that the loop vectorises.
#[inline(always)]
fn split_pairs<T: Real>(x: Option<&[T]>, a: &mut [T], b: &mut [T]) {
    let (pairs, odd) = x.map_or((&[][..], &[][..]), |x| x.split_at(x.len() & !1));
    let mut n = pairs.len() / 2;
    for ((p, a), b) in pairs.chunks_exact(2).zip(&mut a[..n]).zip(&mut b[..n]) {
        *a = p[0];
        *b = p[1];
    }
    if let Some(&v) = odd.first() {
        (a[n], b[n]) = (v, T::zero());
        n += 1;
    }
    a[n..].fill(T::zero());
    b[n..].fill(T::zero());
}

/// The inverse: dst[2k], dst[2k + 1] = a[k], b[k], as far as dst goes.
#[inline(always)]
fn join_pairs<T: Real>(dst: &mut [T], a: &[T], b: &[T]) {
    let len = dst.len();
    let (pairs, odd) = dst.split_at_mut(len & !1);
    let n = pairs.len() / 2;
    for ((p, &a), &b) in pairs.chunks_exact_mut(2).zip(&a[..n]).zip(&b[..n]) {
        p[0] = a;
        p[1] = b;
    }
    if let Some(v) = odd.first_mut() {
        *v = a[n];
    }
}

/// `N` consecutive `len`-long rows of `buf`, as separate slices.
#[inline(always)]
fn rows<T, const N: usize>(buf: &mut [T], len: usize) -> [&mut [T]; N] {
    let mut it = buf.chunks_exact_mut(len);
    std::array::from_fn(|_| it.next().expect("row buffer too short"))
}

/// The `tw` values at `off` of planes first, first + step, .. (4 of them) of `buf`, whose
/// planes are `plane` long.
#[inline(always)]
fn planes<T>(buf: &mut [T], plane: usize, first: usize, step: usize, off: usize, tw: usize) -> [&mut [T]; 4] {
    let mut it = buf.chunks_exact_mut(plane).skip(first).step_by(step);
    std::array::from_fn(|_| &mut it.next().expect("plane out of range")[off..off + tw])
}

crate::cpu::avx2_dispatch! {
    /// V[ξ][c][t] = (B^T d B)[ξ] of the 4x4 padded input patch d of every tile t of tile rows
    /// ch.i0..ch.i1 (t counted from the chunk's first tile) and channel c.
    fn input_transform<T: Real>(t: &Tiles, x: &[T], ch: Chunk, v: &mut [T], buf: &mut [T]) {
        let (tw, tc) = (t.tw, ch.tiles);
        let (eo, rt) = buf.split_at_mut(2 * (tw + 1));
        let rt = &mut rt[..16 * tw];
        for (c, xc) in x.chunks_exact(t.h * t.w).enumerate() {
            for i in ch.i0..ch.i1 {
                // Slot pr % 4 of `rt` holds R[pr][b], the row transform of padded row pr
                // (input row pr - 1); a tile row shares two rows with the one before.
                let first = if i == ch.i0 { 2 * i } else { 2 * i + 2 };
                for pr in first..2 * i + 4 {
                    let (e, o) = eo.split_at_mut(tw + 1);
                    e[0] = T::zero();
                    let row = pr.checked_sub(1).filter(|&y| y < t.h).map(|y| &xc[y * t.w..(y + 1) * t.w]);
                    split_pairs(row, o, &mut e[1..]);
                    bt(rows(&mut rt[4 * (pr % 4) * tw..], tw), [&e[..tw], &o[..tw], &e[1..], &o[1..]]);
                }
                let off = ch.at(c, i);
                for b in 0..4 {
                    let src = std::array::from_fn(|r| &rt[(4 * ((2 * i + r) % 4) + b) * tw..][..tw]);
                    bt(planes(v, t.ci * tc, b, 4, off, tw), src);
                }
            }
        }
    }
}

crate::cpu::avx2_dispatch! {
    /// y[k] for the tile rows of `ch` from M[ξ][k][t]: each tile's A^T M A, cut at the image edge.
    fn output_transform<T: Real>(t: &Tiles, m: &[T], ch: Chunk, y: &mut [T], buf: &mut [T]) {
        let (tw, tc) = (t.tw, ch.tiles);
        let (pb, yb) = buf.split_at_mut(8 * tw);
        for (k, yk) in y.chunks_exact_mut(t.h * t.w).enumerate() {
            for i in ch.i0..ch.i1 {
                let off = ch.at(k, i);
                // P[a][q] (row a of M, transformed), then Y[p][q], stored q-major.
                for a in 0..4 {
                    let src = std::array::from_fn(|b| &m[(4 * a + b) * t.co * tc + off..][..tw]);
                    at(rows(&mut pb[2 * a * tw..], tw), src);
                }
                for q in 0..2 {
                    let src = std::array::from_fn(|a| &pb[(2 * a + q) * tw..][..tw]);
                    at(rows(&mut yb[2 * q * tw..], tw), src);
                }
                for p in 0..2 {
                    let oy = 2 * i + p;
                    if oy < t.h {
                        join_pairs(&mut yk[oy * t.w..(oy + 1) * t.w], &yb[p * tw..][..tw], &yb[(2 + p) * tw..][..tw]);
                    }
                }
            }
        }
    }
}

crate::cpu::avx2_dispatch! {
    /// dM[ξ][k][t] = (A dY A^T)[ξ] of every tile of `ch`: the adjoint of
    /// [`output_transform`].
    fn output_adjoint<T: Real>(t: &Tiles, dy: &[T], ch: Chunk, dm: &mut [T], buf: &mut [T]) {
        let (tw, tc) = (t.tw, ch.tiles);
        let (yb, qb) = buf.split_at_mut(4 * tw);
        let qb = &mut qb[..8 * tw];
        for (k, dyk) in dy.chunks_exact(t.h * t.w).enumerate() {
            for i in ch.i0..ch.i1 {
                // Q[p][b]: output row 2i + p's even and odd columns, transformed.
                for p in 0..2 {
                    let (ye, yo) = yb[2 * p * tw..(2 * p + 2) * tw].split_at_mut(tw);
                    let oy = 2 * i + p;
                    split_pairs((oy < t.h).then(|| &dyk[oy * t.w..(oy + 1) * t.w]), ye, yo);
                    at_adj(rows(&mut qb[4 * p * tw..], tw), [&*ye, &*yo]);
                }
                let off = ch.at(k, i);
                for b in 0..4 {
                    let src = [&qb[b * tw..][..tw], &qb[(4 + b) * tw..][..tw]];
                    at_adj(planes(dm, t.co * tc, b, 4, off, tw), src);
                }
            }
        }
    }
}

crate::cpu::avx2_dispatch! {
    /// Adds each tile's B dV B^T to its patch of the padded gradient planes (deinterleaved:
    /// every padded row as its even then its odd columns, `tw + 1` each): the adjoint of
    /// [`input_transform`].
    fn input_adjoint<T: Real>(t: &Tiles, dv: &[T], ch: Chunk, pad: &mut [T], buf: &mut [T]) {
        let (tw, tc) = (t.tw, ch.tiles);
        let (wb, db) = buf.split_at_mut(16 * tw);
        let db = &mut db[..4 * tw];
        for (c, pc) in pad.chunks_exact_mut(t.pad_plane()).enumerate() {
            for i in ch.i0..ch.i1 {
                let off = ch.at(c, i);
                // W[r][b] = column b of the tile's B dV, then each row r's (B dV B^T)[r].
                for b in 0..4 {
                    let src = std::array::from_fn(|a| &dv[(4 * a + b) * t.ci * tc + off..][..tw]);
                    bt_adj(planes(wb, tw, b, 4, 0, tw), src);
                }
                for r in 0..4 {
                    let src = std::array::from_fn(|s| &wb[(4 * r + s) * tw..][..tw]);
                    bt_adj(rows(db, tw), src);
                    let (e, o) = pc[(2 * i + r) * 2 * (tw + 1)..][..2 * (tw + 1)].split_at_mut(tw + 1);
                    add_into(&mut e[..tw], &db[..tw]);
                    add_into(&mut o[..tw], &db[tw..2 * tw]);
                    add_into(&mut e[1..], &db[2 * tw..3 * tw]);
                    add_into(&mut o[1..], &db[3 * tw..]);
                }
            }
        }
    }
}

/// Per-worker buffers: a chunk's transformed input (or its gradient) and output (or its
/// gradient), the row streams, and in backward the padded gradient planes.
struct Bufs<T> {
    v: Vec<T>,
    m: Vec<T>,
    rows: Vec<T>,
    pad: Vec<T>,
}

impl<T: Real> Bufs<T> {
    fn new(t: &Tiles, pad: bool) -> Self {
        let tc = t.chunk_tiles();
        Bufs {
            v: vec![T::zero(); 16 * t.ci * tc],
            m: vec![T::zero(); 16 * t.co * tc],
            // The most a transform takes: input_adjoint's 20 streams of tw.
            rows: vec![T::zero(); 20 * (t.tw + 1)],
            pad: vec![T::zero(); if pad { t.ci * t.pad_plane() } else { 0 }],
        }
    }
}

fn fwd_image<T: Real>(t: &Tiles, u: &[T], x: &[T], y: &mut [T], s: &mut Bufs<T>, par: Parallelism) {
    for ch in t.chunks() {
        let tc = ch.tiles;
        let (v, m) = (&mut s.v[..16 * t.ci * tc], &mut s.m[..16 * t.co * tc]);
        input_transform(t, x, ch, v, &mut s.rows);
        for ((mx, vx), ux) in
            m.chunks_exact_mut(t.co * tc).zip(v.chunks_exact(t.ci * tc)).zip(u.chunks_exact(t.co * t.ci))
        {
            let (a, b) = (Mat { data: ux, rs: t.ci, cs: 1 }, Mat { data: vx, rs: tc, cs: 1 });
            gemm_into(mx, tc, false, a, b, (t.co, tc, t.ci), par);
        }
        output_transform(t, m, ch, y, &mut s.rows);
    }
}

/// This image's dU = dM V^T (in `io.dw`) and dX = the adjoint input transform of U^T dM.
fn bwd_image<T: Real>(t: &Tiles, need: Need, u: &[T], io: BwdIo<T>, s: &mut Bufs<T>, par: Parallelism) {
    let BwdIo { x, dy, dx, dw: du } = io;
    s.pad.fill(T::zero());
    for ch in t.chunks() {
        let tc = ch.tiles;
        let (v, dm) = (&mut s.v[..16 * t.ci * tc], &mut s.m[..16 * t.co * tc]);
        output_adjoint(t, dy, ch, dm, &mut s.rows);
        if need.dw {
            input_transform(t, x, ch, v, &mut s.rows);
            for ((dux, dmx), vx) in
                du.chunks_exact_mut(t.co * t.ci).zip(dm.chunks_exact(t.co * tc)).zip(v.chunks_exact(t.ci * tc))
            {
                let (a, b) = (Mat { data: dmx, rs: tc, cs: 1 }, Mat { data: vx, rs: 1, cs: tc });
                gemm_into(dux, t.ci, true, a, b, (t.co, t.ci, tc), par);
            }
        }
        if need.dx {
            // V is no longer needed: its buffer takes dV.
            for ((dvx, dmx), ux) in
                v.chunks_exact_mut(t.ci * tc).zip(dm.chunks_exact(t.co * tc)).zip(u.chunks_exact(t.co * t.ci))
            {
                let (a, b) = (Mat { data: ux, rs: 1, cs: t.ci }, Mat { data: dmx, rs: tc, cs: 1 });
                gemm_into(dvx, tc, false, a, b, (t.ci, tc, t.co), par);
            }
            input_adjoint(t, v, ch, &mut s.pad, &mut s.rows);
        }
    }
    if need.dx {
        // dX is the padded planes' interior: padded row y + 1, padded column s + 1.
        let tw = t.tw;
        for (dxc, pc) in dx.chunks_exact_mut(t.h * t.w).zip(s.pad.chunks_exact(t.pad_plane())) {
            for (y, row) in dxc.chunks_exact_mut(t.w).enumerate() {
                let (e, o) = pc[(y + 1) * 2 * (tw + 1)..][..2 * (tw + 1)].split_at(tw + 1);
                join_pairs(row, o, &e[1..]);
            }
        }
    }
}

/// y [B, Co, H, W] of the convolution of x [B, Ci, H, W] with w [Co, Ci, 3, 3], stride 1,
/// pad 1; images in parallel, as the im2col path.
pub(super) fn forward<T: Real>(g: &Geom, t: Tiles, x: &[T], w: &[T]) -> Vec<T> {
    let u = weights(w, t.co, t.ci);
    let par = g.par();
    let mut y = vec![T::zero(); g.b * g.co * g.np()];
    y.par_chunks_mut(g.co * g.np())
        .zip(x.par_chunks(g.x_len()))
        .for_each_init(|| Bufs::new(&t, false), |s, (yb, xb)| fwd_image(&t, &u, xb, yb, s, par));
    y
}

/// dX (into `dx`, overwritten) and dW (into `dw`) of [`forward`]. Each image's dU is kept
/// apart and they are summed in image order, so that dW does not depend on the threads.
pub(super) fn backward<T: Real>(g: &Geom, t: Tiles, need: Need, w: &[T], io: BwdIo<T>) {
    let BwdIo { x, dy, dx, dw } = io;
    let u = weights(w, t.co, t.ci);
    let (par, nu) = (g.par(), if need.dw { 16 * t.co * t.ci } else { 0 });
    let mut du: Vec<Vec<T>> = (0..g.b).map(|_| vec![T::zero(); nu]).collect();
    dx.par_chunks_mut(g.x_len())
        .zip(du.par_iter_mut())
        .zip(x.par_chunks(g.x_len()).zip(dy.par_chunks(g.co * g.np())))
        .for_each_init(
            || Bufs::new(&t, need.dx),
            |s, ((dx, dw), (x, dy))| bwd_image(&t, need, &u, BwdIo { x, dy, dx, dw }, s, par),
        );
    if need.dw {
        let mut sum = vec![T::zero(); nu];
        super::sum_in_order(&du, &mut sum);
        dw.copy_from_slice(&weights_adj(&sum, t.co, t.ci));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::ops::conv::tests::{rel, vjp};
    use crate::model::ops::gradcheck::uniform;
    use candle_core::{Shape, Tensor};

    /// Every chunking (one tile row per chunk up to all in one), odd and even sizes and a
    /// 1x1 image: y, dX and dW against candle's conv2d and its backward, in f64.
    #[test]
    fn every_chunking_gives_the_convolution_and_its_gradients() {
        for (i, &(b, ci, co, h, w)) in [(2, 3, 5, 7, 9), (1, 4, 2, 10, 5), (2, 2, 3, 1, 1)].iter().enumerate() {
            let i = i as u64;
            let x = uniform(&[b, ci, h, w], -1.0, 1.0, 70 + i);
            let wt = uniform(&[co, ci, 3, 3], -1.0, 1.0, 80 + i);
            // vjp's cotangent: its seed 5 on y's shape.
            let want = vjp(&[x.clone(), wt.clone()], |t| t[0].conv2d(&t[1], 1, 1, 1, 1));
            let cot: Vec<f64> = uniform(&[b, co, h, w], -1.0, 1.0, 5).flatten_all().unwrap().to_vec1().unwrap();
            let (xs, ws): (Vec<f64>, Vec<f64>) =
                (x.flatten_all().unwrap().to_vec1().unwrap(), wt.flatten_all().unwrap().to_vec1().unwrap());
            let g = Geom::new(x.shape(), wt.shape(), 1, 1).unwrap();
            let all = Tiles::new(&g);
            assert_eq!(all.rows, all.th, "case {i}: small images take one chunk");
            for rows in 1..=all.th {
                let t = Tiles { rows, ..all };
                let y = forward(&g, t, &xs, &ws);
                let (mut dx, mut dw) = (vec![0f64; xs.len()], vec![0f64; ws.len()]);
                let (xv, dy) = (&xs[..], &cot[..]);
                backward(&g, t, Need { dx: true, dw: true }, &ws, BwdIo { x: xv, dy, dx: &mut dx, dw: &mut dw });
                // Each gradient alone (the first layer needs no dX) is the same.
                for need in [Need { dx: true, dw: false }, Need { dx: false, dw: true }] {
                    let (mut dx1, mut dw1) = (vec![0f64; xs.len()], vec![0f64; ws.len()]);
                    backward(&g, t, need, &ws, BwdIo { x: xv, dy, dx: &mut dx1, dw: &mut dw1 });
                    assert!(!need.dx || dx1 == dx, "case {i}: dX alone");
                    assert!(!need.dw || dw1 == dw, "case {i}: dW alone");
                }
                let dev = &candle_core::Device::Cpu;
                let got = [
                    Tensor::from_vec(y, Shape::from((b, co, h, w)), dev).unwrap(),
                    Tensor::from_vec(dx, x.shape(), dev).unwrap(),
                    Tensor::from_vec(dw, wt.shape(), dev).unwrap(),
                ];
                let e = rel(&got, &want);
                assert!(e.iter().all(|&e| e < 1e-13), "case {i}, {rows} tile rows per chunk: {e:?}");
            }
        }
    }

    /// The weight transform and its adjoint are adjoint: <G g G^T, u> = <g, G^T u G>.
    #[test]
    fn weight_transform_and_its_adjoint_are_transposes() {
        let g: Vec<f64> = uniform(&[2, 3, 3, 3], -1.0, 1.0, 100).flatten_all().unwrap().to_vec1().unwrap();
        let u: Vec<f64> = uniform(&[16, 2, 3], -1.0, 1.0, 101).flatten_all().unwrap().to_vec1().unwrap();
        let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(a, b)| a * b).sum::<f64>();
        let (lhs, rhs) = (dot(&weights(&g, 2, 3), &u), dot(&g, &weights_adj(&u, 2, 3)));
        assert!((lhs - rhs).abs() < 1e-12 * lhs.abs().max(1.0), "{lhs} vs {rhs}");
    }
}

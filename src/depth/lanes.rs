//! f32 lanes for the comparator networks of the median. On x86-64 four are an SSE register
//! (SSE2 is part of the base ISA there) and eight an AVX register: the compiler's
//! auto-vectoriser mangles networks this large (mixing scalar and blend code), while explicit
//! min/max keeps every compare-exchange at two instructions. Elsewhere four lanes are a plain
//! array with the same semantics.

/// The operations the median's networks use, on `N` lanes.
pub(crate) trait LaneOps: Copy {
    const N: usize;
    /// `s[at..at + N]`.
    fn load(s: &[f32], at: usize) -> Self;
    /// Writes the lanes to `s[at..at + N]`.
    fn store(self, s: &mut [f32], at: usize);
    /// Lane by lane `a < b ? a : b` (no NaN here).
    fn min(self, o: Self) -> Self;
    fn max(self, o: Self) -> Self;
    /// (a0 b0 a1 b1 ..., ... a(N-1) b(N-1)): the first half of both, then the second.
    fn interleave(a: Self, b: Self) -> (Self, Self);
    /// (a0 a2 ... b0 b2 ..., a1 a3 ... b1 b3 ...): the inverse of `interleave`.
    fn deinterleave(a: Self, b: Self) -> (Self, Self);
}

#[cfg(target_arch = "x86_64")]
mod imp {
    use std::arch::x86_64::*;

    use super::LaneOps;

    #[derive(Clone, Copy)]
    pub(crate) struct Lanes(__m128);

    impl LaneOps for Lanes {
        const N: usize = 4;
        #[inline(always)]
        fn load(s: &[f32], at: usize) -> Self {
            let s: &[f32; 4] = s[at..at + 4].try_into().unwrap();
            // SAFETY: `s` is four readable floats; the load has no alignment requirement.
            Lanes(unsafe { _mm_loadu_ps(s.as_ptr()) })
        }

        #[inline(always)]
        fn store(self, s: &mut [f32], at: usize) {
            let s: &mut [f32; 4] = (&mut s[at..at + 4]).try_into().unwrap();
            // SAFETY: `s` is four writable floats; the store has no alignment requirement.
            unsafe { _mm_storeu_ps(s.as_mut_ptr(), self.0) }
        }

        // MINPS/MAXPS return the second operand on ties, like `a < b ? a : b` (no NaN here).
        #[inline(always)]
        fn min(self, o: Self) -> Self {
            // SAFETY: SSE only (x86-64 baseline).
            Lanes(unsafe { _mm_min_ps(self.0, o.0) })
        }

        #[inline(always)]
        fn max(self, o: Self) -> Self {
            // SAFETY: SSE only (x86-64 baseline).
            Lanes(unsafe { _mm_max_ps(self.0, o.0) })
        }

        #[inline(always)]
        fn interleave(a: Self, b: Self) -> (Self, Self) {
            // SAFETY: SSE only (x86-64 baseline).
            unsafe { (Lanes(_mm_unpacklo_ps(a.0, b.0)), Lanes(_mm_unpackhi_ps(a.0, b.0))) }
        }

        #[inline(always)]
        fn deinterleave(a: Self, b: Self) -> (Self, Self) {
            // SAFETY: SSE only (x86-64 baseline).
            unsafe { (Lanes(_mm_shuffle_ps::<0x88>(a.0, b.0)), Lanes(_mm_shuffle_ps::<0xdd>(a.0, b.0))) }
        }
    }

    /// Eight lanes in an AVX register. Its operations are AVX and AVX2 instructions, so it
    /// is used only in functions compiled with AVX2 that run after the CPU was checked for
    /// it (the median's AVX2 version); the methods are inlined into those. The methods are
    /// safe to call, so that rule is kept by visibility: `lanes` is private to `depth`, and
    /// `median5_avx2` is the type's only user there.
    #[derive(Clone, Copy)]
    pub(crate) struct Lanes8(__m256);

    // SAFETY (every block below): AVX2 is available wherever `Lanes8` is used (see above);
    // loads and stores touch exactly the eight floats of a checked subslice.
    impl LaneOps for Lanes8 {
        const N: usize = 8;
        #[inline(always)]
        fn load(s: &[f32], at: usize) -> Self {
            let s: &[f32; 8] = s[at..at + 8].try_into().unwrap();
            Lanes8(unsafe { _mm256_loadu_ps(s.as_ptr()) })
        }

        #[inline(always)]
        fn store(self, s: &mut [f32], at: usize) {
            let s: &mut [f32; 8] = (&mut s[at..at + 8]).try_into().unwrap();
            unsafe { _mm256_storeu_ps(s.as_mut_ptr(), self.0) }
        }

        // As MINPS/MAXPS: the second operand on ties.
        #[inline(always)]
        fn min(self, o: Self) -> Self {
            Lanes8(unsafe { _mm256_min_ps(self.0, o.0) })
        }

        #[inline(always)]
        fn max(self, o: Self) -> Self {
            Lanes8(unsafe { _mm256_max_ps(self.0, o.0) })
        }

        #[inline(always)]
        fn interleave(a: Self, b: Self) -> (Self, Self) {
            // The unpacks interleave within each 128-bit half; the halves are then regrouped.
            unsafe {
                let (lo, hi) = (_mm256_unpacklo_ps(a.0, b.0), _mm256_unpackhi_ps(a.0, b.0));
                (Lanes8(_mm256_permute2f128_ps::<0x20>(lo, hi)), Lanes8(_mm256_permute2f128_ps::<0x31>(lo, hi)))
            }
        }

        #[inline(always)]
        fn deinterleave(a: Self, b: Self) -> (Self, Self) {
            // Within each 128-bit half (a0 a2 b0 b2 | a4 a6 b4 b6); then the 64-bit pairs are
            // put in the order 0, 2, 1, 3.
            unsafe {
                let order = |v: __m256| _mm256_castpd_ps(_mm256_permute4x64_pd::<0xD8>(_mm256_castps_pd(v)));
                (Lanes8(order(_mm256_shuffle_ps::<0x88>(a.0, b.0))), Lanes8(order(_mm256_shuffle_ps::<0xdd>(a.0, b.0))))
            }
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
mod imp {
    use super::LaneOps;

    #[derive(Clone, Copy)]
    pub(crate) struct Lanes([f32; 4]);

    impl LaneOps for Lanes {
        const N: usize = 4;
        #[inline(always)]
        fn load(s: &[f32], at: usize) -> Self {
            Lanes(s[at..at + 4].try_into().unwrap())
        }

        #[inline(always)]
        fn store(self, s: &mut [f32], at: usize) {
            s[at..at + 4].copy_from_slice(&self.0);
        }

        #[inline(always)]
        fn min(self, o: Self) -> Self {
            Lanes(std::array::from_fn(|t| if self.0[t] < o.0[t] { self.0[t] } else { o.0[t] }))
        }

        #[inline(always)]
        fn max(self, o: Self) -> Self {
            Lanes(std::array::from_fn(|t| if self.0[t] > o.0[t] { self.0[t] } else { o.0[t] }))
        }

        #[inline(always)]
        fn interleave(a: Self, b: Self) -> (Self, Self) {
            let (a, b) = (a.0, b.0);
            (Lanes([a[0], b[0], a[1], b[1]]), Lanes([a[2], b[2], a[3], b[3]]))
        }

        #[inline(always)]
        fn deinterleave(a: Self, b: Self) -> (Self, Self) {
            let (a, b) = (a.0, b.0);
            (Lanes([a[0], a[2], b[0], b[2]]), Lanes([a[1], a[3], b[1], b[3]]))
        }
    }
}

pub(crate) use imp::Lanes;
#[cfg(target_arch = "x86_64")]
pub(crate) use imp::Lanes8;

#[cfg(test)]
mod tests {
    use super::*;

    fn get<L: LaneOps>(l: L) -> Vec<u32> {
        let mut v = vec![0.0; L::N];
        l.store(&mut v, 0);
        bits(&v)
    }

    fn bits(v: &[f32]) -> Vec<u32> {
        v.iter().map(|x| x.to_bits()).collect()
    }

    /// Every operation against its scalar definition, with ties and signed zeros (the
    /// second operand wins a tie, as `a < b ? a : b`).
    fn check<L: LaneOps>() {
        let n = L::N;
        let xs: Vec<f32> = (0..=n).map(|i| [99.0, 1.0, 5.0, -2.0, 0.0, 3.0, -0.0, 7.5, 2.0][i % 9]).collect();
        let ys: Vec<f32> = (0..n).map(|i| [4.0, 0.5, -2.0, 7.0, -0.0, 3.0, 0.0, -1.0][i % 8]).collect();
        let (a, b) = (L::load(&xs, 1), L::load(&ys, 0));
        let (x, y) = (&xs[1..], &ys[..]);
        let pick = |f: fn(f32, f32) -> bool| -> Vec<f32> {
            x.iter().zip(y).map(|(&p, &q)| if f(p, q) { p } else { q }).collect()
        };
        assert_eq!(get(a.min(b)), bits(&pick(|p, q| p < q)), "{n} lanes: min");
        assert_eq!(get(a.max(b)), bits(&pick(|p, q| p > q)), "{n} lanes: max");
        let zipped: Vec<f32> = x.iter().zip(y).flat_map(|(&p, &q)| [p, q]).collect();
        let (lo, hi) = L::interleave(a, b);
        assert_eq!((get(lo), get(hi)), (bits(&zipped[..n]), bits(&zipped[n..])), "{n} lanes: interleave");
        let (e, o) = L::deinterleave(lo, hi);
        assert_eq!((get(e), get(o)), (bits(x), bits(y)), "{n} lanes: deinterleave");
    }

    #[test]
    fn lane_operations() {
        check::<Lanes>();
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            check::<Lanes8>();
        } else {
            eprintln!("skipped: 8 lanes, no AVX2 on this machine");
        }
    }
}

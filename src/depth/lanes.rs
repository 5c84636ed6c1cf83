//! Four f32 lanes for the comparator networks of the median. On x86-64 they are SSE registers
//! (SSE2 is part of the base ISA there): the compiler's auto-vectoriser mangles networks this
//! large (mixing scalar and blend code), while explicit min/max keeps every compare-exchange
//! at two instructions. Elsewhere a plain array with the same semantics.

#[cfg(target_arch = "x86_64")]
mod imp {
    use std::arch::x86_64::*;

    #[derive(Clone, Copy)]
    pub(crate) struct Lanes(__m128);

    impl Lanes {
        /// `s[at..at + 4]`.
        #[inline(always)]
        pub(crate) fn load(s: &[f32], at: usize) -> Self {
            let s: &[f32; 4] = s[at..at + 4].try_into().unwrap();
            // SAFETY: `s` is four readable floats; the load has no alignment requirement.
            Lanes(unsafe { _mm_loadu_ps(s.as_ptr()) })
        }

        /// Writes the lanes to `s[at..at + 4]`.
        #[inline(always)]
        pub(crate) fn store(self, s: &mut [f32], at: usize) {
            let s: &mut [f32; 4] = (&mut s[at..at + 4]).try_into().unwrap();
            // SAFETY: `s` is four writable floats; the store has no alignment requirement.
            unsafe { _mm_storeu_ps(s.as_mut_ptr(), self.0) }
        }

        // MINPS/MAXPS return the second operand on ties, like `a < b ? a : b` (no NaN here).
        #[inline(always)]
        pub(crate) fn min(self, o: Self) -> Self {
            // SAFETY: SSE only (x86-64 baseline).
            Lanes(unsafe { _mm_min_ps(self.0, o.0) })
        }

        #[inline(always)]
        pub(crate) fn max(self, o: Self) -> Self {
            // SAFETY: SSE only (x86-64 baseline).
            Lanes(unsafe { _mm_max_ps(self.0, o.0) })
        }

        /// (a0 b0 a1 b1, a2 b2 a3 b3).
        #[inline(always)]
        pub(crate) fn interleave(a: Self, b: Self) -> (Self, Self) {
            // SAFETY: SSE only (x86-64 baseline).
            unsafe { (Lanes(_mm_unpacklo_ps(a.0, b.0)), Lanes(_mm_unpackhi_ps(a.0, b.0))) }
        }

        /// (a0 a2 b0 b2, a1 a3 b1 b3): the inverse of `interleave`.
        #[inline(always)]
        pub(crate) fn deinterleave(a: Self, b: Self) -> (Self, Self) {
            // SAFETY: SSE only (x86-64 baseline).
            unsafe { (Lanes(_mm_shuffle_ps::<0x88>(a.0, b.0)), Lanes(_mm_shuffle_ps::<0xdd>(a.0, b.0))) }
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
mod imp {
    #[derive(Clone, Copy)]
    pub(crate) struct Lanes([f32; 4]);

    impl Lanes {
        #[inline(always)]
        pub(crate) fn load(s: &[f32], at: usize) -> Self {
            Lanes(s[at..at + 4].try_into().unwrap())
        }

        #[inline(always)]
        pub(crate) fn store(self, s: &mut [f32], at: usize) {
            s[at..at + 4].copy_from_slice(&self.0);
        }

        #[inline(always)]
        pub(crate) fn min(self, o: Self) -> Self {
            Lanes(std::array::from_fn(|t| if self.0[t] < o.0[t] { self.0[t] } else { o.0[t] }))
        }

        #[inline(always)]
        pub(crate) fn max(self, o: Self) -> Self {
            Lanes(std::array::from_fn(|t| if self.0[t] > o.0[t] { self.0[t] } else { o.0[t] }))
        }

        #[inline(always)]
        pub(crate) fn interleave(a: Self, b: Self) -> (Self, Self) {
            let (a, b) = (a.0, b.0);
            (Lanes([a[0], b[0], a[1], b[1]]), Lanes([a[2], b[2], a[3], b[3]]))
        }

        #[inline(always)]
        pub(crate) fn deinterleave(a: Self, b: Self) -> (Self, Self) {
            let (a, b) = (a.0, b.0);
            (Lanes([a[0], a[2], b[0], b[2]]), Lanes([a[1], a[3], b[1], b[3]]))
        }
    }
}

pub(crate) use imp::Lanes;

#[cfg(test)]
mod tests {
    use super::*;

    fn get(l: Lanes) -> [f32; 4] {
        let mut v = [0.0; 4];
        l.store(&mut v, 0);
        v
    }

    #[test]
    fn lane_operations() {
        let a = Lanes::load(&[99.0, 1.0, 5.0, -2.0, 3.0], 1);
        let b = Lanes::load(&[4.0, 0.5, -2.0, 7.0], 0);
        assert_eq!(get(a.min(b)), [1.0, 0.5, -2.0, 3.0]);
        assert_eq!(get(a.max(b)), [4.0, 5.0, -2.0, 7.0]);
        let (lo, hi) = Lanes::interleave(a, b);
        assert_eq!((get(lo), get(hi)), ([1.0, 4.0, 5.0, 0.5], [-2.0, -2.0, 3.0, 7.0]));
        let (e, o) = Lanes::deinterleave(lo, hi);
        assert_eq!((get(e), get(o)), (get(a), get(b)));
    }
}

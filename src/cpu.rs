//! Run-time CPU dispatch for plain loops. The crate builds for baseline x86-64 (SSE2), so
//! that its binary runs anywhere; the hottest image loops are also compiled for AVX2 and
//! picked when the CPU has it. Only the instruction set changes: Rust never contracts
//! a * b + c into an FMA, so both versions compute the same bits.

/// Defines `fn name(args) -> ret` whose body is compiled twice, for baseline x86-64 and
/// for AVX2, and runs the AVX2 one where the CPU supports it.
macro_rules! avx2_dispatch {
    ($(#[$m:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $(-> $ret:ty)? $body:block) => {
        $(#[$m])*
        $vis fn $name($($arg: $ty),*) $(-> $ret)? {
            #[inline(always)]
            fn body($($arg: $ty),*) $(-> $ret)? $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2")]
                fn avx2($($arg: $ty),*) $(-> $ret)? {
                    body($($arg),*)
                }
                if std::arch::is_x86_feature_detected!("avx2") {
                    // SAFETY: the CPU supports AVX2 (checked just above).
                    return unsafe { avx2($($arg),*) };
                }
            }
            body($($arg),*)
        }
    };
}
pub(crate) use avx2_dispatch;

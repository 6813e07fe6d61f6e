//! Element-wise loops on 8 lanes where the CPU has AVX2. The default x86-64 target
//! compiles the kernels' own loops for 4-lane SSE2 (only the gemm crate picks its
//! instructions at run time); a loop defined through [`wide!`] is compiled a second time
//! with AVX2 enabled and chosen when the CPU has it. The operations are the same lane by
//! lane (the compiler reorders no float arithmetic and fuses no multiply-add on its own),
//! so the results are the same bits on either path.

/// `wide!(pub(crate) fn name = body(args..) [-> T])` defines `name(args..)`, which runs the
/// `#[inline(always)]` function `body` compiled for AVX2 when this CPU has it, else as
/// compiled by default. (`body` must be inlined whole, so `#[inline(always)]`: the AVX2
/// copy is its inlined body.)
macro_rules! wide {
    ($vis:vis fn $name:ident = $body:ident($($arg:ident: $ty:ty),* $(,)?)) => {
        wide!($vis fn $name = $body($($arg: $ty),*) -> ());
    };
    ($vis:vis fn $name:ident = $body:ident($($arg:ident: $ty:ty),* $(,)?) -> $ret:ty) => {
        $vis fn $name($($arg: $ty),*) -> $ret {
            #[cfg(target_arch = "x86_64")]
            if std::arch::is_x86_feature_detected!("avx2") {
                #[target_feature(enable = "avx2")]
                fn avx2($($arg: $ty),*) -> $ret {
                    $body($($arg),*)
                }
                // SAFETY: this CPU has AVX2, just checked.
                return unsafe { avx2($($arg),*) };
            }
            $body($($arg),*)
        }
    };
}
pub(crate) use wide;

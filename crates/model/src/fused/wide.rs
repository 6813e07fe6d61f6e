//! Element-wise loops on 8 lanes where the CPU has AVX2. The default x86-64 target
//! compiles the kernels' own loops for 4-lane SSE2 (only the gemm crate picks its
//! instructions at run time); a loop run through [`wide`] is compiled a second time with
//! AVX2 enabled and chosen when the CPU has it. The operations are the same lane by lane
//! (the compiler reorders no float arithmetic and fuses no multiply-add on its own), so
//! the results are the same bits on either path.

/// `f()`, compiled for AVX2 and run so when this CPU has it. `f`'s body is inlined into
/// the AVX2 function: keep it a call of `#[inline(always)]` functions over plain slices.
#[inline(always)]
pub(crate) fn wide<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: this CPU has AVX2, just checked.
        return unsafe { with_avx2(f) };
    }
    f()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn with_avx2<R>(f: impl FnOnce() -> R) -> R {
    f()
}

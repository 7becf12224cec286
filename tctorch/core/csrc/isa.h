/* ISA variants of the compiled kernels.

   A library's kernels are written once (a *_body.h file) and compiled three times into the same
   shared object, by three translation units that each set TC_ISA before including the library's
   header: baseline x86-64 (SSE2), AVX2 + FMA, and AVX-512 (F, CD, BW, DQ, VL). Each variant's
   functions carry its name as a suffix (TC_FN(taps_f32) -> taps_f32_avx2), and the Python
   loader (tctorch.core.native) picks the best variant the CPU executes at run time, or the one
   TCTORCH_ISA / set_isa names. The target is set by a pragma over the variant's code, never by
   -march: one build serves every x86-64 CPU. Elsewhere only the baseline variant is compiled.

   Every variant is compiled with -ffp-contract=off -fno-fast-math: no multiply-add is fused
   (even where FMA exists) and every operation rounds as IEEE says, so all variants give the same
   bits. */
#ifndef TCTORCH_ISA_H
#define TCTORCH_ISA_H

#define TC_ISA_BASELINE 0
#define TC_ISA_AVX2 1
#define TC_ISA_AVX512 2
#define TC_ISA_COUNT 3

#if defined(__x86_64__) || defined(__i386__)
#define TC_ISA_X86 1
#else
#define TC_ISA_X86 0
#endif

#define TC_CAT2_(a, b) a##_##b
#define TC_CAT2(a, b) TC_CAT2_(a, b)

#endif /* TCTORCH_ISA_H */

/* Per variant (a translation unit defines TC_ISA first): TC_ISA_NAME, TC_FN, TC_ISA_BUILT. */
#ifdef TC_ISA
#undef TC_ISA_NAME
#undef TC_ISA_BUILT
#if TC_ISA == TC_ISA_AVX512
#define TC_ISA_NAME avx512
#define TC_ISA_BUILT TC_ISA_X86
#elif TC_ISA == TC_ISA_AVX2
#define TC_ISA_NAME avx2
#define TC_ISA_BUILT TC_ISA_X86
#elif TC_ISA == TC_ISA_BASELINE
#define TC_ISA_NAME baseline
#define TC_ISA_BUILT 1
#else
#error "TC_ISA must be TC_ISA_BASELINE, TC_ISA_AVX2 or TC_ISA_AVX512"
#endif
/* name -> name_<variant> */
#define TC_FN(name) TC_CAT2(name, TC_ISA_NAME)
#endif

/* Opens the code of one ISA variant (see isa.h): everything up to isa_end.h is compiled for the
   variant's instruction set. Include after the system headers, once per translation unit. */
#if TC_ISA_BUILT && TC_ISA != TC_ISA_BASELINE
#if defined(__clang__)
#if TC_ISA == TC_ISA_AVX512
#pragma clang attribute push(__attribute__((target("avx512f,avx512cd,avx512bw,avx512dq,avx512vl,avx2,fma,bmi,bmi2"))), apply_to = function)
#else
#pragma clang attribute push(__attribute__((target("avx2,fma,bmi,bmi2"))), apply_to = function)
#endif
#elif defined(__GNUC__)
#pragma GCC push_options
#if TC_ISA == TC_ISA_AVX512
/* full-width vectors: gcc's default for AVX-512 targets is 256 bits */
#pragma GCC target("avx512f,avx512cd,avx512bw,avx512dq,avx512vl,avx2,fma,bmi,bmi2,prefer-vector-width=512")
#else
#pragma GCC target("avx2,fma,bmi,bmi2")
#endif
#else
#error "the AVX2 and AVX-512 variants need gcc or clang"
#endif
#endif

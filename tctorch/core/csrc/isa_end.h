/* Closes the code of one ISA variant (see isa_begin.h). */
#if TC_ISA_BUILT && TC_ISA != TC_ISA_BASELINE
#if defined(__clang__)
#pragma clang attribute pop
#elif defined(__GNUC__)
#pragma GCC pop_options
#endif
#endif

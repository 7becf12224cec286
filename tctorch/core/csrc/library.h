/* What every compiled library of tctorch (and data_gen) exports beside its kernels: which ISA
   variants it holds and which this CPU executes (read by tctorch.core.native), and an empty
   Python module, so that the shared object is also a well-formed extension module (its kernels
   are called through ctypes, not through Python). Include in one translation unit of a library,
   first (Python.h must precede the system headers), then write
   TC_LIBRARY_MODULE(short_name, "package.short_name", "docstring"). */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include "isa.h"

/* bit k: variant k (TC_ISA_BASELINE, TC_ISA_AVX2, TC_ISA_AVX512) is compiled into the library */
int tctorch_isa_built(void) {
    return TC_ISA_X86 ? (1 << TC_ISA_BASELINE) | (1 << TC_ISA_AVX2) | (1 << TC_ISA_AVX512) : 1 << TC_ISA_BASELINE;
}

/* bit k: this CPU executes variant k (with the operating system saving the wide registers:
   __builtin_cpu_supports checks both) */
int tctorch_isa_cpu(void) {
    int mask = 1 << TC_ISA_BASELINE;
#if TC_ISA_X86
    __builtin_cpu_init();
    if (__builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma") && __builtin_cpu_supports("bmi")
        && __builtin_cpu_supports("bmi2")) {
        mask |= 1 << TC_ISA_AVX2;
        if (__builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512cd")
            && __builtin_cpu_supports("avx512bw") && __builtin_cpu_supports("avx512dq")
            && __builtin_cpu_supports("avx512vl"))
            mask |= 1 << TC_ISA_AVX512;
    }
#endif
    return mask;
}

#define TC_LIBRARY_MODULE(short_name, full_name, doc) \
    static struct PyModuleDef tc_module_def = {PyModuleDef_HEAD_INIT, full_name, doc, 0, NULL, NULL, NULL, NULL, NULL}; \
    PyMODINIT_FUNC TC_CAT2_(PyInit, short_name)(void) { return PyModule_Create(&tc_module_def); }

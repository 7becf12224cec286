/* The reprojection and cache kernels, AVX-512 variant: see isa.h. */
#define TC_ISA TC_ISA_AVX512
#include "reproject.h"

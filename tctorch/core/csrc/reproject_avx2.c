/* The reprojection and cache kernels, AVX2 + FMA variant: see isa.h. */
#define TC_ISA TC_ISA_AVX2
#include "reproject.h"

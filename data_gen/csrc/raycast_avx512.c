/* The G-buffer kernel, AVX-512 variant: see tctorch/core/csrc/isa.h. */
#define TC_ISA TC_ISA_AVX512
#include "raycast.h"

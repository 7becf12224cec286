/* The G-buffer kernel, AVX2 + FMA variant: see tctorch/core/csrc/isa.h. */
#define TC_ISA TC_ISA_AVX2
#include "raycast.h"

/* The reprojection and cache kernels, baseline variant (any x86-64 CPU; the only one built elsewhere): see isa.h. */
#define TC_ISA TC_ISA_BASELINE
#include "reproject.h"

/* The G-buffer kernel, baseline variant (any x86-64 CPU; the only one built elsewhere): see tctorch/core/csrc/isa.h. */
#define TC_ISA TC_ISA_BASELINE
#include "raycast.h"

/* The shared object of data_gen._raycast_native: this unit exports the ISA queries and the
   module init; raycast_<variant>.c the kernel. */
#include "library.h"

TC_LIBRARY_MODULE(_raycast_kernels, "data_gen._raycast_kernels",
                  "Compiled G-buffer kernel, called through ctypes by data_gen._raycast_native.")

/* The shared object of tctorch.core.kernels: this unit exports the ISA queries and the module
   init; reproject_<variant>.c the kernels. */
#include "library.h"

TC_LIBRARY_MODULE(_kernels, "tctorch.core._kernels",
                  "Compiled reprojection and cache kernels, called through ctypes by tctorch.core.kernels.")

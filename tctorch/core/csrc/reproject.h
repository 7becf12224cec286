/* The reprojection and cache kernels of tctorch.core.kernels for one ISA variant, float32 and
   float64: a translation unit defines TC_ISA (see isa.h) and includes this file. The kernels
   (reproject_body.h; shadows_body.h: the nearest-sample selection of pixel-correct shadows) are
   written once over these macros:
     T_           the float type;  SUF(name)  name_<f32|f64>_<variant> (the exported symbols)
     FLOOR_, FABS_, COPYSIGN_  the math functions of T_;  MAXV_  the largest finite T_
     FASTWIN_     the vector width (in floats) of the window reads of the taps: 16 (float32, AVX-512),
                  8 (float32, AVX2), 0 where they are not compiled (float64, baseline) */
#include "isa.h"

#if TC_ISA_BUILT
#include <float.h>
#include <math.h>
#include <stdint.h>
#if TC_ISA >= TC_ISA_AVX512
#include <immintrin.h>
#define HAVE_WIN 16 /* window reads of the taps (see take_*) */
#elif TC_ISA == TC_ISA_AVX2
#include <immintrin.h>
#define HAVE_WIN 8
#else
#define HAVE_WIN 0
#endif

#include "isa_begin.h"

#define CH 64 /* pixels per chunk: the stage arrays stay in L1 */

#define T_ float
#define SUF(name) TC_FN(TC_CAT2(name, f32))
#define FLOOR_ floorf
#define FABS_ fabsf
#define COPYSIGN_ copysignf
#define MAXV_ FLT_MAX
#define FASTWIN_ HAVE_WIN
#include "reproject_body.h"
#include "shadows_body.h"
#undef T_
#undef SUF
#undef FLOOR_
#undef FABS_
#undef COPYSIGN_
#undef MAXV_
#undef FASTWIN_

#define T_ double
#define SUF(name) TC_FN(TC_CAT2(name, f64))
#define FLOOR_ floor
#define FABS_ fabs
#define COPYSIGN_ copysign
#define MAXV_ DBL_MAX
#define FASTWIN_ 0
#include "reproject_body.h"
#include "shadows_body.h"

#include "isa_end.h"
#else
typedef int tc_variant_not_built; /* not this architecture's: an empty (ISO C: non-empty) unit */
#endif

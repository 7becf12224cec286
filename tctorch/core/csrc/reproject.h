/* The reprojection and cache kernels of tctorch.core.kernels for one ISA variant, float32 and
   float64, with the joint bilateral upsampling kernel: a translation unit defines TC_ISA (see
   isa.h) and includes this file. The kernels (reproject_body.h; shadows_body.h: the nearest-sample
   selection of pixel-correct shadows; upsample_body.h; ssao_body.h: the SSAO sampling loop; prepare_body.h: its frame preparation;
   tssao_body.h: temporal SSAO's invalidation loop and convergence filter; lod_body.h: the LOD
   dissolve's combination pass; supersample_body.h: the amortized supersampler's tent reconstruction,
   chain step and repair; decide_body.h: the frame pipeline's per-pixel decision and the identity
   fetch) are
   written once over these macros:
     T_           the float type;  SUF(name)  name_<f32|f64>_<variant> (the exported symbols)
     FLOOR_, FABS_, COPYSIGN_, EXP_, FMA_  the math functions of T_ (EXPV_: an exp that vectorizes);  MAXV_  the largest finite T_
     FASTWIN_     the vector width (in floats) of the window reads of the taps: 16 (float32, AVX-512),
                  8 (float32, AVX2), 0 where they are not compiled (float64, baseline) */
#include "isa.h"

#if TC_ISA_BUILT
#include <float.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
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

/* exp(x) for x in [log(FLT_MIN) + 1, 0] in float arithmetic that vectorizes (Cephes' expf: x = n
   ln 2 + r, |r| <= ln 2 / 2, a degree-6 polynomial in r, 2^n from the exponent bits; within 2 ulp of
   expf; exp(0) = 1 exactly) */
static inline float TC_FN(tc_expf)(float x) {
    float nf = (x * 1.44269504088896341f + 12582912.0f) - 12582912.0f; /* round to nearest */
    float r = x - nf * 0.693359375f;
    r = r - nf * -2.12194440e-4f;
    float p = 1.9875691500e-4f;
    p = p * r + 1.3981999507e-3f;
    p = p * r + 8.3334519073e-3f;
    p = p * r + 4.1665795894e-2f;
    p = p * r + 1.6666665459e-1f;
    p = p * r + 5.0000001201e-1f;
    p = p * r * r + r + 1.0f;
    int32_t bits = ((int32_t)nf + 127) << 23;
    float scale;
    __builtin_memcpy(&scale, &bits, sizeof scale);
    return p * scale;
}

#define T_ float
#define SUF(name) TC_FN(TC_CAT2(name, f32))
#define FLOOR_ floorf
#define FABS_ fabsf
#define COPYSIGN_ copysignf
#define MAXV_ FLT_MAX
#define FASTWIN_ HAVE_WIN
#define EXP_ expf
#define EXPV_ TC_FN(tc_expf)
#define FMA_ fmaf
#include "reproject_body.h"
#include "shadows_body.h"
#include "upsample_body.h"
#include "ssao_body.h"
#include "prepare_body.h"
#include "tssao_body.h"
#include "lod_body.h"
#include "supersample_body.h"
#include "decide_body.h"
#undef T_
#undef SUF
#undef FLOOR_
#undef FABS_
#undef COPYSIGN_
#undef MAXV_
#undef FASTWIN_
#undef EXP_
#undef EXPV_
#undef FMA_

#define T_ double
#define SUF(name) TC_FN(TC_CAT2(name, f64))
#define FLOOR_ floor
#define FABS_ fabs
#define COPYSIGN_ copysign
#define MAXV_ DBL_MAX
#define FASTWIN_ 0
#define EXP_ exp
#define EXPV_ exp
#define FMA_ fma
#include "reproject_body.h"
#include "shadows_body.h"
#include "upsample_body.h"
#include "ssao_body.h"
#include "prepare_body.h"
#include "tssao_body.h"
#include "lod_body.h"
#include "supersample_body.h"
#include "decide_body.h"

#include "isa_end.h"
#else
typedef int tc_variant_not_built; /* not this architecture's: an empty (ISO C: non-empty) unit */
#endif

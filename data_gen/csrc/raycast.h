/* The G-buffer kernel of data_gen._raycast_native for one ISA variant, float32 and float64
   layers: a translation unit defines TC_ISA (see tctorch/core/csrc/isa.h) and includes this file.
   The kernel (raycast_body.h) is written once over these macros:
     OUT_         the type of the float layers;  SUF(name)  name_<f32|f64>_<variant>
     POS_(e, b, c)  a position coordinate c: ray offset e + origin b + the eye (as numpy)
     STREAM_(d, b)  a 32-byte streaming store of an aligned block buffer (AVX2 and up) */
#include "isa.h"

#if TC_ISA_BUILT
#include <math.h>
#include <stdint.h>
#if TC_ISA >= TC_ISA_AVX2
#include <immintrin.h>
#endif

#include "isa_begin.h"

#define REC 16      /* floats per triangle record (data_gen.raycast._record_table) */
#define MOV 45      /* floats per moving object (MOV_FLOATS) */
#define PREFETCH 64 /* rays of the next block whose triangle records are prefetched (ray_SUF: rays ahead) */
#define CH 64       /* rays per block: the block's planes stay in L1 */

static inline void put_i32(int32_t* restrict dst, const int32_t* restrict buf, int n) {
#if TC_ISA >= TC_ISA_AVX2
    if (n == CH && ((uintptr_t)dst & 31) == 0) {
        for (int t = 0; t < CH; t += 8) _mm256_stream_si256((__m256i*)(dst + t), _mm256_load_si256((const __m256i*)(buf + t)));
        return;
    }
#endif
    for (int t = 0; t < n; ++t) dst[t] = buf[t];
}
static inline void put_u8(uint8_t* restrict dst, const uint8_t* restrict buf, int n) {
#if TC_ISA >= TC_ISA_AVX2
    if (n == CH && ((uintptr_t)dst & 31) == 0) {
        for (int t = 0; t < CH; t += 32) _mm256_stream_si256((__m256i*)(dst + t), _mm256_load_si256((const __m256i*)(buf + t)));
        return;
    }
#endif
    for (int t = 0; t < n; ++t) dst[t] = buf[t];
}

typedef struct {
    int64_t m, stride;            /* rays in the chunk; elements between two planes of a layer */
    const float* dp;              /* (3, m) directions */
    const float* base;            /* (3,) eye, or (3, m) origins when base_planar */
    int32_t base_planar;
    const float *t, *u, *v;
    const int32_t *prim, *owner;  /* owner: (m,) moving index or -1; NULL: none in the chunk */
    const float *rec, *albedo_tab, *mov;
    const int64_t* tri_offset;    /* first global triangle per moving index */
    const double* centre;         /* (K, 3) rest-frame centres of the moving objects */
    float pm[9], pc[3], org32[3];
    double org64[3];
    int32_t ortho, skip[2], ortho2[2];
    float m2[2][9], c2[2][3];
    float prev_depth_min, tiny_normal;
    uint8_t* hit;                 /* outputs at the chunk start, NULL when not wanted */
    int32_t *object_id, *primitive_id;
    void *depth, *distance, *position, *normal, *gnormal, *albedo, *bary, *oc, *motion[2], *prev_depth;
} Args;

#define OUT_ float
#define SUF(name) TC_FN(TC_CAT2(name, f32))
#define POS_(e, b, c) ((e) + ((b) + og32_##c)) /* float32 positions: as numpy, eye + origin first */
#define STREAM_(d, b) _mm256_stream_ps((d), _mm256_load_ps(b))
#include "raycast_body.h"
#undef OUT_
#undef SUF
#undef POS_
#undef STREAM_

#define OUT_ double
#define SUF(name) TC_FN(TC_CAT2(name, f64))
#define POS_(e, b, c) ((double)(e) + ((double)(b) + og64_##c))
#define STREAM_(d, b) _mm256_stream_pd((d), _mm256_load_pd(b))
#include "raycast_body.h"

/* Camera ray directions of pixels start .. start+m-1: out (3, m) = rot d0 + shift, d0 (3, N)
   planar, summed in the order of data_gen.raycast._lin3. */
void TC_FN(camera_directions)(const float* restrict d0, int64_t N, int64_t start, int64_t m,
                              const float* restrict rot, const float* restrict shift, float* restrict out) {
    const float* x = d0 + start;
    const float* y = d0 + N + start;
    const float* z = d0 + 2 * N + start;
    for (int c = 0; c < 3; ++c) {
        const float r0 = rot[3 * c], r1 = rot[3 * c + 1], r2 = rot[3 * c + 2], s = shift[c];
        float* o = out + c * m;
        for (int64_t i = 0; i < m; ++i) o[i] = ((x[i] * r0 + y[i] * r1) + z[i] * r2) + s;
    }
}

#include "isa_end.h"
#else
typedef int tc_variant_not_built; /* not this architecture's: an empty (ISO C: non-empty) unit */
#endif

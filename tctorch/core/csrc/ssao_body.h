/* The SSAO sampling loop of tctorch/techniques/ssao.py (occluded, with surface_depth inlined), one pass
   over the hit pixels instead of ~40 tensor passes per sample and step; included by reproject.h once
   per float type (its macros). The torch code is the reference: this follows it operation by
   operation, in the same float type and order, so the occluded counts are the same bits.

   Per hit pixel p of batch b (per-pixel lists of N entries, channel first, as SSAOFrame holds them):
   for each sample k and step m = 1..steps, with the offsets (kx, ky, kz) = kern[k] * m / steps
   (double, as Python computes them, then rounded to T_ as torch rounds a scalar alpha):
     h = hp + kx hb[0] + ky hb[1] + kz hb[2]   (fused: three fma, as torch's add with alpha when its
                                                CPU kernels use FMA; else each product rounded)
     (u, v) = (h0, h1) / max(h2, tiny) (orthographic: (h0, h1)), clamped into the padded image and
     truncated to the pixel q = b PHW + v (W + 2) + u of the planes (m0, m1, m2, d);
     mh = m0 h0 + m1 h1 + m2 h2;
     perspective: found = h2 > 0 & d < 0 & mh < 0, z = h2 d / min(mh, -tiny), hq = z / h2 (c + kz) - c;
     orthographic: found = m2 < -grazing, z = h2 + (d - mh) / min(m2, -grazing), hq = (z - h2) n_z + kz;
     the sample is occluded when some step has found & h2 - z > bias + eps h2 & hq < reach.
   count = the occluded samples. A coordinate that is NaN (the torch path's index then lies outside
   the planes and it raises) makes the call return 1; the Python side then runs the torch path.

   Order of work: a task is a tile of SSAO_TILE x SSAO_TILE image pixels of one batch element (the
   hit pixels' list is in row-major order, so each tile row is a run of list entries, found by binary
   search), copied into block arrays; every sample and step then runs over the block in three short
   loops: the step points and their pixels (vectorized), the plane reads (the planes interleaved, one
   16- or 32-byte read per lookup; AVX2 float32: eight reads and a transpose), and the tests
   (vectorized). Square tiles keep the pixels a tile's samples read (its neighbourhood of about the
   radius) in the L2 cache, where runs of one image row would not. */

#ifndef SSAO_TILE
#define SSAO_TILE 16 /* tile side, pixels (tctorch.core.kernels.SSAO_TILE) */
#define SSAO_BLOCK (SSAO_TILE * SSAO_TILE)
/* first position in the sorted idx[0, n) holding a value >= key */
static inline int64_t ssao_lower_bound(const int64_t* restrict idx, int64_t n, int64_t key) {
    int64_t lo = 0, hi = n;
    while (lo < hi) {
        const int64_t mid = lo + (hi - lo) / 2;
        if (idx[mid] < key) lo = mid + 1;
        else hi = mid;
    }
    return lo;
}
#endif

/* surface_depth's pixel of the point h = (h0, h1, h2) in homogeneous pixels: (u, v) = (h0, h1) / max(h2,
   tiny) (orthographic: (h0, h1)), clamped into the padded image ([0, ulim] x [0, vlim]) and truncated,
   q = v rowlen + u + boff; a NaN coordinate (the torch path's index then lies outside the planes) sets
   *nan and gives pixel boff. Shared with tssao_body.h. */
static inline __attribute__((always_inline)) int32_t SUF(ssao_pixel)(const int ortho, T_ h0, T_ h1, T_ h2, T_ ulim,
                                                                     T_ vlim, int32_t rowlen, int32_t boff, int* nan) {
    const T_ tiny = sizeof(T_) == 4 ? (T_)FLT_MIN : (T_)DBL_MIN, one = 1, zero = 0;
    T_ u = h0, v = h1;
    if (!ortho) {
        const T_ inv = one / (h2 < tiny ? tiny : h2); /* clamp(min=tiny) keeps a NaN */
        u = h0 * inv;
        v = h1 * inv;
    }
    u = u < zero ? zero : u;
    u = u > ulim ? ulim : u;
    v = v < zero ? zero : v;
    v = v > vlim ? vlim : v;
    *nan = (u != u) | (v != v);
    return (int32_t)(*nan ? zero : v) * rowlen + (int32_t)(*nan ? zero : u) + boff;
}

typedef struct {
    T_ x[3][SSAO_BLOCK];  /* h(P) */
    T_ e[9][SSAO_BLOCK];  /* A basis[r][c] at 3 r + c */
    T_ c[SSAO_BLOCK];     /* n . P */
    T_ nz[SSAO_BLOCK];    /* n_z (orthographic) */
    T_ h[3][SSAO_BLOCK];  /* the step's point */
    T_ g[4][SSAO_BLOCK];  /* the planes read at its pixel */
    int32_t q[SSAO_BLOCK];
    int32_t occ[SSAO_BLOCK];
    T_ cnt[SSAO_BLOCK];
    int64_t pos[SSAO_BLOCK];
} SUF(SsaoBlock);

/* the planes (m0, m1, m2, d) at the block's pixels q into g (SoA) */
static inline void SUF(ssao_gather)(SUF(SsaoBlock)* restrict s, int n, const T_* restrict pl) {
    int p = 0;
#if HAVE_WIN >= 8
    if (sizeof(T_) == 4) {
        const float* restrict pf = (const float*)pl;
        float* restrict g0 = (float*)s->g[0];
        float* restrict g1 = (float*)s->g[1];
        float* restrict g2 = (float*)s->g[2];
        float* restrict g3 = (float*)s->g[3];
        for (; p + 8 <= n; p += 8) {
            const int32_t* q = s->q + p;
            __m256 r0 = _mm256_castps128_ps256(_mm_loadu_ps(pf + 4 * (int64_t)q[0]));
            __m256 r1 = _mm256_castps128_ps256(_mm_loadu_ps(pf + 4 * (int64_t)q[1]));
            __m256 r2 = _mm256_castps128_ps256(_mm_loadu_ps(pf + 4 * (int64_t)q[2]));
            __m256 r3 = _mm256_castps128_ps256(_mm_loadu_ps(pf + 4 * (int64_t)q[3]));
            r0 = _mm256_insertf128_ps(r0, _mm_loadu_ps(pf + 4 * (int64_t)q[4]), 1);
            r1 = _mm256_insertf128_ps(r1, _mm_loadu_ps(pf + 4 * (int64_t)q[5]), 1);
            r2 = _mm256_insertf128_ps(r2, _mm_loadu_ps(pf + 4 * (int64_t)q[6]), 1);
            r3 = _mm256_insertf128_ps(r3, _mm_loadu_ps(pf + 4 * (int64_t)q[7]), 1);
            const __m256d t0 = _mm256_castps_pd(_mm256_unpacklo_ps(r0, r1));
            const __m256d t1 = _mm256_castps_pd(_mm256_unpackhi_ps(r0, r1));
            const __m256d t2 = _mm256_castps_pd(_mm256_unpacklo_ps(r2, r3));
            const __m256d t3 = _mm256_castps_pd(_mm256_unpackhi_ps(r2, r3));
            _mm256_storeu_ps(g0 + p, _mm256_castpd_ps(_mm256_unpacklo_pd(t0, t2)));
            _mm256_storeu_ps(g1 + p, _mm256_castpd_ps(_mm256_unpackhi_pd(t0, t2)));
            _mm256_storeu_ps(g2 + p, _mm256_castpd_ps(_mm256_unpacklo_pd(t1, t3)));
            _mm256_storeu_ps(g3 + p, _mm256_castpd_ps(_mm256_unpackhi_pd(t1, t3)));
        }
    }
#endif
    for (; p < n; ++p) {
        const T_* restrict v = pl + 4 * (int64_t)s->q[p];
        s->g[0][p] = v[0];
        s->g[1][p] = v[1];
        s->g[2][p] = v[2];
        s->g[3][p] = v[3];
    }
}

/* one step (k, m) over the block: occ |= the step's test */
static inline __attribute__((always_inline)) int SUF(ssao_step)(
    SUF(SsaoBlock)* restrict s, int n, const int ortho, const int fused, T_ kx, T_ ky, T_ kz, const T_* restrict pl,
    int32_t boff, int32_t rowlen, T_ ulim, T_ vlim, T_ bias, T_ reach, T_ eps, T_ grazing) {
    const T_ tiny = sizeof(T_) == 4 ? (T_)FLT_MIN : (T_)DBL_MIN, zero = 0;
    int bad = 0;
    for (int p = 0; p < n; ++p) {
        T_ h0, h1, h2;
        if (fused) {
            h0 = FMA_(s->e[6][p], kz, FMA_(s->e[3][p], ky, FMA_(s->e[0][p], kx, s->x[0][p])));
            h1 = FMA_(s->e[7][p], kz, FMA_(s->e[4][p], ky, FMA_(s->e[1][p], kx, s->x[1][p])));
            h2 = FMA_(s->e[8][p], kz, FMA_(s->e[5][p], ky, FMA_(s->e[2][p], kx, s->x[2][p])));
        } else {
            h0 = ((s->x[0][p] + kx * s->e[0][p]) + ky * s->e[3][p]) + kz * s->e[6][p];
            h1 = ((s->x[1][p] + kx * s->e[1][p]) + ky * s->e[4][p]) + kz * s->e[7][p];
            h2 = ((s->x[2][p] + kx * s->e[2][p]) + ky * s->e[5][p]) + kz * s->e[8][p];
        }
        int nan;
        s->q[p] = SUF(ssao_pixel)(ortho, h0, h1, h2, ulim, vlim, rowlen, boff, &nan);
        bad |= nan;
        s->h[0][p] = h0;
        s->h[1][p] = h1;
        s->h[2][p] = h2;
    }
    SUF(ssao_gather)(s, n, pl);
    for (int p = 0; p < n; ++p) {
        const T_ h0 = s->h[0][p], h1 = s->h[1][p], h2 = s->h[2][p];
        const T_ q0 = s->g[0][p], q1 = s->g[1][p], q2 = s->g[2][p], dq = s->g[3][p];
        const T_ mh = (q0 * h0 + q1 * h1) + q2 * h2;
        int found;
        T_ hq, z;
        if (ortho) {
            found = q2 < -grazing;
            z = h2 + (dq - mh) / (q2 > -grazing ? -grazing : q2);
            hq = (z - h2) * s->nz[p] + kz;
        } else {
            found = (h2 > zero) & (dq < zero) & (mh < zero);
            z = h2 * dq / (mh > -tiny ? -tiny : mh);
            const T_ c = s->c[p];
            hq = z / h2 * (c + kz) - c;
        }
        s->occ[p] |= found & (h2 - z > h2 * eps + bias) & (hq < reach);
    }
    return bad;
}

static inline __attribute__((always_inline)) int SUF(ssao_block)(
    SUF(SsaoBlock)* restrict s, const int ortho, const int fused, int n, int64_t K, int64_t steps,
    const double* restrict kern, const T_* restrict pl, int32_t boff, int32_t rowlen, T_ ulim, T_ vlim, T_ bias,
    T_ reach, T_ eps, T_ grazing) {
    int bad = 0;
    for (int p = 0; p < n; ++p) s->cnt[p] = 0;
    for (int64_t k = 0; k < K; ++k) {
        for (int p = 0; p < n; ++p) s->occ[p] = 0;
        for (int64_t m = 1; m <= steps; ++m) {
            /* x * m / steps in double, as the Python loop computes the offsets */
            const T_ kx = (T_)(kern[3 * k] * (double)m / (double)steps);
            const T_ ky = (T_)(kern[3 * k + 1] * (double)m / (double)steps);
            const T_ kz = (T_)(kern[3 * k + 2] * (double)m / (double)steps);
            bad |= SUF(ssao_step)(s, n, ortho, fused, kx, ky, kz, pl, boff, rowlen, ulim, vlim, bias, reach, eps,
                                  grazing);
        }
        for (int p = 0; p < n; ++p) s->cnt[p] += (T_)s->occ[p];
    }
    return bad;
}

/* Fill count (B, N) at the hit pixels of the tasks [r0, r1) (task t: tile t % (TY TX) of batch element
   t / (TY TX), TY = ceil(H / SSAO_TILE), TX = ceil(W / SSAO_TILE)); padding entries are not written.
   index (B, N) the flat pixel i W + j of each entry, increasing over the valid entries (valid (B, N)
   uint8: a run of 1 then 0); hp (3, B, N) h(P); hb (3, 3, B, N) A basis; nz (B, N) the normal's view z
   (orthographic; may be NULL otherwise); cpl (B, N) n . P; planes (B (H + 2) (W + 2), 4) interleaved
   (m0, m1, m2, d); kern (K, 3) float64, the unit offsets times R. Returns 1 when a coordinate was NaN
   (count then incomplete), -1 when the block memory could not be allocated, else 0. */
int SUF(ssao_occluded)(int64_t B, int64_t N, int64_t H, int64_t W, int64_t K, int64_t steps, int ortho, int fused,
                       const int64_t* restrict index, const uint8_t* restrict valid, const T_* restrict hp,
                       const T_* restrict hb, const T_* restrict nz, const T_* restrict cpl,
                       const T_* restrict planes, const double* restrict kern, double bias_d, double reach_d,
                       double eps_d, double grazing_d, T_* restrict count, int64_t r0, int64_t r1) {
    const int64_t BN = B * N, PHW = (H + 2) * (W + 2);
    const int64_t TY = (H + SSAO_TILE - 1) / SSAO_TILE, TX = (W + SSAO_TILE - 1) / SSAO_TILE;
    const T_ bias = (T_)bias_d, reach = (T_)reach_d, eps = (T_)eps_d, grazing = (T_)grazing_d;
    /* the torch path clamps (u, v) to [0, W + 1.5] x [0, H + 1.5] */
    const T_ ulim = (T_)((double)W + 1.5), vlim = (T_)((double)H + 1.5);
    SUF(SsaoBlock)* s = (SUF(SsaoBlock)*)aligned_alloc(64, (sizeof(SUF(SsaoBlock)) + 63) / 64 * 64);
    if (!s) return -1;
    int bad = 0;
    int64_t nv_b = -1, nv = 0;
    for (int64_t t = r0; t < r1; ++t) {
        const int64_t b = t / (TY * TX), tile = t % (TY * TX);
        const int64_t i0 = tile / TX * SSAO_TILE, j0 = tile % TX * SSAO_TILE;
        const int64_t i1 = i0 + SSAO_TILE < H ? i0 + SSAO_TILE : H, j1 = j0 + SSAO_TILE < W ? j0 + SSAO_TILE : W;
        const int64_t* restrict ib = index + b * N;
        if (b != nv_b) { /* the valid entries of batch element b: the first run of valid */
            int64_t lo = 0, hi = N;
            while (lo < hi) {
                const int64_t mid = lo + (hi - lo) / 2;
                if (valid[b * N + mid]) lo = mid + 1;
                else hi = mid;
            }
            nv_b = b;
            nv = lo;
        }
        int n = 0;
        for (int64_t i = i0; i < i1; ++i) {
            const int64_t a = ssao_lower_bound(ib, nv, i * W + j0);
            const int64_t e = a + ssao_lower_bound(ib + a, nv - a, i * W + j1);
            for (int64_t p = a; p < e; ++p) s->pos[n++] = p;
            /* the next tile of the tile row reads this row's next entries: fetch their lines of the 14
               lists now, while this tile samples (each row's run is another place in every list, too
               many streams for the hardware prefetcher) */
            if (e < nv)
                for (int64_t l = 0; l < SSAO_TILE * (int64_t)sizeof(T_); l += 64) {
                    const int64_t o = b * N + e + l / (int64_t)sizeof(T_);
                    for (int c = 0; c < 3; ++c) __builtin_prefetch(hp + c * BN + o);
                    for (int c = 0; c < 9; ++c) __builtin_prefetch(hb + c * BN + o);
                    __builtin_prefetch(cpl + o);
                    if (nz) __builtin_prefetch(nz + o);
                    __builtin_prefetch(count + o, 1);
                }
        }
        if (!n) continue;
        for (int p = 0; p < n; ++p) {
            const int64_t o = b * N + s->pos[p];
            for (int c = 0; c < 3; ++c) s->x[c][p] = hp[c * BN + o];
            for (int c = 0; c < 9; ++c) s->e[c][p] = hb[c * BN + o];
            s->c[p] = cpl[o];
            s->nz[p] = nz ? nz[o] : (T_)0;
        }
        const int32_t boff = (int32_t)(b * PHW), rowlen = (int32_t)(W + 2);
        /* the four specialisations (projection x rounding), each with its branches folded */
#define SSAO_BLOCK_CALL(o, f) \
    SUF(ssao_block)(s, o, f, n, K, steps, kern, planes, boff, rowlen, ulim, vlim, bias, reach, eps, grazing)
        bad |= ortho ? (fused ? SSAO_BLOCK_CALL(1, 1) : SSAO_BLOCK_CALL(1, 0))
                     : (fused ? SSAO_BLOCK_CALL(0, 1) : SSAO_BLOCK_CALL(0, 0));
#undef SSAO_BLOCK_CALL
        for (int p = 0; p < n; ++p) count[b * N + s->pos[p]] = s->cnt[p];
    }
    free(s);
    return bad;
}

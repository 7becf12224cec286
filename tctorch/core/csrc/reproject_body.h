/* The kernels of reproject.h, included once per float type (see there for the macros). */

/* Mirrors tctorch/core/reproject.py and ReprojectionCache operation by operation (see there for the
   meaning of every test). Compiled with -ffp-contract=off so that no multiply-add is fused and
   the results agree with the torch code. The pixels of a row are processed in chunks of CH,
   stage by stage, in short branch-free loops that the compiler vectorizes (gathers included);
   full chunks are compiled with a constant trip count (chunk_taps_full, cache_chunk_full). */

typedef struct {
    int64_t B, H, W, PH, PW, K;
    const T_ *motion, *ze, *ncur; const int32_t* idcur; const uint8_t* hcur;
    const T_ *pz, *pslope, *pn; const int32_t* pid; const uint8_t* phit;
    int outside; T_ tol, slope_scale, cosmin, thresh, occmax;
    int identity;              /* static frame: the tap is the pixel itself, no slope term */
    int slope_hit;             /* pslope's sign bit is set where the previous frame missed (the
                                  general path then reads the taps' hits from it, not from phit) */
    /* this frame's layers for the next frame (cache_step only; NULL: not written): copies of the
       layers the cache does not hold by reference, and the slope map of cur_depth */
    const T_* cur_depth; const uint8_t* cur_hit;
    T_ *st_depth, *st_normal, *st_slope; int32_t* st_id; uint8_t* st_hit;
    int st_slope_hit;          /* st_slope carries !cur_hit in its sign bit (as slope_hit reads it) */
    /* the taps cache_step computes, published for other techniques of the frame (NULL: not
       written): the outputs of SUF(taps), index (B, K, H, W), weight (B, K, H, W), valid (B, H, W),
       coords (B, 2, H, W) */
    int64_t* ex_index; T_* ex_weight; uint8_t* ex_valid; T_* ex_coords;
    int identity_slope;        /* with identity: a still pair whose jitter changed (each pixel sees its
                                  surface up to a pixel away): the depth test adds the slope allowance
                                  of the general taps at zero motion (pslope: the previous slope map) */
} SUF(Args);

typedef struct { int32_t q[4][CH]; T_ w[4][CH]; int32_t v[CH]; T_ qx[CH], qy[CH]; } SUF(Chunk);

/* Chunks per group: the passes that fetch through the taps (the cache step's blend, the lookup,
   fetch_blend on shared taps) make (or read) a group's taps before its fetches, so that each stage streams about half of the ~40 planes
   a chunk touches (the hardware prefetchers follow fewer streams than that at once); the group's
   taps stay in L1 / L2. (The taps kernel alone, whose second stage is the export's streaming
   stores, measured slower grouped.) */
#ifndef CSG
#define CSG 8
#endif

/* scale * (one-sided-min |dz/dx| + |dz/dy|) of z (H, W) at row i, columns j0 .. j0+n-1; a
   neighbour counts if finite and of the same id (ids may be NULL); an extremum has no slope */
static inline T_ SUF(axis_slope)(T_ c, T_ f, T_ b, T_ pen_f, T_ pen_b) {
    /* pen_f / pen_b: 0 where the neighbour may count, inf where not (float masks: vectorizable).
       af, ab = |difference| where it counts and is finite, else inf; m = inf iff neither counts */
    const T_ inf = (T_)INFINITY;
    T_ df = f - c, db = c - b;
    T_ af = FABS_(df), ab = FABS_(db);
    af = af <= MAXV_ ? af : inf; af = af > pen_f ? af : pen_f;
    ab = ab <= MAXV_ ? ab : inf; ab = ab > pen_b ? ab : pen_b;
    T_ m = af < ab ? af : ab, mx = af < ab ? ab : af;
    int opp = ((df > 0) & (db < 0)) | ((df < 0) & (db > 0));  /* an extremum when both count */
    T_ r = m == inf ? 0 : m;
    return (opp & (mx < inf)) ? 0 : r;
}

/* one pixel of a row (the general form: also the image's first and last columns) */
static inline T_ SUF(slope_px)(const T_* restrict r, const int32_t* restrict ri, int64_t W, int64_t j, int64_t ju,
                              int64_t jd, int hu, int hd, T_ scale) {
    const T_ inf = (T_)INFINITY;
    int64_t jr = j + 1 < W ? j + 1 : j, jl = j > 0 ? j - 1 : j;
    int ur = j + 1 < W, ul = j > 0, uu = hu, ud = hd;
    if (ri) { int32_t ci = ri[j]; ur &= ri[jr] == ci; ul &= ri[jl] == ci; uu &= ri[j + ju] == ci; ud &= ri[j + jd] == ci; }
    T_ c = r[j];
    T_ ax = SUF(axis_slope)(c, r[jr], r[jl], ur ? 0 : inf, ul ? 0 : inf);
    T_ ay = SUF(axis_slope)(c, r[j + jd], r[j + ju], ud ? 0 : inf, uu ? 0 : inf);
    return scale * (ax + ay);
}

/* out[t] = the slope of pixel (i, j0 + t), t < n; with hit (this chunk's hits, may be NULL) the
   sign bit of out carries !hit (the slope itself is >= +0, so |out| is the slope, bit for bit).
   The interior columns (both horizontal neighbours exist) are one branch-free loop of
   contiguous loads; the first and last columns take the general form. */
static void SUF(slope_row)(const T_* restrict z, const int32_t* restrict ids, int64_t H, int64_t W, int64_t i,
                          int64_t j0, int n, T_ scale, const uint8_t* restrict hit, T_* restrict out) {
    const T_ inf = (T_)INFINITY;
    const T_* r = z + i * W;
    const int64_t ju = i > 0 ? -W : 0, jd = i + 1 < H ? W : 0;
    const int hu = i > 0, hd = i + 1 < H;
    const T_ pu = hu ? 0 : inf, pd = hd ? 0 : inf;
    const int32_t* ri = ids ? ids + i * W : 0;
    int t0 = 0, t1 = n;
    if (n > 0 && j0 == 0) { out[0] = SUF(slope_px)(r, ri, W, 0, ju, jd, hu, hd, scale); t0 = 1; }
    if (t1 > t0 && j0 + n == W) { out[n - 1] = SUF(slope_px)(r, ri, W, W - 1, ju, jd, hu, hd, scale); t1 = n - 1; }
    const T_* restrict rc = r + j0;
    const T_* restrict rup = rc + ju;
    const T_* restrict rdn = rc + jd;
    if (ri) {
        const int32_t* restrict ic = ri + j0;
        const int32_t* restrict iup = ic + ju;
        const int32_t* restrict idn = ic + jd;
        for (int t = t0; t < t1; ++t) {
            int32_t ci = ic[t];
            T_ pr = ic[t + 1] == ci ? 0 : inf, pl = ic[t - 1] == ci ? 0 : inf;
            T_ puu = iup[t] == ci ? pu : inf, pdd = idn[t] == ci ? pd : inf;
            T_ c = rc[t];
            T_ ax = SUF(axis_slope)(c, rc[t + 1], rc[t - 1], pr, pl);
            T_ ay = SUF(axis_slope)(c, rdn[t], rup[t], pdd, puu);
            out[t] = scale * (ax + ay);
        }
    } else {
        for (int t = t0; t < t1; ++t) {
            T_ c = rc[t];
            T_ ax = SUF(axis_slope)(c, rc[t + 1], rc[t - 1], 0, 0);
            T_ ay = SUF(axis_slope)(c, rdn[t], rup[t], pd, pu);
            out[t] = scale * (ax + ay);
        }
    }
    if (hit) for (int t = 0; t < n; ++t) out[t] = COPYSIGN_(out[t], hit[t] ? (T_)1 : (T_)-1);
}

void SUF(slope_map)(int64_t B, int64_t H, int64_t W, const T_* z, const int32_t* ids, const uint8_t* hit,
                   double scale_d, T_* out, int64_t r0, int64_t r1) {
    const T_ scale = (T_)scale_d;
    for (int64_t bi = r0; bi < r1; ++bi) {  /* rows r0 .. r1-1 of the B*H rows */
        int64_t b = bi / H, i = bi % H;
        for (int64_t j0 = 0; j0 < W; j0 += CH) {
            int n = (int)(W - j0 < CH ? W - j0 : CH);
            SUF(slope_row)(z + b * H * W, ids ? ids + b * H * W : 0, H, W, i, j0, n, scale,
                          hit ? hit + b * H * W + i * W + j0 : 0, out + b * H * W + i * W + j0);
        }
    }
}

/* dst[0 .. n-1] = src: a chunk of an output plane. A full chunk on a 64-byte boundary is written
   with streaming stores (float32, AVX-512): the frame's outputs are far larger than the caches
   and are read again only at the next frame, so they skip the read-for-ownership of a plain store
   (float32, AVX2 and AVX-512).
   cache_step ends with a store fence, before its results are used. */
static inline void SUF(put)(T_* restrict dst, const T_* restrict src, int n) {
#if FASTWIN_ == 16
    if (n == CH && ((uintptr_t)dst & 63) == 0) {
        for (int t = 0; t < CH; t += 16) _mm512_stream_ps(dst + t, _mm512_loadu_ps(src + t));
        return;
    }
#elif FASTWIN_ == 8
    if (n == CH && ((uintptr_t)dst & 63) == 0) {
        for (int t = 0; t < CH; t += 8) _mm256_stream_ps(dst + t, _mm256_loadu_ps(src + t));
        return;
    }
#endif
    for (int t = 0; t < n; ++t) dst[t] = src[t];
}

/* prefetch the CH elements (of elem bytes) at base + off; base may be NULL (a layer not read) */
static inline void SUF(pf_chunk)(const void* base, int64_t off, int elem) {
    if (!base) return;
    const char* p = (const char*)base + off * elem;
    for (int l = 0; l < CH * elem; l += 64) __builtin_prefetch(p + l, 0, 3);
}

/* Reading a previous-frame plane at the taps q[0 .. n-1] of a chunk. Neighbouring pixels mostly
   read neighbouring previous pixels, so (float32) the taps of a group of WG pixels (one vector:
   16 on AVX-512, 8 on AVX2) usually lie within WN = 2 WG consecutive elements: two vector loads
   and a permute (AVX2: two permutes and a blend) then replace a WG-element gather. The same
   elements are read either way (a group whose taps spread wider is gathered). */
#undef WG
#undef WN
#if FASTWIN_
#define WG FASTWIN_  /* pixels per window group */
#else
#define WG 16
#endif
#define WN (2 * WG)  /* elements per window */
/* Prefetch distances (elements): a frame streams ~25 planes at once, more than the hardware
   prefetchers follow; the previous planes are read about where this chunk's taps read now plus
   two chunks, the current ones one chunk ahead */
#define PF_PREV (2 * CH)
#define PF_CUR CH
typedef struct { int32_t base[CH / WG]; int32_t fit[CH / WG]; } SUF(Win);

#if FASTWIN_ == 8
/* the horizontal minimum of 8 int32 */
static inline int32_t SUF(hmin8)(__m256i v) {
    __m128i m = _mm_min_epi32(_mm256_castsi256_si128(v), _mm256_extracti128_si256(v, 1));
    m = _mm_min_epi32(m, _mm_shuffle_epi32(m, _MM_SHUFFLE(1, 0, 3, 2)));
    m = _mm_min_epi32(m, _mm_shuffle_epi32(m, _MM_SHUFFLE(2, 3, 0, 1)));
    return _mm_cvtsi128_si32(m);
}

/* the elements base[rel[t]], rel[t] in 0 .. 15: the two halves of the window permuted by the
   low 3 bits of rel, the upper one taken where rel >= 8 */
static inline __m256 SUF(win8_upper)(__m256i rel) {
    return _mm256_castsi256_ps(_mm256_cmpgt_epi32(rel, _mm256_set1_epi32(7)));
}
/* the same with the upper-half selection given (win8_upper: one per group for every plane read) */
static inline __m256 SUF(win8_sel)(const float* pb, __m256i rel, __m256 upper) {
    __m256 lo = _mm256_permutevar8x32_ps(_mm256_loadu_ps(pb), rel);
    __m256 hi = _mm256_permutevar8x32_ps(_mm256_loadu_ps(pb + 8), rel);
    return _mm256_blendv_ps(lo, hi, upper);
}
static inline __m256 SUF(win8_ps)(const float* pb, __m256i rel) {
    return SUF(win8_sel)(pb, rel, SUF(win8_upper)(rel));
}
#endif

static inline void SUF(win_prepare)(const int32_t* restrict q, int n, int64_t np, SUF(Win)* restrict w) {
#if FASTWIN_ == 8
    for (int g = 0; g * WG + WG <= n; ++g) {
        __m256i qv = _mm256_loadu_si256((const __m256i*)(q + g * WG));
        int64_t b0 = SUF(hmin8)(qv);
        b0 = b0 > np - WN ? np - WN : b0;  /* the window stays inside the plane */
        __m256i rel = _mm256_sub_epi32(qv, _mm256_set1_epi32((int32_t)b0));
        /* fits: every rel in 0 .. WN-1 (unsigned: a negative rel is large) */
        __m256i over = _mm256_cmpeq_epi32(_mm256_max_epu32(rel, _mm256_set1_epi32(WN - 1)), _mm256_set1_epi32(WN - 1));
        w->base[g] = (int32_t)b0;
        w->fit[g] = (np >= WN) & (_mm256_movemask_ps(_mm256_castsi256_ps(over)) == 0xFF);
    }
#elif FASTWIN_ == 16
    for (int g = 0; g * WG + WG <= n; ++g) {
        __m512i qv = _mm512_loadu_si512((const void*)(q + g * WG));
        int64_t b0 = _mm512_reduce_min_epi32(qv);
        b0 = b0 > np - WN ? np - WN : b0;  /* the window stays inside the plane */
        __m512i rel = _mm512_sub_epi32(qv, _mm512_set1_epi32((int32_t)b0));
        w->base[g] = (int32_t)b0;
        w->fit[g] = (np >= WN) & (_mm512_cmpge_epu32_mask(rel, _mm512_set1_epi32(WN)) == 0);
    }
#else
    (void)q; (void)n; (void)np; (void)w;
#endif
}

/* out[t] = p[q[t]] */
static inline void SUF(take)(const T_* restrict p, const int32_t* restrict q, const SUF(Win)* restrict w, int n,
                            T_* restrict out) {
    int t = 0;
#if FASTWIN_ == 8
    for (; t + WG <= n; t += WG) {
        const int g = t / WG;
        __m256i qv = _mm256_loadu_si256((const __m256i*)(q + t));
        __m256 v;
        if (w->fit[g]) {
            const T_* pb = p + w->base[g];
            v = SUF(win8_ps)(pb, _mm256_sub_epi32(qv, _mm256_set1_epi32(w->base[g])));
            if (!(g & 1)) __builtin_prefetch(pb + PF_PREV, 0, 3);  /* a cache line per two groups */
        } else {
            v = _mm256_i32gather_ps(p, qv, 4);
        }
        _mm256_storeu_ps(out + t, v);
    }
#elif FASTWIN_ == 16
    for (; t + WG <= n; t += WG) {
        const int g = t / WG;
        __m512i qv = _mm512_loadu_si512((const void*)(q + t));
        __m512 v;
        if (w->fit[g]) {
            const T_* pb = p + w->base[g];
            __m512i rel = _mm512_sub_epi32(qv, _mm512_set1_epi32(w->base[g]));
            v = _mm512_permutex2var_ps(_mm512_loadu_ps(pb), rel, _mm512_loadu_ps(pb + WG));
            __builtin_prefetch(pb + PF_PREV, 0, 3); __builtin_prefetch(pb + PF_PREV + WG, 0, 3);
        } else {
            v = _mm512_i32gather_ps(qv, p, 4);
        }
        _mm512_storeu_ps(out + t, v);
    }
#else
    (void)w;
#endif
    for (; t < n; ++t) out[t] = p[q[t]];
}

static inline void SUF(take_i32)(const int32_t* restrict p, const int32_t* restrict q, const SUF(Win)* restrict w,
                                int n, int32_t* restrict out) {
    int t = 0;
#if FASTWIN_ == 8
    for (; t + WG <= n; t += WG) {
        const int g = t / WG;
        __m256i qv = _mm256_loadu_si256((const __m256i*)(q + t));
        __m256i v;
        if (w->fit[g]) {
            const int32_t* pb = p + w->base[g];
            if (!(g & 1)) __builtin_prefetch(pb + PF_PREV, 0, 3);
            v = _mm256_castps_si256(SUF(win8_ps)((const float*)pb, _mm256_sub_epi32(qv, _mm256_set1_epi32(w->base[g]))));
        } else {
            v = _mm256_i32gather_epi32(p, qv, 4);
        }
        _mm256_storeu_si256((__m256i*)(out + t), v);
    }
#elif FASTWIN_ == 16
    for (; t + WG <= n; t += WG) {
        const int g = t / WG;
        __m512i qv = _mm512_loadu_si512((const void*)(q + t));
        __m512i v;
        if (w->fit[g]) {
            const int32_t* pb = p + w->base[g];
            __builtin_prefetch(pb + PF_PREV, 0, 3); __builtin_prefetch(pb + PF_PREV + WG, 0, 3);
            __m512i rel = _mm512_sub_epi32(qv, _mm512_set1_epi32(w->base[g]));
            v = _mm512_permutex2var_epi32(_mm512_loadu_si512((const void*)pb), rel,
                                          _mm512_loadu_si512((const void*)(pb + WG)));
        } else {
            v = _mm512_i32gather_epi32(qv, p, 4);
        }
        _mm512_storeu_si512((void*)(out + t), v);
    }
#else
    (void)w;
#endif
    for (; t < n; ++t) out[t] = p[q[t]];
}

/* out[j * CH + t] = p[j][q[t]] for the m <= TAKE_M planes p[j] read through the same taps: take() of
   each plane, with the window's offsets and the upper-half selection made once per group for all of
   them (the same elements, the same bits) */
#define TAKE_M 8
static inline void SUF(take_m)(const T_* const* restrict p, int m, const int32_t* restrict q,
                              const SUF(Win)* restrict w, int n, T_* restrict out) {
#if FASTWIN_ == 8
    int t = 0;
    for (; t + WG <= n; t += WG) {
        const int g = t / WG;
        __m256i qv = _mm256_loadu_si256((const __m256i*)(q + t));
        if (w->fit[g]) {
            const int64_t b0 = w->base[g];
            __m256i rel = _mm256_sub_epi32(qv, _mm256_set1_epi32((int32_t)b0));
            __m256 upper = SUF(win8_upper)(rel);
            for (int j = 0; j < m; ++j) {
                const T_* pb = p[j] + b0;
                if (!(g & 1)) __builtin_prefetch(pb + PF_PREV, 0, 3);
                _mm256_storeu_ps(out + j * CH + t, SUF(win8_sel)(pb, rel, upper));
            }
        } else {
            for (int j = 0; j < m; ++j) _mm256_storeu_ps(out + j * CH + t, _mm256_i32gather_ps(p[j], qv, 4));
        }
    }
    for (int j = 0; j < m; ++j) {
        const T_* restrict pj = p[j];
        T_* restrict oj = out + j * CH;
        for (int u = t; u < n; ++u) oj[u] = pj[q[u]];
    }
#else
    for (int j = 0; j < m; ++j) SUF(take)(p[j], q, w, n, out + j * CH);
#endif
}

/* acc[j * CH + t] = sum over k < K, in tap order, of p[j][q[k][t]] * w[k][t], for the m <= TAKE_M planes p[j]
   (the bilinear fetch of m planes through K taps: one take_m per tap; g is scratch of TAKE_M * CH) */
static inline void SUF(weighted_take)(const T_* const* restrict p, int m, int K, const int32_t* const* q,
                                     const T_* const* wts, const SUF(Win)* restrict win, int n, T_* restrict g,
                                     T_* restrict acc) {
#if FASTWIN_ == 8
    /* take_m's reads, summed as they are made (the same products and sums in the same order) */
    (void)g;
    for (int k = 0; k < K; ++k) {
        const T_* restrict wk = wts[k];
        const int32_t* restrict qk = q[k];
        const SUF(Win)* restrict w = &win[k];
        int t = 0;
        for (; t + WG <= n; t += WG) {
            const int gi = t / WG;
            __m256i qv = _mm256_loadu_si256((const __m256i*)(qk + t));
            __m256 wv = _mm256_loadu_ps(wk + t);
            if (w->fit[gi]) {
                const int64_t b0 = w->base[gi];
                __m256i rel = _mm256_sub_epi32(qv, _mm256_set1_epi32((int32_t)b0));
                __m256 upper = SUF(win8_upper)(rel);
                for (int j = 0; j < m; ++j) {
                    const T_* pb = p[j] + b0;
                    if (!(gi & 1)) __builtin_prefetch(pb + PF_PREV, 0, 3);
                    __m256 v = _mm256_mul_ps(SUF(win8_sel)(pb, rel, upper), wv);
                    if (k) v = _mm256_add_ps(_mm256_loadu_ps(acc + j * CH + t), v);
                    _mm256_storeu_ps(acc + j * CH + t, v);
                }
            } else {
                for (int j = 0; j < m; ++j) {
                    __m256 v = _mm256_mul_ps(_mm256_i32gather_ps(p[j], qv, 4), wv);
                    if (k) v = _mm256_add_ps(_mm256_loadu_ps(acc + j * CH + t), v);
                    _mm256_storeu_ps(acc + j * CH + t, v);
                }
            }
        }
        for (int j = 0; j < m; ++j) {
            const T_* restrict pj = p[j];
            T_* restrict aj = acc + j * CH;
            if (k == 0) for (int u = t; u < n; ++u) aj[u] = pj[qk[u]] * wk[u];
            else for (int u = t; u < n; ++u) aj[u] = aj[u] + pj[qk[u]] * wk[u];
        }
    }
#else
    for (int k = 0; k < K; ++k) {
        const T_* restrict wk = wts[k];
        SUF(take_m)(p, m, q[k], &win[k], n, g);
        for (int j = 0; j < m; ++j) {
            T_* restrict aj = acc + j * CH; const T_* restrict gj = g + j * CH;
            if (k == 0) for (int t = 0; t < n; ++t) aj[t] = gj[t] * wk[t];
            else for (int t = 0; t < n; ++t) aj[t] = aj[t] + gj[t] * wk[t];
        }
    }
#endif
}

/* the taps of pixels (b, i, j0 .. j0+n-1): q (remapped), w (renormalised), v, qx, qy */
static inline __attribute__((always_inline)) void SUF(chunk_taps_body)(const SUF(Args)* restrict a, int64_t b, int64_t i, int64_t j0, int n,
                           SUF(Chunk)* restrict c) {
    const int64_t H = a->H, W = a->W, PH = a->PH, PW = a->PW, HW = H * W, PHW = PH * PW;
    const int K = (int)a->K;
    const T_ half = (T_)0.5, one = (T_)1;
    const int64_t p0 = i * W + j0;
    const int32_t ip0 = (int32_t)p0;
    if (a->identity) {  /* tctorch.core.reproject._identity_taps */
        for (int t = 0; t < n; ++t) { c->v[t] = 1; c->q[0][t] = ip0 + t; c->w[0][t] = one;
            c->qx[t] = (T_)(int32_t)(j0 + t) + half; c->qy[t] = (T_)(int32_t)i + half; }
        if (a->hcur) { const uint8_t* h = a->hcur + b * HW + p0; const uint8_t* ph = a->phit + b * PHW + p0;
            for (int t = 0; t < n; ++t) c->v[t] &= (h[t] != 0) & (ph[t] != 0); }
        if (a->ze && a->identity_slope && a->slope_scale > 0) {
            /* the general branch's depth test at tx = ty = 0: its one tap of nonzero weight is the pixel
               itself (the others carry weight 0 and change neither the total nor the occluder weight),
               so the pixel hits iff that tap passes; the tap's hit is the slope's sign (slope_hit) */
            const T_* ze = a->ze + b * HW + p0; const T_* pz = a->pz + b * PHW + p0;
            const T_* ps = a->pslope + b * PHW + p0;
            T_ cs[CH];
            SUF(slope_row)(a->ze + b * HW, a->idcur ? a->idcur + b * HW : 0, H, W, i, j0, n, a->slope_scale, 0, cs);
            const int sign_hit = a->slope_hit && a->phit;
            for (int t = 0; t < n; ++t) { T_ e = ze[t], zt = pz[t], dz = zt - e, praw = ps[t], pst = FABS_(praw);
                T_ ak = FABS_(e) * a->tol + (cs[t] > pst ? cs[t] : pst);
                c->v[t] &= ((FABS_(dz) <= ak) | (zt == e)) & ((!sign_hit) | (COPYSIGN_(one, praw) > 0)); }
        } else if (a->ze) { const T_* ze = a->ze + b * HW + p0; const T_* pz = a->pz + b * PHW + p0;
            for (int t = 0; t < n; ++t) { T_ e = ze[t], zt = pz[t];
                c->v[t] &= (FABS_(zt - e) <= FABS_(e) * a->tol) | (zt == e); } }
        if (a->pn) { const T_* nb = a->pn + b * 3 * PHW + p0; const T_* cb = a->ncur + b * 3 * HW + p0;
            for (int t = 0; t < n; ++t) { T_ dot = nb[t] * cb[t] + nb[PHW + t] * cb[HW + t];
                dot = dot + nb[2 * PHW + t] * cb[2 * HW + t]; c->v[t] &= dot >= a->cosmin; } }
        if (a->pid) { const int32_t* pi = a->pid + b * PHW + p0; const int32_t* ci = a->idcur + b * HW + p0;
            for (int t = 0; t < n; ++t) c->v[t] &= pi[t] == ci[t]; }
        for (int t = 0; t < n; ++t) c->w[0][t] = c->v[t] ? one : 0;
        for (int k = 1; k < K; ++k) for (int t = 0; t < n; ++t) { c->q[k][t] = ip0 + t; c->w[k][t] = 0; }
        return;
    }
    const T_* restrict mx = a->motion + b * 2 * HW + p0;
    const T_* restrict my = mx + HW;
    T_ fx[CH], fy[CH], tx[CH], ty[CH];
    const T_ yi = (T_)(int32_t)i + half, PWf = (T_)PW, PHf = (T_)PH, xj0 = (T_)(int32_t)j0;
    const int anywhere = !a->outside;
    int32_t* restrict cv = c->v;
    T_* restrict cqx = c->qx;
    T_* restrict cqy = c->qy;
    for (int t = 0; t < n; ++t) {
        /* (T)(j0 + t) == (T)j0 + (T)t exactly for the int32 sizes the kernels accept */
        T_ qx = mx[t] + ((xj0 + (T_)t) + half), qy = my[t] + yi;
        int fin = (qx - qx) + (qy - qy) == 0;  /* both finite (else a NaN term) */
        int inside = (qx >= 0) & (qx <= PWf) & (qy >= 0) & (qy <= PHf);  /* (of the raw point: the
                                                       result is only used where it is finite) */
        cv[t] = fin & (inside | anywhere);
        cqx[t] = fin ? qx : 0; cqy[t] = fin ? qy : 0;
    }
    if (K == 1) {
        for (int t = 0; t < n; ++t) { fx[t] = FLOOR_(cqx[t]); fy[t] = FLOOR_(cqy[t]); tx[t] = 0; ty[t] = 0; }
    } else {
        for (int t = 0; t < n; ++t) {
            T_ x0 = FLOOR_(cqx[t] - half), y0 = FLOOR_(cqy[t] - half);
            fx[t] = x0; fy[t] = y0; tx[t] = cqx[t] - half - x0; ty[t] = cqy[t] - half - y0; }
    }
    if (a->hcur) { const uint8_t* h = a->hcur + b * HW + p0; for (int t = 0; t < n; ++t) cv[t] &= h[t] != 0; }
    T_ ze[CH], allow[CH], cs[CH];
    const int slope_on = a->ze && a->slope_scale > 0;
    const int no_phit = !a->phit;  /* background test off: a slope_hit sign is not a test */
    if (a->ze) {
        const T_* z = a->ze + b * HW;
        for (int t = 0; t < n; ++t) { ze[t] = z[p0 + t]; allow[t] = FABS_(ze[t]) * a->tol; }
        if (slope_on) SUF(slope_row)(z, a->idcur ? a->idcur + b * HW : 0, H, W, i, j0, n, a->slope_scale, 0, cs);
    }
    T_ total[CH], occ[CH];
    for (int t = 0; t < n; ++t) { total[t] = 0; occ[t] = 0; }
    const T_ PWm = (T_)(PW - 1), PHm = (T_)(PH - 1);
    for (int k = 0; k < K; ++k) {
        const T_ cx = (T_)(k & 1), cy = (T_)(k >> 1);
        const int kx = k & 1, ky = k >> 1;
        int32_t* restrict q = c->q[k];
        T_* restrict w = c->w[k];
        int32_t ok[CH], front[CH];  /* front: passes the depth test, yet in front by more than the
                                       tolerance + the tap's own slope (an occluder if another object) */
        for (int t = 0; t < n; ++t) {
            T_ x = fx[t] + cx, y = fy[t] + cy;
            int inb = (x >= 0) & (x <= PWm) & (y >= 0) & (y <= PHm);
            T_ xc = x < 0 ? 0 : (x > PWm ? PWm : x);
            T_ yc = y < 0 ? 0 : (y > PHm ? PHm : y);
            q[t] = (int32_t)yc * (int32_t)PW + (int32_t)xc;
            T_ wxk = kx ? tx[t] : one - tx[t], wyk = ky ? ty[t] : one - ty[t];
            w[t] = K == 1 ? one : wxk * wyk;
            ok[t] = inb | anywhere;
        }
        SUF(Win) win;
        SUF(win_prepare)(q, n, PHW, &win);
        /* the taps' cached depth, slope and normal, read together */
        T_ tk[TAKE_M * CH];
        const T_* planes[TAKE_M];
        int m = 0, jz = 0, js = 0, jn = 0;
        if (a->ze) { jz = m; planes[m++] = a->pz + b * PHW; if (slope_on) { js = m; planes[m++] = a->pslope + b * PHW; } }
        if (a->pn) { jn = m; for (int cc = 0; cc < 3; ++cc) planes[m++] = a->pn + (b * 3 + cc) * PHW; }
        if (m) SUF(take_m)(planes, m, q, &win, n, tk);
        if (a->ze) {
            const T_* restrict pz = tk + jz * CH;
            const T_* restrict ps = tk + js * CH;
            if (slope_on) {
                if (a->slope_hit) for (int t = 0; t < n; ++t) {  /* the tap's hit is the slope's sign */
                    T_ zt = pz[t], dz = zt - ze[t], praw = ps[t], pst = FABS_(praw), wt = w[t];
                    T_ ak = allow[t] + (cs[t] > pst ? cs[t] : pst), ao = allow[t] + pst;
                    int zok = (FABS_(dz) <= ak) | (zt == ze[t]);
                    ok[t] &= zok & (no_phit | (COPYSIGN_(one, praw) > 0));
                    occ[t] += ((!zok) & (dz < 0)) ? wt : 0; front[t] = zok & (dz < -ao); }
                else for (int t = 0; t < n; ++t) {
                    T_ zt = pz[t], dz = zt - ze[t], pst = ps[t], wt = w[t];
                    T_ ak = allow[t] + (cs[t] > pst ? cs[t] : pst), ao = allow[t] + pst;
                    int zok = (FABS_(dz) <= ak) | (zt == ze[t]);
                    ok[t] &= zok; occ[t] += ((!zok) & (dz < 0)) ? wt : 0; front[t] = zok & (dz < -ao); }
            } else {
                for (int t = 0; t < n; ++t) {
                    T_ zt = pz[t], dz = zt - ze[t], wt = w[t];
                    int zok = (FABS_(dz) <= allow[t]) | (zt == ze[t]);
                    ok[t] &= zok; occ[t] += ((!zok) & (dz < 0)) ? wt : 0; front[t] = zok & (dz < -allow[t]); }
            }
        }
        if (a->pn) {
            const T_* restrict n0 = tk + jn * CH;
            const T_* restrict n1 = n0 + CH;
            const T_* restrict n2 = n1 + CH;
            const T_* c0 = a->ncur + b * 3 * HW + p0; const T_* c1 = c0 + HW; const T_* c2 = c1 + HW;
            const T_ cosmin = a->cosmin;
            for (int t = 0; t < n; ++t) {
                T_ dot = n0[t] * c0[t] + n1[t] * c1[t]; dot = dot + n2[t] * c2[t];
                ok[t] &= dot >= cosmin; }
        }
        if (a->pid) { int32_t pi[CH]; const int32_t* ci = a->idcur + b * HW + p0;
            SUF(take_i32)(a->pid + b * PHW, q, &win, n, pi);
            if (a->ze) for (int t = 0; t < n; ++t) { int same = pi[t] == ci[t]; T_ wt = w[t]; ok[t] &= same;
                occ[t] += ((!same) & front[t]) ? wt : 0; }  /* another object's tap in front */
            else for (int t = 0; t < n; ++t) ok[t] &= pi[t] == ci[t]; }
        if (a->phit && !(slope_on && a->slope_hit)) {  /* else read with the slope */
            const uint8_t* ph = a->phit + b * PHW; for (int t = 0; t < n; ++t) ok[t] &= ph[q[t]] != 0; }
        for (int t = 0; t < n; ++t) { T_ wt = w[t]; wt = ok[t] ? wt : 0; w[t] = wt; total[t] += wt; }
    }
    const int no_occ = a->ze == 0;
    const T_ occmax = a->occmax, thresh = a->thresh;
    for (int t = 0; t < n; ++t) cv[t] = cv[t] & ((occ[t] <= occmax) | no_occ) & (total[t] >= thresh);
    for (int k = 0; k < K; ++k) { T_* restrict w = c->w[k];
        for (int t = 0; t < n; ++t) { T_ wt = w[t] / total[t]; w[t] = cv[t] ? wt : 0; } }
    if (K > 1) {
        T_ bw[CH]; int32_t bq[CH];
        for (int t = 0; t < n; ++t) { bw[t] = c->w[0][t]; bq[t] = c->q[0][t]; }
        for (int k = 1; k < K; ++k) {  /* first maximum, as torch.argmax */
            const T_* restrict wk = c->w[k]; const int32_t* restrict qk = c->q[k];
            for (int t = 0; t < n; ++t) { T_ wv = wk[t]; int32_t qv = qk[t]; int gt = wv > bw[t];
                bw[t] = gt ? wv : bw[t]; bq[t] = gt ? qv : bq[t]; } }
        for (int k = 0; k < K; ++k) {
            const T_* restrict wk = c->w[k]; int32_t* restrict qk = c->q[k];
            for (int t = 0; t < n; ++t) { int32_t qv = qk[t]; qk[t] = wk[t] > 0 ? qv : bq[t]; } }
    }
}

/* chunk_taps_body for a full chunk (n = CH: constant trip counts) and for a row's last one */
static __attribute__((noinline)) void SUF(chunk_taps_full)(const SUF(Args)* restrict a, int64_t b, int64_t i,
                                                          int64_t j0, SUF(Chunk)* restrict c) {
    SUF(chunk_taps_body)(a, b, i, j0, CH, c);
}

static __attribute__((noinline)) void SUF(chunk_taps_part)(const SUF(Args)* restrict a, int64_t b, int64_t i,
                                                          int64_t j0, int n, SUF(Chunk)* restrict c) {
    SUF(chunk_taps_body)(a, b, i, j0, n, c);
}

static inline void SUF(chunk_taps)(const SUF(Args)* restrict a, int64_t b, int64_t i, int64_t j0, int n,
                                  SUF(Chunk)* restrict c) {
    if (n == CH) SUF(chunk_taps_full)(a, b, i, j0, c); else SUF(chunk_taps_part)(a, b, i, j0, n, c);
}

/* a chunk's taps into the planes of a ReprojectionTaps (pixel p0 of batch element b). The planes
   are written once and read by other passes later (57 bytes per pixel in float32): full aligned
   chunks go out with streaming stores where the variant has them (SUF(put)); callers end with a
   store fence. */
static inline void SUF(put_taps)(const SUF(Chunk)* restrict c, int64_t K, int64_t HW, int64_t b, int64_t p0, int n,
                                 int64_t* restrict index, T_* restrict weight, uint8_t* restrict valid_out,
                                 T_* restrict coords) {
    for (int k = 0; k < K; ++k) {
        int64_t* ix = index + (b * K + k) * HW + p0;
#if FASTWIN_
        if (n == CH && ((uintptr_t)ix & 31) == 0) {
            for (int t = 0; t < CH; t += 4)
                _mm256_stream_si256((__m256i*)(ix + t), _mm256_cvtepi32_epi64(_mm_loadu_si128((const __m128i*)(c->q[k] + t))));
        } else
#endif
        for (int t = 0; t < n; ++t) ix[t] = c->q[k][t];
        SUF(put)(weight + (b * K + k) * HW + p0, c->w[k], n);
    }
    for (int t = 0; t < n; ++t) valid_out[b * HW + p0 + t] = (uint8_t)c->v[t];
    SUF(put)(coords + b * 2 * HW + p0, c->qx, n);
    SUF(put)(coords + (b * 2 + 1) * HW + p0, c->qy, n);
}

/* index NULL: the valid plane alone (the identity taps: their index, weights and coordinates are implied) */
void SUF(taps)(const SUF(Args)* a_in, int64_t* restrict index, T_* restrict weight,
              uint8_t* restrict valid_out, T_* restrict coords, int64_t r0, int64_t r1) {
    const SUF(Args) la = *a_in; const SUF(Args)* a = &la;
    const int64_t H = a->H, W = a->W, K = a->K, HW = H * W;
    for (int64_t bi = r0; bi < r1; ++bi) {  /* rows r0 .. r1-1 of the B*H rows */
        int64_t b = bi / H, i = bi % H;
        SUF(Chunk) c;
        for (int64_t j0 = 0; j0 < W; j0 += CH) {
            int n = (int)(W - j0 < CH ? W - j0 : CH);
            SUF(chunk_taps)(a, b, i, j0, n, &c);
            if (index) SUF(put_taps)(&c, K, HW, b, i * W + j0, n, index, weight, valid_out, coords);
            else for (int t = 0; t < n; ++t) valid_out[b * HW + i * W + j0 + t] = (uint8_t)c.v[t];
        }
    }
#if FASTWIN_
    _mm_sfence();  /* the streaming stores are done before anyone reads the taps */
#endif
}

void SUF(fetch)(int64_t B, int64_t C, int64_t H, int64_t W, int64_t PH, int64_t PW, int64_t K,
               const T_* restrict hist, const int64_t* restrict index, const T_* restrict weight,
               const uint8_t* restrict valid, T_* restrict out,
               int64_t r0, int64_t r1) {
    /* a chunk of CH pixels at a time: its taps read once, then every channel through the window
       reads of cache_step (the sums in the same order as a per-channel loop: the same bits) */
    const int64_t HW = H * W, PHW = PH * PW;
    (void)B;
    int32_t q[4][CH];
    SUF(Win) win[4];
    T_ g[TAKE_M * CH], acc[TAKE_M * CH];
    for (int64_t bi = r0; bi < r1; ++bi) {  /* rows r0 .. r1-1 of the B*H rows */
        int64_t b = bi / H, i = bi % H;
        for (int64_t j0 = 0; j0 < W; j0 += CH) {
            const int n = (int)(W - j0 < CH ? W - j0 : CH);
            const int64_t p0 = b * K * HW + i * W + j0;
            const uint8_t* restrict v = valid + b * HW + i * W + j0;
            const int32_t* qs[4]; const T_* ws[4];
            for (int k = 0; k < K; ++k) {
                const int64_t* restrict ix = index + p0 + k * HW;
                for (int t = 0; t < n; ++t) q[k][t] = (int32_t)ix[t];
                SUF(win_prepare)(q[k], n, PHW, &win[k]);
                qs[k] = q[k]; ws[k] = weight + p0 + k * HW;
            }
            for (int64_t c0 = 0; c0 < C; c0 += TAKE_M) {
                const int m = (int)(C - c0 < TAKE_M ? C - c0 : TAKE_M);
                const T_* planes[TAKE_M];
                for (int j = 0; j < m; ++j) planes[j] = hist + (b * C + c0 + j) * PHW;
                SUF(weighted_take)(planes, m, (int)K, qs, ws, win, n, g, acc);
                for (int j = 0; j < m; ++j) {
                    const T_* restrict fv = acc + j * CH;
                    T_* restrict o = out + (b * C + c0 + j) * HW + i * W + j0;
                    for (int t = 0; t < n; ++t) o[t] = v[t] ? fv[t] : 0;
                }
            }
        }
    }
}

/* the cache's per-pixel weights of one frame (accumulate's arithmetic): at a hit (v) the history length
   *len + 1 capped at max_len, the sample's weight A = max(alpha, 1 / length) (use_length) or alpha, and
   the squared-weight sum (1 - A)^2 *wsq + A^2; at a miss length 1, A 1, wsq 1. Returns A. */
static inline T_ SUF(ema_weights)(int v, T_* restrict len, T_* restrict wsq, T_ alpha, int use_length, T_ max_len) {
    const T_ one = (T_)1;
    T_ L = (v ? *len : 0) + one; L = L > max_len ? max_len : L;
    T_ r = one / L; r = r < alpha ? alpha : r;
    T_ A = use_length ? r : alpha; A = v ? A : one;
    const T_ om = one - A;
    *len = L;
    *wsq = (om * om) * (v ? *wsq : 0) + A * A;
    return A;
}

/* one pixel's length, weight_sq and alpha in a blend where k keeps its history (SUF(ema_weights) otherwise):
   *ol, *ow = the history's fl, fw kept or updated, *ao = 0 kept or the EMA weight; returns the EMA weight */
static inline T_ SUF(blend_weights)(int hv, int k, T_ fl, T_ fw, T_ alpha, int use_length, T_ max_len,
                                    T_* restrict ol, T_* restrict ow, T_* restrict ao) {
    T_ L = fl, w = fw;
    const T_ A = SUF(ema_weights)(hv, &L, &w, alpha, use_length, max_len);
    *ol = k ? fl : L;
    *ow = k ? fw : w;
    *ao = k ? 0 : A;
    return A;
}

/* h + A (s - h), in torch.lerp's formula (the same bits as the torch path) */
static inline T_ SUF(lerp)(T_ h, T_ s, T_ A) {
    return (FABS_(A) < (T_)0.5) ? h + A * (s - h) : s - (s - h) * ((T_)1 - A);
}

/* the blend of one chunk of CH pixels (n of them) whose taps are c: the packed history st (the
   batch element's, (S, PH, PW)) read through them (window reads), EMA with the sample; writes out
   (the batch element's (S, H, W) at pixel p0 = i * W + j0), valid_out and alpha_out (at p0 of the
   element's plane). cache_step's and fetch_blend's common half. */
static inline __attribute__((always_inline)) void SUF(blend_chunk)(
        const SUF(Chunk)* restrict cp, int K, int64_t b, int64_t p0, const int n, int64_t HW, int64_t PHW,
        int64_t C, int moments, const T_* restrict st, const T_* restrict sample, T_ alpha, int use_length,
        T_ max_len, T_* restrict o, uint8_t* restrict valid_out, T_* restrict alpha_out) {
    const int64_t S = C * (moments ? 2 : 1) + 2;
    T_ len[CH], wsq[CH], al[CH];
    const int32_t* restrict cv = cp->v;
    SUF(Win) win[4];
    const int32_t* qs[4]; const T_* ws[4];
    for (int k = 0; k < K; ++k) { SUF(win_prepare)(cp->q[k], n, PHW, &win[k]); qs[k] = cp->q[k]; ws[k] = cp->w[k]; }
    /* the planes [length, weight_sq, mean | m2 channels] of st (stored as [channels..., length, weight_sq])
       in groups of TAKE_M read through each tap together (take_m), the taps' weighted sums in tap order */
    T_ g[TAKE_M * CH], acc[TAKE_M * CH];
    for (int64_t g0 = 0; g0 < S; g0 += TAKE_M) {
        const int m = (int)(S - g0 < TAKE_M ? S - g0 : TAKE_M);
        const T_* planes[TAKE_M];
        for (int j = 0; j < m; ++j) { const int64_t e = g0 + j; planes[j] = st + (e < 2 ? S - 2 + e : e - 2) * PHW; }
        SUF(weighted_take)(planes, m, K, qs, ws, win, n, g, acc);
        int j0 = 0;
        if (g0 == 0) {  /* length and weight_sq: this frame's weights first */
            T_* restrict ol = o + (S - 2) * HW;
            T_* restrict ow = o + (S - 1) * HW;
            T_* restrict ao = alpha_out + b * HW + p0;
            uint8_t* restrict vo = valid_out + b * HW + p0;
            for (int t = 0; t < n; ++t) {
                len[t] = acc[t]; wsq[t] = acc[CH + t];
                al[t] = SUF(ema_weights)(cv[t], &len[t], &wsq[t], alpha, use_length, max_len);
                vo[t] = (uint8_t)cv[t];
            }
            SUF(put)(ol, len, n); SUF(put)(ow, wsq, n); SUF(put)(ao, al, n);
            j0 = 2;
        }
        for (int j = j0; j < m; ++j) {
            const int64_t ch = g0 + j - 2;
            const int64_t cs = ch < C ? ch : ch - C;
            const int sq = ch >= C;
            const T_* restrict sm = sample + (b * C + cs) * HW + p0;
            T_* restrict fv = acc + j * CH;
            for (int t = 0; t < n; ++t) {
                const T_ s = sq ? sm[t] * sm[t] : sm[t], f = fv[t];
                fv[t] = SUF(lerp)(cv[t] ? f : 0, s, al[t]);
            }
            SUF(put)(o + ch * HW, fv, n);
        }
    }
}

/* the taps of one chunk of a cache_step row (published where the frame asks for them), after
   prefetching the next chunk's current-frame inputs */
static inline void SUF(cache_chunk_taps)(const SUF(Args)* restrict a, int64_t b, int64_t i, int64_t j0, const int n,
                                        int64_t C, const T_* restrict sample, SUF(Chunk)* restrict cp) {
    const int64_t H = a->H, W = a->W, HW = H * W;
    const int K = (int)a->K;
    const int64_t p0 = i * W + j0;
    {   /* the next chunk's current-frame inputs */
        const int64_t q = b * HW + p0 + PF_CUR, e = (int64_t)sizeof(T_);
        SUF(pf_chunk)(a->motion, q + b * HW, e); SUF(pf_chunk)(a->motion, q + (b + 1) * HW, e);
        SUF(pf_chunk)(a->ze, q, e); SUF(pf_chunk)(a->idcur, q, 4); SUF(pf_chunk)(a->hcur, q, 1); SUF(pf_chunk)(a->cur_hit, q, 1);
        if (a->ncur) for (int cc = 0; cc < 3; ++cc) SUF(pf_chunk)(a->ncur, q + (2 * b + cc) * HW, e);
        for (int64_t cc = 0; cc < C; ++cc) SUF(pf_chunk)(sample, q + (b * (C - 1) + cc) * HW, e);
        SUF(pf_chunk)(a->cur_depth, q + W, e);  /* the slope map's row below */
    }
    SUF(chunk_taps)(a, b, i, j0, n, cp);
    if (a->ex_index) SUF(put_taps)(cp, K, HW, b, p0, n, a->ex_index, a->ex_weight, a->ex_valid, a->ex_coords);
}

/* this frame's layers at chunk (b, i, j0 .. j0+n-1), stored for the next frame's tests */
static inline void SUF(cache_chunk_store)(const SUF(Args)* restrict a, int64_t b, int64_t i, int64_t j0, const int n) {
    const int64_t H = a->H, W = a->W, HW = H * W;
    const int64_t bp = b * HW + i * W + j0;
    T_ fv[CH];
    if (a->st_hit) for (int t = 0; t < n; ++t) a->st_hit[bp + t] = a->cur_hit[bp + t];
    if (a->st_depth) for (int t = 0; t < n; ++t) a->st_depth[bp + t] = a->cur_depth[bp + t];
    if (a->st_slope) {
        SUF(slope_row)(a->cur_depth + b * HW, a->idcur ? a->idcur + b * HW : 0, H, W, i, j0, n, a->slope_scale,
                      a->st_slope_hit ? a->cur_hit + bp : 0, fv);
        SUF(put)(a->st_slope + bp, fv, n);
    }
    if (a->st_id) for (int t = 0; t < n; ++t) a->st_id[bp + t] = a->idcur[bp + t];
    if (a->st_normal) for (int cc = 0; cc < 3; ++cc) {
        const T_* src = a->ncur + (b * 3 + cc) * HW + i * W + j0; T_* dst = a->st_normal + (b * 3 + cc) * HW + i * W + j0;
        for (int t = 0; t < n; ++t) dst[t] = src[t]; }
}

/* the blend and the stores of one chunk of a cache_step row through its taps cp (n = CH for all but a
   row's last chunk: inlined twice, so that the full chunks run with a constant trip count) */
static inline __attribute__((always_inline)) void SUF(cache_chunk_body)(
        const SUF(Args)* restrict a, int64_t b, int64_t i, int64_t j0, const int n, int64_t C, int moments,
        const T_* restrict st, const T_* restrict sample, T_ alpha, int use_length, T_ max_len,
        T_* restrict out, uint8_t* restrict valid_out, T_* restrict alpha_out, const SUF(Chunk)* restrict cp) {
    const int64_t H = a->H, W = a->W, HW = H * W, PHW = a->PH * a->PW;
    const int K = (int)a->K;
    const int64_t S = C * (moments ? 2 : 1) + 2;
    const int64_t p0 = i * W + j0;
    T_* o = out + b * S * HW + p0;
    SUF(blend_chunk)(cp, K, b, p0, n, HW, PHW, C, moments, st, sample, alpha, use_length, max_len, o,
                     valid_out, alpha_out);
    SUF(cache_chunk_store)(a, b, i, j0, n);
}

static __attribute__((noinline)) void SUF(cache_chunk_full)(
        const SUF(Args)* restrict a, int64_t b, int64_t i, int64_t j0, int64_t C, int moments,
        const T_* restrict st, const T_* restrict sample, T_ alpha, int use_length, T_ max_len,
        T_* restrict out, uint8_t* restrict valid_out, T_* restrict alpha_out, const SUF(Chunk)* restrict cp) {
    SUF(cache_chunk_body)(a, b, i, j0, CH, C, moments, st, sample, alpha, use_length, max_len, out, valid_out,
                         alpha_out, cp);
}

static __attribute__((noinline)) void SUF(cache_chunk_part)(
        const SUF(Args)* restrict a, int64_t b, int64_t i, int64_t j0, int n, int64_t C, int moments,
        const T_* restrict st, const T_* restrict sample, T_ alpha, int use_length, T_ max_len,
        T_* restrict out, uint8_t* restrict valid_out, T_* restrict alpha_out, const SUF(Chunk)* restrict cp) {
    SUF(cache_chunk_body)(a, b, i, j0, n, C, moments, st, sample, alpha, use_length, max_len, out, valid_out,
                         alpha_out, cp);
}

/* 1 when every |x[k]| <= tol (NaN fails), k < n; scans in blocks and stops at the first block
   with a value beyond: a moving frame costs one block, only a static one the whole array */
int SUF(all_within)(const T_* restrict x, int64_t n, double tol_d) {
    const T_ tol = (T_)tol_d;
    for (int64_t k0 = 0; k0 < n; k0 += 1024) {
        const int64_t m = n - k0 < 1024 ? n - k0 : 1024;
        int bad = 0;
        for (int64_t k = 0; k < m; ++k) bad |= !(FABS_(x[k0 + k]) <= tol);
        if (bad) return 0;
    }
    return 1;
}


/* one ReprojectionCache frame: taps + fetch of the packed state + EMA, one pass.
   state (B, S, PH, PW) = [mean C | m2 C if moments | length | weight_sq]; out (B, S, H, W). */
void SUF(cache_step)(const SUF(Args)* a_in, int64_t C, int moments, const T_* state, const T_* sample,
                    double alpha_d, int use_length, double max_len_d, T_* restrict out,
                    uint8_t* restrict valid_out, T_* restrict alpha_out, int64_t r0, int64_t r1) {
    const SUF(Args) la = *a_in; const SUF(Args)* a = &la;
    const int64_t H = a->H, W = a->W, PHW = a->PH * a->PW;
    const int64_t S = C * (moments ? 2 : 1) + 2;
    const T_ alpha = (T_)alpha_d, max_len = (T_)max_len_d;
    for (int64_t bi = r0; bi < r1; ++bi) {  /* rows r0 .. r1-1 of the B*H rows */
        int64_t b = bi / H, i = bi % H;
        const T_* st = state + b * S * PHW;
        for (int64_t g0 = 0; g0 < W; g0 += CH * CSG) {
            SUF(Chunk) cg[CSG];
            const int64_t g1 = g0 + CH * CSG < W ? g0 + CH * CSG : W;
            for (int64_t j0 = g0, s = 0; j0 < g1; j0 += CH, ++s)
                SUF(cache_chunk_taps)(a, b, i, j0, (int)(g1 - j0 < CH ? g1 - j0 : CH), C, sample, &cg[s]);
            for (int64_t j0 = g0, s = 0; j0 < g1; j0 += CH, ++s) {
                if (W - j0 >= CH)
                    SUF(cache_chunk_full)(a, b, i, j0, C, moments, st, sample, alpha, use_length, max_len, out,
                                         valid_out, alpha_out, &cg[s]);
                else
                    SUF(cache_chunk_part)(a, b, i, j0, (int)(W - j0), C, moments, st, sample, alpha, use_length,
                                         max_len, out, valid_out, alpha_out, &cg[s]);
            }
        }
    }
#if FASTWIN_
    _mm_sfence();  /* the streaming stores (SUF(put)) are done before anyone reads the outputs */
#endif
}

/* ReprojectionCache.lookup in one pass: the taps of the frame pair (published through a->ex_* when
   set) and the packed state (B, S, PH, PW) read through them into fetched (B, S, H, W), 0 at
   misses (the taps and fetch kernels' arithmetic, in the same order: the same bits); valid_out
   (B, H, W) the hits. */
void SUF(lookup_step)(const SUF(Args)* a_in, int64_t S, const T_* state, T_* restrict fetched,
                     uint8_t* restrict valid_out, int64_t r0, int64_t r1) {
    const SUF(Args) la = *a_in; const SUF(Args)* a = &la;
    const int64_t H = a->H, W = a->W, K = a->K, HW = H * W, PHW = a->PH * a->PW;
    SUF(Chunk) cg[CSG];
    SUF(Win) win[4];
    T_ g[TAKE_M * CH], acc[TAKE_M * CH];
    for (int64_t bi = r0; bi < r1; ++bi) {  /* rows r0 .. r1-1 of the B*H rows */
        const int64_t b = bi / H, i = bi % H;
        for (int64_t g0 = 0; g0 < W; g0 += CH * CSG) {
            const int64_t g1 = g0 + CH * CSG < W ? g0 + CH * CSG : W;
            for (int64_t j0 = g0, s = 0; j0 < g1; j0 += CH, ++s)  /* the group's taps first */
                SUF(chunk_taps)(a, b, i, j0, (int)(g1 - j0 < CH ? g1 - j0 : CH), &cg[s]);
            for (int64_t j0 = g0, s = 0; j0 < g1; j0 += CH, ++s) {
                const int n = (int)(g1 - j0 < CH ? g1 - j0 : CH);
                const int64_t p0 = i * W + j0;
                const SUF(Chunk)* restrict cp = &cg[s];
                if (a->ex_index) SUF(put_taps)(cp, K, HW, b, p0, n, a->ex_index, a->ex_weight, a->ex_valid, a->ex_coords);
                for (int t = 0; t < n; ++t) valid_out[b * HW + p0 + t] = (uint8_t)cp->v[t];
                const int32_t* qs[4]; const T_* ws[4];
                for (int k = 0; k < K; ++k) { SUF(win_prepare)(cp->q[k], n, PHW, &win[k]); qs[k] = cp->q[k]; ws[k] = cp->w[k]; }
                for (int64_t c0 = 0; c0 < S; c0 += TAKE_M) {
                    const int m = (int)(S - c0 < TAKE_M ? S - c0 : TAKE_M);
                    const T_* planes[TAKE_M];
                    for (int j = 0; j < m; ++j) planes[j] = state + (b * S + c0 + j) * PHW;
                    SUF(weighted_take)(planes, m, (int)K, qs, ws, win, n, g, acc);
                    for (int j = 0; j < m; ++j) {
                        const T_* restrict fv = acc + j * CH;
                        T_* restrict o = fetched + (b * S + c0 + j) * HW + p0;
                        for (int t = 0; t < n; ++t) o[t] = cp->v[t] ? fv[t] : 0;
                    }
                }
            }
        }
    }
#if FASTWIN_
    _mm_sfence();  /* the exported taps' streaming stores are done before anyone reads them */
#endif
}

/* one ReprojectionCache frame on taps computed before (shared with other techniques): the packed
   state (B, S, PH, PW) read through index / weight (B, K, H, W) and valid (B, H, W) uint8, blended
   with the sample into out (B, S, H, W): cache_step without its taps (the same arithmetic) */
void SUF(fetch_blend)(int64_t H, int64_t W, int64_t PH, int64_t PW, int64_t K, int64_t C, int moments,
                     const T_* state, const int64_t* restrict index, const T_* restrict weight,
                     const uint8_t* restrict valid, const T_* sample, double alpha_d, int use_length,
                     double max_len_d, T_* restrict out, uint8_t* restrict valid_out, T_* restrict alpha_out,
                     int64_t r0, int64_t r1) {
    const int64_t HW = H * W, PHW = PH * PW;
    const int64_t S = C * (moments ? 2 : 1) + 2;
    const T_ alpha = (T_)alpha_d, max_len = (T_)max_len_d;
    SUF(Chunk) cg[CSG];
    for (int64_t bi = r0; bi < r1; ++bi) {  /* rows r0 .. r1-1 of the B*H rows */
        const int64_t b = bi / H, i = bi % H;
        for (int64_t g0 = 0; g0 < W; g0 += CH * CSG) {
            const int64_t g1 = g0 + CH * CSG < W ? g0 + CH * CSG : W;
            for (int64_t j0 = g0, s = 0; j0 < g1; j0 += CH, ++s) {  /* the group's taps first */
                const int n = (int)(g1 - j0 < CH ? g1 - j0 : CH);
                const int64_t p0 = i * W + j0;
                SUF(Chunk)* restrict c = &cg[s];
                for (int k = 0; k < K; ++k) {
                    const int64_t* restrict ix = index + (b * K + k) * HW + p0;
                    const T_* restrict wk = weight + (b * K + k) * HW + p0;
                    for (int t = 0; t < n; ++t) { c->q[k][t] = (int32_t)ix[t]; c->w[k][t] = wk[t]; }
                }
                for (int t = 0; t < n; ++t) c->v[t] = valid[b * HW + p0 + t] != 0;
            }
            for (int64_t j0 = g0, s = 0; j0 < g1; j0 += CH, ++s) {
                const int n = (int)(g1 - j0 < CH ? g1 - j0 : CH);
                const int64_t p0 = i * W + j0;
                SUF(blend_chunk)(&cg[s], (int)K, b, p0, n, HW, PHW, C, moments, state + b * S * PHW, sample, alpha,
                                 use_length, max_len, out + b * S * HW + p0, valid_out, alpha_out);
            }
        }
    }
#if FASTWIN_
    _mm_sfence();  /* the streaming stores (SUF(put)) are done before anyone reads the outputs */
#endif
}

/* ReprojectionCache's blend over a history already fetched through shared taps: cache_step's
   arithmetic after its fetch, as its own pass. fetched (B, S, H, W) = [mean C | m2 C if moments |
   length | weight_sq], 0 at misses; sample (B, C, H, W); valid (B, H, W) uint8 hits; shaded
   (B, H, W) uint8 or NULL: a hit outside it keeps its fetched history unchanged, alpha 0 (its sample
   is not read); out (B, S, H, W), alpha_out (B, H, W). out may be fetched itself (in place: a static
   frame's history left where it was; every pixel is read before it is written, and a chunk whose
   pixels all keep their history is not read at all, its alpha set to 0). */
void SUF(blend_step)(int64_t H, int64_t W, int64_t C, int moments, const T_* fetched,
                    const T_* restrict sample, const uint8_t* restrict valid, const uint8_t* restrict shaded,
                    double alpha_d, int use_length, double max_len_d, T_* out,
                    T_* restrict alpha_out, int64_t r0, int64_t r1) {
    const int64_t HW = H * W, S = C * (moments ? 2 : 1) + 2;
    const T_ alpha = (T_)alpha_d, max_len = (T_)max_len_d;
    const int in_place = (const T_*)out == fetched;
    for (int64_t bi = r0; bi < r1; ++bi) {  /* rows r0 .. r1-1 of the B*H rows */
        const int64_t b = bi / H, i = bi % H, p = b * HW + i * W;
        const T_* f = fetched + b * S * HW + i * W;
        T_* o = out + b * S * HW + i * W;
        for (int64_t j0 = 0; j0 < W; j0 += CH) {
            const int n = (int)(W - j0 < CH ? W - j0 : CH);
            const uint8_t* restrict v = valid + p + j0;
            const T_* fl = f + (S - 2) * HW + j0;
            const T_* fw = f + (S - 1) * HW + j0;
            T_* ol = o + (S - 2) * HW + j0;
            T_* ow = o + (S - 1) * HW + j0;
            T_* restrict ao = alpha_out + p + j0;
            T_ al[CH];
            int32_t kp[CH], hv[CH];
            int kept = 1;
            for (int t = 0; t < n; ++t) {
                hv[t] = v[t] != 0;
                kp[t] = shaded ? (hv[t] & (shaded[p + j0 + t] == 0)) : 0;
                kept &= kp[t];
            }
            if (in_place && kept) {  /* every pixel keeps its history, which is already in out */
                for (int t = 0; t < n; ++t) ao[t] = 0;
                continue;
            }
            for (int t = 0; t < n; ++t)
                al[t] = SUF(blend_weights)(hv[t], kp[t], fl[t], fw[t], alpha, use_length, max_len, &ol[t], &ow[t],
                                           &ao[t]);
            for (int64_t ch = 0; ch < C * (moments ? 2 : 1); ++ch) {
                const int sq = ch >= C;
                const T_* fc = f + ch * HW + j0;
                const T_* restrict sm = sample + (b * C + (sq ? ch - C : ch)) * HW + i * W + j0;
                T_* oc = o + ch * HW + j0;
                for (int t = 0; t < n; ++t) {
                    const T_ s = sq ? sm[t] * sm[t] : sm[t];
                    const T_ e = SUF(lerp)(hv[t] ? fc[t] : 0, s, al[t]);
                    oc[t] = kp[t] ? fc[t] : e;
                }
            }
        }
    }
}

/* tctorch.core.reproject.motion_from_depth fused: the backward motion (B, 2, H, W) and previous-view
   depth (B, 1, H, W) of depth (B, 1, H, W), every operation in the order and type of the torch
   code (the relative transform in the rows of P as float64 made T_ by the caller), so the results
   differ from it only in the 3x3 product (a fixed left-to-right sum here, BLAS's order there).
   P (B, 27) per batch element: jitter x, y; the current camera's fx, fy, cx, cy, skew; the
   3x4 rows of view_from_view - I; the previous camera's fx, skew, fy; and the differences of the
   two intrinsics (previous - current) at (0,0), (0,1), (0,2), (1,1), (1,2). */
void SUF(motion_from_depth)(int64_t B, int64_t H, int64_t W, const T_* restrict depth, const T_* restrict P,
                           int ortho, T_* restrict motion, T_* restrict prev_depth, int64_t r0, int64_t r1) {
    const T_ half = (T_)0.5, inf = (T_)INFINITY;
    (void)B;
    for (int64_t bi = r0; bi < r1; ++bi) {  /* rows r0 .. r1-1 of the B*H rows */
        const int64_t b = bi / H, i = bi % H, HW = H * W;
        const T_* p = P + b * 27;
        const T_ jx = p[0], jy = p[1], fx = p[2], fy = p[3], cx = p[4], cy = p[5], sk = p[6];
        const T_* m = p + 7;
        const T_ kp00 = p[19], kp01 = p[20], kp11 = p[21];
        const T_ dk00 = p[22], dk01 = p[23], dk02 = p[24], dk11 = p[25], dk12 = p[26];
        const T_ gy = ((T_)(int32_t)i + half) + jy;
        const T_ yv = (gy - cy) / fy;
        const T_ syv = sk * yv;
        const T_* restrict zr = depth + b * HW + i * W;
        T_* restrict mx_o = motion + b * 2 * HW + i * W;
        T_* restrict my_o = mx_o + HW;
        T_* restrict pz_o = prev_depth + b * HW + i * W;
        for (int64_t j = 0; j < W; ++j) {
            T_ z = zr[j];
            int fg = (FABS_(z) <= MAXV_) & (z > 0);
            z = fg ? z : (T_)1;
            T_ gx = ((T_)(int32_t)j + half) + jx;
            T_ xv = ((gx - cx) - syv) / fx;
            T_ x0 = ortho ? xv : xv * z, x1 = ortho ? yv : yv * z;
            T_ d0 = ((x0 * m[0] + x1 * m[1]) + z * m[2]) + m[3];
            T_ d1 = ((x0 * m[4] + x1 * m[5]) + z * m[6]) + m[7];
            T_ d2 = ((x0 * m[8] + x1 * m[9]) + z * m[10]) + m[11];
            T_ zp = z + d2;
            T_ du = ortho ? d0 : (d0 - xv * d2) / zp;
            T_ dv = ortho ? d1 : (d1 - yv * d2) / zp;
            int ok = fg & (ortho | (zp > 0));
            T_ mx = (((kp00 * du + kp01 * dv) + dk00 * xv) + dk01 * yv) + dk02;
            T_ my = (kp11 * dv + dk11 * yv) + dk12;
            mx_o[j] = ok ? mx : 0; my_o[j] = ok ? my : 0; pz_o[j] = ok ? zp : inf;
        }
    }
}

"""Optional native CPU kernels for :mod:`tctorch.core.reproject` (taps + fetch in one pass each).

The torch implementation in :mod:`tctorch.core.reproject` is the reference: portable, any device,
differentiable. These kernels compute exactly the same thing (same operation order, no FMA
contraction, so the results agree to the last bit in practice) for contiguous CPU float32 /
float64 tensors without gradients, in one pass over the pixels (in row bands, handed out to
torch's thread count as the threads come free) instead of ~100 tensor passes. On AVX-512 CPUs
the float32 kernels read the previous frame's planes through small windows (two loads and a
permute per 16 taps instead of a gather) and write full output chunks with streaming stores;
elsewhere plain C loops read and write the same elements. They are a C source compiled once with the system C
compiler (``cc``/``gcc``) into a per-user cache directory and loaded with ``ctypes`` by the shared loader
:mod:`tctorch.core.native`; when no compiler is found, compilation
fails, or ``TCTORCH_NATIVE=0`` is set, :func:`available` is False and callers use the torch path.

Nothing here is public API; :func:`tctorch.core.reproject.native_available` reports the state.
"""

from __future__ import annotations

import ctypes
import itertools
import os
import threading

import torch

from .native import NativeLibrary

_BODY = r"""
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
} Args_SUF;

typedef struct { int32_t q[4][CH]; T_ w[4][CH]; int32_t v[CH]; T_ qx[CH], qy[CH]; } Chunk_SUF;

/* scale * (one-sided-min |dz/dx| + |dz/dy|) of z (H, W) at row i, columns j0 .. j0+n-1; a
   neighbour counts if finite and of the same id (ids may be NULL); an extremum has no slope */
static inline T_ axis_slope_SUF(T_ c, T_ f, T_ b, T_ pen_f, T_ pen_b) {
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
static inline T_ slope_px_SUF(const T_* restrict r, const int32_t* restrict ri, int64_t W, int64_t j, int64_t ju,
                              int64_t jd, int hu, int hd, T_ scale) {
    const T_ inf = (T_)INFINITY;
    int64_t jr = j + 1 < W ? j + 1 : j, jl = j > 0 ? j - 1 : j;
    int ur = j + 1 < W, ul = j > 0, uu = hu, ud = hd;
    if (ri) { int32_t ci = ri[j]; ur &= ri[jr] == ci; ul &= ri[jl] == ci; uu &= ri[j + ju] == ci; ud &= ri[j + jd] == ci; }
    T_ c = r[j];
    T_ ax = axis_slope_SUF(c, r[jr], r[jl], ur ? 0 : inf, ul ? 0 : inf);
    T_ ay = axis_slope_SUF(c, r[j + jd], r[j + ju], ud ? 0 : inf, uu ? 0 : inf);
    return scale * (ax + ay);
}

/* out[t] = the slope of pixel (i, j0 + t), t < n; with hit (this chunk's hits, may be NULL) the
   sign bit of out carries !hit (the slope itself is >= +0, so |out| is the slope, bit for bit).
   The interior columns (both horizontal neighbours exist) are one branch-free loop of
   contiguous loads; the first and last columns take the general form. */
static void slope_row_SUF(const T_* restrict z, const int32_t* restrict ids, int64_t H, int64_t W, int64_t i,
                          int64_t j0, int n, T_ scale, const uint8_t* restrict hit, T_* restrict out) {
    const T_ inf = (T_)INFINITY;
    const T_* r = z + i * W;
    const int64_t ju = i > 0 ? -W : 0, jd = i + 1 < H ? W : 0;
    const int hu = i > 0, hd = i + 1 < H;
    const T_ pu = hu ? 0 : inf, pd = hd ? 0 : inf;
    const int32_t* ri = ids ? ids + i * W : 0;
    int t0 = 0, t1 = n;
    if (n > 0 && j0 == 0) { out[0] = slope_px_SUF(r, ri, W, 0, ju, jd, hu, hd, scale); t0 = 1; }
    if (t1 > t0 && j0 + n == W) { out[n - 1] = slope_px_SUF(r, ri, W, W - 1, ju, jd, hu, hd, scale); t1 = n - 1; }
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
            T_ ax = axis_slope_SUF(c, rc[t + 1], rc[t - 1], pr, pl);
            T_ ay = axis_slope_SUF(c, rdn[t], rup[t], pdd, puu);
            out[t] = scale * (ax + ay);
        }
    } else {
        for (int t = t0; t < t1; ++t) {
            T_ c = rc[t];
            T_ ax = axis_slope_SUF(c, rc[t + 1], rc[t - 1], 0, 0);
            T_ ay = axis_slope_SUF(c, rdn[t], rup[t], pd, pu);
            out[t] = scale * (ax + ay);
        }
    }
    if (hit) for (int t = 0; t < n; ++t) out[t] = COPYSIGN_(out[t], hit[t] ? (T_)1 : (T_)-1);
}

void slope_map_SUF(int64_t B, int64_t H, int64_t W, const T_* z, const int32_t* ids, const uint8_t* hit,
                   double scale_d, T_* out, int64_t r0, int64_t r1) {
    const T_ scale = (T_)scale_d;
    for (int64_t bi = r0; bi < r1; ++bi) {  /* rows r0 .. r1-1 of the B*H rows */
        int64_t b = bi / H, i = bi % H;
        for (int64_t j0 = 0; j0 < W; j0 += CH) {
            int n = (int)(W - j0 < CH ? W - j0 : CH);
            slope_row_SUF(z + b * H * W, ids ? ids + b * H * W : 0, H, W, i, j0, n, scale,
                          hit ? hit + b * H * W + i * W + j0 : 0, out + b * H * W + i * W + j0);
        }
    }
}

/* dst[0 .. n-1] = src: a chunk of an output plane. A full chunk on a 64-byte boundary is written
   with streaming stores (float32, AVX-512): the frame's outputs are far larger than the caches
   and are read again only at the next frame, so they skip the read-for-ownership of a plain store.
   cache_step ends with a store fence, before its results are used. */
static inline void put_SUF(T_* restrict dst, const T_* restrict src, int n) {
#if FASTWIN_
    if (n == CH && ((uintptr_t)dst & 63) == 0) {
        for (int t = 0; t < CH; t += 16) _mm512_stream_ps(dst + t, _mm512_loadu_ps(src + t));
        return;
    }
#endif
    for (int t = 0; t < n; ++t) dst[t] = src[t];
}

/* prefetch the CH elements (of elem bytes) at base + off; base may be NULL (a layer not read) */
static inline void pf_chunk_SUF(const void* base, int64_t off, int elem) {
    if (!base) return;
    const char* p = (const char*)base + off * elem;
    for (int l = 0; l < CH * elem; l += 64) __builtin_prefetch(p + l, 0, 3);
}

/* Reading a previous-frame plane at the taps q[0 .. n-1] of a chunk. Neighbouring pixels mostly
   read neighbouring previous pixels, so (float32 on AVX-512) the taps of 16 pixels usually lie
   within 32 consecutive elements: two vector loads and a permute then replace a 16-element gather.
   The same elements are read either way (a group whose taps spread wider is gathered). */
#define WG 16  /* pixels per window group */
#define WN 32  /* elements per window */
/* Prefetch distances (elements): a frame streams ~25 planes at once, more than the hardware
   prefetchers follow; the previous planes are read about where this chunk's taps read now plus
   two chunks, the current ones one chunk ahead */
#define PF_PREV (2 * CH)
#define PF_CUR CH
typedef struct { int32_t base[CH / WG]; int32_t fit[CH / WG]; } Win_SUF;

static inline void win_prepare_SUF(const int32_t* restrict q, int n, int64_t np, Win_SUF* restrict w) {
#if FASTWIN_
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
static inline void take_SUF(const T_* restrict p, const int32_t* restrict q, const Win_SUF* restrict w, int n,
                            T_* restrict out) {
    int t = 0;
#if FASTWIN_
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

static inline void take_i32_SUF(const int32_t* restrict p, const int32_t* restrict q, const Win_SUF* restrict w,
                                int n, int32_t* restrict out) {
    int t = 0;
#if FASTWIN_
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

/* the taps of pixels (b, i, j0 .. j0+n-1): q (remapped), w (renormalised), v, qx, qy */
static inline __attribute__((always_inline)) void chunk_taps_body_SUF(const Args_SUF* restrict a, int64_t b, int64_t i, int64_t j0, int n,
                           Chunk_SUF* restrict c) {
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
        if (a->ze) { const T_* ze = a->ze + b * HW + p0; const T_* pz = a->pz + b * PHW + p0;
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
        if (slope_on) slope_row_SUF(z, a->idcur ? a->idcur + b * HW : 0, H, W, i, j0, n, a->slope_scale, 0, cs);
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
        Win_SUF win;
        win_prepare_SUF(q, n, PHW, &win);
        if (a->ze) {
            T_ pz[CH], ps[CH];  /* the taps' cached depth and slope */
            take_SUF(a->pz + b * PHW, q, &win, n, pz);
            if (slope_on) {
                take_SUF(a->pslope + b * PHW, q, &win, n, ps);
                if (a->slope_hit) for (int t = 0; t < n; ++t) {  /* the tap's hit is the slope's sign */
                    T_ zt = pz[t], dz = zt - ze[t], praw = ps[t], pst = FABS_(praw);
                    T_ ak = allow[t] + (cs[t] > pst ? cs[t] : pst), ao = allow[t] + pst;
                    int zok = (FABS_(dz) <= ak) | (zt == ze[t]);
                    ok[t] &= zok & (no_phit | (COPYSIGN_(one, praw) > 0));
                    occ[t] += ((!zok) & (dz < 0)) ? w[t] : 0; front[t] = zok & (dz < -ao); }
                else for (int t = 0; t < n; ++t) {
                    T_ zt = pz[t], dz = zt - ze[t], pst = ps[t];
                    T_ ak = allow[t] + (cs[t] > pst ? cs[t] : pst), ao = allow[t] + pst;
                    int zok = (FABS_(dz) <= ak) | (zt == ze[t]);
                    ok[t] &= zok; occ[t] += ((!zok) & (dz < 0)) ? w[t] : 0; front[t] = zok & (dz < -ao); }
            } else {
                for (int t = 0; t < n; ++t) {
                    T_ zt = pz[t], dz = zt - ze[t];
                    int zok = (FABS_(dz) <= allow[t]) | (zt == ze[t]);
                    ok[t] &= zok; occ[t] += ((!zok) & (dz < 0)) ? w[t] : 0; front[t] = zok & (dz < -allow[t]); }
            }
        }
        if (a->pn) {
            const T_* pn = a->pn + b * 3 * PHW;
            T_ n0[CH], n1[CH], n2[CH];
            take_SUF(pn, q, &win, n, n0); take_SUF(pn + PHW, q, &win, n, n1); take_SUF(pn + 2 * PHW, q, &win, n, n2);
            const T_* c0 = a->ncur + b * 3 * HW + p0; const T_* c1 = c0 + HW; const T_* c2 = c1 + HW;
            const T_ cosmin = a->cosmin;
            for (int t = 0; t < n; ++t) {
                T_ dot = n0[t] * c0[t] + n1[t] * c1[t]; dot = dot + n2[t] * c2[t];
                ok[t] &= dot >= cosmin; }
        }
        if (a->pid) { int32_t pi[CH]; const int32_t* ci = a->idcur + b * HW + p0;
            take_i32_SUF(a->pid + b * PHW, q, &win, n, pi);
            if (a->ze) for (int t = 0; t < n; ++t) { int same = pi[t] == ci[t]; ok[t] &= same;
                occ[t] += ((!same) & front[t]) ? w[t] : 0; }  /* another object's tap in front */
            else for (int t = 0; t < n; ++t) ok[t] &= pi[t] == ci[t]; }
        if (a->phit && !(slope_on && a->slope_hit)) {  /* else read with the slope */
            const uint8_t* ph = a->phit + b * PHW; for (int t = 0; t < n; ++t) ok[t] &= ph[q[t]] != 0; }
        for (int t = 0; t < n; ++t) { w[t] = ok[t] ? w[t] : 0; total[t] += w[t]; }
    }
    const int no_occ = a->ze == 0;
    const T_ occmax = a->occmax, thresh = a->thresh;
    for (int t = 0; t < n; ++t) cv[t] = cv[t] & ((occ[t] <= occmax) | no_occ) & (total[t] >= thresh);
    for (int k = 0; k < K; ++k) { T_* restrict w = c->w[k];
        for (int t = 0; t < n; ++t) w[t] = cv[t] ? w[t] / total[t] : 0; }
    if (K > 1) {
        T_ bw[CH]; int32_t bq[CH];
        for (int t = 0; t < n; ++t) { bw[t] = c->w[0][t]; bq[t] = c->q[0][t]; }
        for (int k = 1; k < K; ++k) {  /* first maximum, as torch.argmax */
            const T_* restrict wk = c->w[k]; const int32_t* restrict qk = c->q[k];
            for (int t = 0; t < n; ++t) { int gt = wk[t] > bw[t]; bw[t] = gt ? wk[t] : bw[t]; bq[t] = gt ? qk[t] : bq[t]; } }
        for (int k = 0; k < K; ++k) {
            const T_* restrict wk = c->w[k]; int32_t* restrict qk = c->q[k];
            for (int t = 0; t < n; ++t) qk[t] = wk[t] > 0 ? qk[t] : bq[t]; }
    }
}

/* chunk_taps_body for a full chunk (n = CH: constant trip counts) and for a row's last one */
static __attribute__((noinline)) void chunk_taps_full_SUF(const Args_SUF* restrict a, int64_t b, int64_t i,
                                                          int64_t j0, Chunk_SUF* restrict c) {
    chunk_taps_body_SUF(a, b, i, j0, CH, c);
}

static __attribute__((noinline)) void chunk_taps_part_SUF(const Args_SUF* restrict a, int64_t b, int64_t i,
                                                          int64_t j0, int n, Chunk_SUF* restrict c) {
    chunk_taps_body_SUF(a, b, i, j0, n, c);
}

static inline void chunk_taps_SUF(const Args_SUF* restrict a, int64_t b, int64_t i, int64_t j0, int n,
                                  Chunk_SUF* restrict c) {
    if (n == CH) chunk_taps_full_SUF(a, b, i, j0, c); else chunk_taps_part_SUF(a, b, i, j0, n, c);
}

void taps_SUF(const Args_SUF* a_in, int64_t* restrict index, T_* restrict weight,
              uint8_t* restrict valid_out, T_* restrict coords, int64_t r0, int64_t r1) {
    const Args_SUF la = *a_in; const Args_SUF* a = &la;
    const int64_t H = a->H, W = a->W, K = a->K, HW = H * W;
    for (int64_t bi = r0; bi < r1; ++bi) {  /* rows r0 .. r1-1 of the B*H rows */
        int64_t b = bi / H, i = bi % H;
        Chunk_SUF c;
        for (int64_t j0 = 0; j0 < W; j0 += CH) {
            int n = (int)(W - j0 < CH ? W - j0 : CH);
            chunk_taps_SUF(a, b, i, j0, n, &c);
            int64_t p0 = i * W + j0;
            for (int k = 0; k < K; ++k) { int64_t* ix = index + (b * K + k) * HW + p0; T_* wt = weight + (b * K + k) * HW + p0;
                for (int t = 0; t < n; ++t) { ix[t] = c.q[k][t]; wt[t] = c.w[k][t]; } }
            for (int t = 0; t < n; ++t) { valid_out[b * HW + p0 + t] = (uint8_t)c.v[t];
                coords[b * 2 * HW + p0 + t] = c.qx[t]; coords[(b * 2 + 1) * HW + p0 + t] = c.qy[t]; }
        }
    }
}

void fetch_SUF(int64_t B, int64_t C, int64_t H, int64_t W, int64_t PH, int64_t PW, int64_t K,
               const T_* restrict hist, const int64_t* restrict index, const T_* restrict weight,
               const uint8_t* restrict valid, T_* restrict out,
               int64_t r0, int64_t r1) {
    const int64_t HW = H * W, PHW = PH * PW;
    for (int64_t bi = r0; bi < r1; ++bi) {  /* rows r0 .. r1-1 of the B*H rows */
        int64_t b = bi / H, i = bi % H;
        const int64_t* ix = index + b * K * HW + i * W;
        const T_* wt = weight + b * K * HW + i * W;
        const uint8_t* v = valid + b * HW + i * W;
        for (int64_t c = 0; c < C; ++c) {
            const T_* h = hist + (b * C + c) * PHW;
            T_* o = out + (b * C + c) * HW + i * W;
            for (int64_t j = 0; j < W; ++j) o[j] = h[ix[j]] * wt[j];
            for (int64_t k = 1; k < K; ++k)
                for (int64_t j = 0; j < W; ++j) o[j] = o[j] + h[ix[k * HW + j]] * wt[k * HW + j];
            for (int64_t j = 0; j < W; ++j) o[j] = v[j] ? o[j] : 0;
        }
    }
}

/* one chunk of a cache_step row (n = CH for all but a row's last chunk: inlined twice, so that
   the full chunks run with a constant trip count) */
static inline __attribute__((always_inline)) void cache_chunk_body_SUF(
        const Args_SUF* restrict a, int64_t b, int64_t i, int64_t j0, const int n, int64_t C, int moments,
        const T_* restrict st, const T_* restrict sample, T_ alpha, int use_length, T_ max_len,
        T_* restrict out, uint8_t* restrict valid_out, T_* restrict alpha_out) {
    const int64_t H = a->H, W = a->W, HW = H * W, PHW = a->PH * a->PW;
    const int K = (int)a->K;
    const int64_t S = C * (moments ? 2 : 1) + 2;
    const T_ one = (T_)1, half = (T_)0.5;
    Chunk_SUF c;
    const int64_t p0 = i * W + j0;
    T_* o = out + b * S * HW + p0;
    {   /* the next chunk's current-frame inputs */
        const int64_t q = b * HW + p0 + PF_CUR, e = (int64_t)sizeof(T_);
        pf_chunk_SUF(a->motion, q + b * HW, e); pf_chunk_SUF(a->motion, q + (b + 1) * HW, e);
        pf_chunk_SUF(a->ze, q, e); pf_chunk_SUF(a->idcur, q, 4); pf_chunk_SUF(a->hcur, q, 1); pf_chunk_SUF(a->cur_hit, q, 1);
        if (a->ncur) for (int cc = 0; cc < 3; ++cc) pf_chunk_SUF(a->ncur, q + (2 * b + cc) * HW, e);
        for (int64_t cc = 0; cc < C; ++cc) pf_chunk_SUF(sample, q + (b * (C - 1) + cc) * HW, e);
        pf_chunk_SUF(a->cur_depth, q + W, e);  /* the slope map's row below */
    }
    chunk_taps_SUF(a, b, i, j0, n, &c);
    T_ fv[CH], len[CH], wsq[CH], al[CH];
    /* length and weight_sq */
    const T_* restrict hl = st + (S - 2) * PHW;
    const T_* restrict hw = st + (S - 1) * PHW;
    const int32_t* restrict cv = c.v;
    Win_SUF win[4];
    T_ g0[CH], g1[CH];
    for (int k = 0; k < K; ++k) {
        const int32_t* restrict qk = c.q[k]; const T_* restrict wk = c.w[k];
        win_prepare_SUF(qk, n, PHW, &win[k]);
        take_SUF(hl, qk, &win[k], n, g0); take_SUF(hw, qk, &win[k], n, g1);
        if (k == 0) for (int t = 0; t < n; ++t) { len[t] = g0[t] * wk[t]; wsq[t] = g1[t] * wk[t]; }
        else for (int t = 0; t < n; ++t) { len[t] = len[t] + g0[t] * wk[t]; wsq[t] = wsq[t] + g1[t] * wk[t]; }
    }
    T_* restrict ol = o + (S - 2) * HW;
    T_* restrict ow = o + (S - 1) * HW;
    T_* restrict ao = alpha_out + b * HW + p0;
    uint8_t* restrict vo = valid_out + b * HW + p0;
    for (int t = 0; t < n; ++t) {
        int v = cv[t];
        T_ L = (v ? len[t] : 0) + one; L = L > max_len ? max_len : L;
        T_ r = one / L; r = r < alpha ? alpha : r;
        T_ A = use_length ? r : alpha; A = v ? A : one;
        T_ om = one - A;
        len[t] = L;
        wsq[t] = (om * om) * (v ? wsq[t] : 0) + A * A;
        al[t] = A; vo[t] = (uint8_t)v;
    }
    put_SUF(ol, len, n); put_SUF(ow, wsq, n); put_SUF(ao, al, n);
    for (int64_t ch = 0; ch < C * (moments ? 2 : 1); ++ch) {
        const int64_t cs = ch < C ? ch : ch - C;
        const int sq = ch >= C;
        const T_* restrict pm = st + ch * PHW;
        const T_* restrict sm = sample + (b * C + cs) * HW + p0;
        for (int k = 0; k < K; ++k) {
            const int32_t* restrict qk = c.q[k]; const T_* restrict wk = c.w[k];
            take_SUF(pm, qk, &win[k], n, g0);
            if (k == 0) for (int t = 0; t < n; ++t) fv[t] = g0[t] * wk[t];
            else for (int t = 0; t < n; ++t) fv[t] = fv[t] + g0[t] * wk[t];
        }
        T_* restrict oc = o + ch * HW;
        for (int t = 0; t < n; ++t) {
            T_ s = sq ? sm[t] * sm[t] : sm[t];
            T_ h = cv[t] ? fv[t] : 0, A = al[t];
            /* torch.lerp's formula */
            fv[t] = (FABS_(A) < half) ? h + A * (s - h) : s - (s - h) * (one - A);
        }
        put_SUF(oc, fv, n);
    }
    /* this frame's layers, stored for the next frame's tests */
    const int64_t bp = b * HW + p0;
    if (a->st_hit) for (int t = 0; t < n; ++t) a->st_hit[bp + t] = a->cur_hit[bp + t];
    if (a->st_depth) for (int t = 0; t < n; ++t) a->st_depth[bp + t] = a->cur_depth[bp + t];
    if (a->st_slope) {
        slope_row_SUF(a->cur_depth + b * HW, a->idcur ? a->idcur + b * HW : 0, H, W, i, j0, n, a->slope_scale,
                      a->st_slope_hit ? a->cur_hit + bp : 0, fv);
        put_SUF(a->st_slope + bp, fv, n);
    }
    if (a->st_id) for (int t = 0; t < n; ++t) a->st_id[bp + t] = a->idcur[bp + t];
    if (a->st_normal) for (int cc = 0; cc < 3; ++cc) {
        const T_* src = a->ncur + (b * 3 + cc) * HW + p0; T_* dst = a->st_normal + (b * 3 + cc) * HW + p0;
        for (int t = 0; t < n; ++t) dst[t] = src[t]; }
}

static __attribute__((noinline)) void cache_chunk_full_SUF(
        const Args_SUF* restrict a, int64_t b, int64_t i, int64_t j0, int64_t C, int moments,
        const T_* restrict st, const T_* restrict sample, T_ alpha, int use_length, T_ max_len,
        T_* restrict out, uint8_t* restrict valid_out, T_* restrict alpha_out) {
    cache_chunk_body_SUF(a, b, i, j0, CH, C, moments, st, sample, alpha, use_length, max_len, out, valid_out,
                         alpha_out);
}

static __attribute__((noinline)) void cache_chunk_part_SUF(
        const Args_SUF* restrict a, int64_t b, int64_t i, int64_t j0, int n, int64_t C, int moments,
        const T_* restrict st, const T_* restrict sample, T_ alpha, int use_length, T_ max_len,
        T_* restrict out, uint8_t* restrict valid_out, T_* restrict alpha_out) {
    cache_chunk_body_SUF(a, b, i, j0, n, C, moments, st, sample, alpha, use_length, max_len, out, valid_out,
                         alpha_out);
}

/* 1 when every |x[k]| <= tol (NaN fails), k < n; scans in blocks and stops at the first block
   with a value beyond: a moving frame costs one block, only a static one the whole array */
int all_within_SUF(const T_* restrict x, int64_t n, double tol_d) {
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
void cache_step_SUF(const Args_SUF* a_in, int64_t C, int moments, const T_* state, const T_* sample,
                    double alpha_d, int use_length, double max_len_d, T_* restrict out,
                    uint8_t* restrict valid_out, T_* restrict alpha_out, int64_t r0, int64_t r1) {
    const Args_SUF la = *a_in; const Args_SUF* a = &la;
    const int64_t H = a->H, W = a->W, PHW = a->PH * a->PW;
    const int64_t S = C * (moments ? 2 : 1) + 2;
    const T_ alpha = (T_)alpha_d, max_len = (T_)max_len_d;
    for (int64_t bi = r0; bi < r1; ++bi) {  /* rows r0 .. r1-1 of the B*H rows */
        int64_t b = bi / H, i = bi % H;
        const T_* st = state + b * S * PHW;
        for (int64_t j0 = 0; j0 < W; j0 += CH) {
            if (W - j0 >= CH)
                cache_chunk_full_SUF(a, b, i, j0, C, moments, st, sample, alpha, use_length, max_len, out,
                                     valid_out, alpha_out);
            else
                cache_chunk_part_SUF(a, b, i, j0, (int)(W - j0), C, moments, st, sample, alpha, use_length,
                                     max_len, out, valid_out, alpha_out);
        }
    }
#if FASTWIN_
    _mm_sfence();  /* the streaming stores (put_SUF) are done before anyone reads the outputs */
#endif
}
"""

_HEAD = """
#include <stdint.h>
#include <math.h>
#include <float.h>
#if defined(__AVX512F__)
#include <immintrin.h>
#define HAVE_WIN 1  /* window reads of the taps (see take_*) */
#else
#define HAVE_WIN 0
#endif
#define CH 64  /* pixels per chunk: the stage arrays stay in L1 */
"""


def _instantiate(ctype: str, suffix: str, floor: str, fabs: str, copysign: str, maxv: str) -> str:
    return (_BODY.replace("T_", ctype).replace("_SUF", "_" + suffix).replace("FLOOR_", floor)
            .replace("FABS_", fabs).replace("COPYSIGN_", copysign).replace("MAXV_", maxv)
            .replace("FASTWIN_", "HAVE_WIN" if ctype == "float" else "0"))


_SRC = (_HEAD + _instantiate("float", "f32", "floorf", "fabsf", "copysignf", "FLT_MAX")
        + _instantiate("double", "f64", "floor", "fabs", "copysign", "DBL_MAX"))

# -ffp-contract=off: no fused multiply-add (the torch reference's rounding); -fno-trapping-math:
# no FP traps are enabled, so selects on float compares may be vectorized (results unchanged);
# -mprefer-vector-width=512: gcc picks 256-bit vectors on AVX-512 CPUs by default, and the full
# width ran the 1080p cache step ~10% faster here (no effect on other CPUs; results unchanged:
# every operation is per pixel)
_FLAGS = ["-O3", "-march=native", "-mprefer-vector-width=512", "-fPIC", "-shared", "-ffp-contract=off",
          "-fno-fast-math", "-fno-trapping-math", "-std=c11"]
_lock = threading.Lock()  # guards the band thread pool
_lib = None  # the loaded library once available() said so


def _sig(h, name, argtypes):
    f = getattr(h, name)
    f.argtypes = argtypes
    f.restype = None


def _args_struct(ctype):
    vp = ctypes.c_void_p

    class Args(ctypes.Structure):
        _fields_ = [("B", ctypes.c_int64), ("H", ctypes.c_int64), ("W", ctypes.c_int64),
                    ("PH", ctypes.c_int64), ("PW", ctypes.c_int64), ("K", ctypes.c_int64),
                    ("motion", vp), ("ze", vp), ("ncur", vp), ("idcur", vp), ("hcur", vp),
                    ("pz", vp), ("pslope", vp), ("pn", vp), ("pid", vp), ("phit", vp),
                    ("outside", ctypes.c_int), ("tol", ctype), ("slope_scale", ctype),
                    ("cosmin", ctype), ("thresh", ctype), ("occmax", ctype), ("identity", ctypes.c_int),
                    ("slope_hit", ctypes.c_int),
                    ("cur_depth", vp), ("cur_hit", vp), ("st_depth", vp), ("st_normal", vp),
                    ("st_slope", vp), ("st_id", vp), ("st_hit", vp), ("st_slope_hit", ctypes.c_int)]

    return Args


_ArgsF32 = _args_struct(ctypes.c_float)
_ArgsF64 = _args_struct(ctypes.c_double)


def _declare(h: ctypes.CDLL) -> None:
    i64, i32, dbl, vp = ctypes.c_int64, ctypes.c_int, ctypes.c_double, ctypes.c_void_p
    for suf, args in (("f32", _ArgsF32), ("f64", _ArgsF64)):
        ap = ctypes.POINTER(args)
        _sig(h, "slope_map_" + suf, [i64] * 3 + [vp, vp, vp, dbl, vp, i64, i64])
        _sig(h, "taps_" + suf, [ap, vp, vp, vp, vp, i64, i64])
        _sig(h, "fetch_" + suf, [i64] * 7 + [vp] * 5 + [i64, i64])
        _sig(h, "cache_step_" + suf, [ap, i64, i32, vp, vp, dbl, i32, dbl, vp, vp, vp, i64, i64])
        getattr(h, "all_within_" + suf).argtypes = [vp, i64, dbl]
        getattr(h, "all_within_" + suf).restype = ctypes.c_int


# compiled, cached and loaded by the shared loader (tctorch.core.native)
_LIBRARY = NativeLibrary("reproject", _SRC, _declare, flags=_FLAGS)


def available() -> bool:
    """True when the kernels are compiled and loaded (compiles on the first call)."""
    global _lib
    ok = _LIBRARY.available()
    _lib = _LIBRARY.lib if ok else None
    return ok


def error() -> str | None:
    """Why the kernels are unavailable (None when they are, or were not tried)."""
    return _LIBRARY.error()


def _ptr(t: torch.Tensor | None):
    return None if t is None else ctypes.c_void_p(t.data_ptr())


INDEX_MAX = 2 ** 31 - 1  # the kernels index an image plane with int32


def size_ok(*sizes: int) -> bool:
    """True when every image plane (H * W pixels) can be indexed by the kernels."""
    return all(int(s) <= INDEX_MAX for s in sizes)


def _suffix(dtype: torch.dtype) -> str:
    return "f32" if dtype == torch.float32 else "f64"


_pool = None
_pool_size = 0
ROWS_PER_TASK_MIN = 64  # rows below which a frame is not worth splitting across threads
BANDS_PER_THREAD = 8  # a split frame is cut into this many bands per thread, handed out as the
#                       threads come free: a thread slowed by another process does less of it
BAND_ROWS_MIN = 32  # but no band is thinner than this (each call has a fixed cost of ~10 us)


def _forget_pool_after_fork() -> None:
    # a forked child (DataLoader workers) inherits the pool object but not its threads
    global _pool, _pool_size, _lock
    _pool, _pool_size = None, 0
    _lock = threading.Lock()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_pool_after_fork)


def _run(fn, rows: int, *args) -> None:
    """Call ``fn(*args, r0, r1)`` over the ``rows`` image rows, split across torch's thread count.

    The bands run on Python threads (ctypes drops the GIL), not OpenMP: no second OpenMP runtime
    beside torch's, and no spinning worker threads left behind between frames. Each thread takes
    the next band when it is done with one (the bands are disjoint; results do not depend on
    which thread computed which band).
    """
    global _pool, _pool_size
    n = max(1, min(torch.get_num_threads(), rows // ROWS_PER_TASK_MIN))
    if n == 1:
        fn(*args, 0, rows)
        return
    with _lock:
        if _pool is None or _pool_size < n - 1:
            from concurrent.futures import ThreadPoolExecutor
            _pool, _pool_size = ThreadPoolExecutor(max_workers=n - 1, thread_name_prefix="tctorch-reproject"), n - 1
        pool = _pool
    bands = max(n, min(n * BANDS_PER_THREAD, rows // BAND_ROWS_MIN))
    bounds = [rows * k // bands for k in range(bands + 1)]
    next_band = itertools.count().__next__  # atomic under the GIL

    def work():
        while (k := next_band()) < bands:
            fn(*args, bounds[k], bounds[k + 1])

    futures = [pool.submit(work) for _ in range(n - 1)]
    work()  # the calling thread works too
    for f in futures:
        f.result()


def all_within(x: torch.Tensor, tol: float) -> bool:
    """``bool(|x| <= tol everywhere)`` (NaN: False; ``tol`` compared exactly, as a float64) for a
    contiguous CPU float32/float64 ``x``, stopping at the first block of values beyond ``tol``."""
    t = torch.tensor(tol, dtype=x.dtype)
    if float(t) > tol:  # the largest value of x's dtype <= tol: the same decision as in float64
        t = torch.nextafter(t, torch.zeros((), dtype=x.dtype))
    return bool(getattr(_lib, "all_within_" + _suffix(x.dtype))(_ptr(x), x.numel(), float(t)))


def slope_map(z: torch.Tensor, ids: torch.Tensor | None, scale: float, out: torch.Tensor,
              hit: torch.Tensor | None = None) -> torch.Tensor:
    """``out = scale * depth slope`` of ``z`` (B, 1, H, W) (ids int32 or None), as ``tctorch.core.reproject._depth_slope``.

    With ``hit`` ((B, 1, H, W) bool), the sign bit of ``out`` is set where ``hit`` is False (the
    slope is >= +0, so ``|out|`` is still the slope bit for bit): the form ``make_args(...,
    slope_hit=True)`` reads, which then needs no separate hit gather."""
    b, _, h, w = z.shape
    hp = None if hit is None else _ptr(hit.contiguous().view(torch.uint8))
    _run(getattr(_lib, "slope_map_" + _suffix(z.dtype)), b * h, b, h, w, _ptr(z), _ptr(ids), hp, float(scale),
         _ptr(out))
    return out


def make_args(motion, ze, ncur, idcur, hcur, pz, pslope, pn, pid, phit, outside: bool, tol: float,
              slope: float, cosmin: float, thresh: float, occ: float, k: int, prev_size, identity: bool = False,
              store=None, slope_hit: bool = False, store_slope_hit: bool = False):
    """The kernel's argument block. Every tensor contiguous, on the CPU, of the kernel dtype
    (ids int32, hits viewed as uint8), ``None`` for a disabled test; the caller keeps them alive.
    ``slope_hit``: ``pslope`` carries the previous hits in its sign (:func:`slope_map` with
    ``hit``); ``store_slope_hit``: the stored slope map of this frame is made that way."""
    b, _, h, w = motion.shape
    cls = _ArgsF32 if motion.dtype == torch.float32 else _ArgsF64
    a = cls(b, h, w, prev_size[0], prev_size[1], k, _ptr(motion), _ptr(ze), _ptr(ncur), _ptr(idcur),
            _ptr(hcur), _ptr(pz), _ptr(pslope), _ptr(pn), _ptr(pid), _ptr(phit), int(outside), tol,
            slope, cosmin, thresh, occ, int(identity), int(slope_hit))
    if store:  # {"cur_depth", "cur_hit", "depth", "normal", "slope", "object_id", "hit"} -> tensors
        for field, key in (("cur_depth", "cur_depth"), ("cur_hit", "cur_hit"), ("st_depth", "depth"),
                           ("st_normal", "normal"), ("st_slope", "slope"), ("st_id", "object_id"), ("st_hit", "hit")):
            setattr(a, field, _ptr(store.get(key)))
        a.st_slope_hit = int(store_slope_hit)
    return a


def taps(args, dtype, out):
    """Fill ``out = (index, weight, valid as uint8, coords)``."""
    index, weight, valid, coords = out
    _run(getattr(_lib, "taps_" + _suffix(dtype)), args.B * args.H, ctypes.byref(args), _ptr(index), _ptr(weight),
         _ptr(valid), _ptr(coords))


def fetch(hist: torch.Tensor, index: torch.Tensor, weight: torch.Tensor, valid: torch.Tensor, out: torch.Tensor):
    """``out`` (B, C, H, W) = the history (B, C, H', W') read through the taps (all contiguous)."""
    b, c, ph, pw = hist.shape
    k = index.shape[1]
    h, w = valid.shape[-2:]
    _run(getattr(_lib, "fetch_" + _suffix(hist.dtype)), b * h, b, c, h, w, ph, pw, k, _ptr(hist), _ptr(index),
         _ptr(weight), _ptr(valid), _ptr(out))


def cache_step(args, channels: int, moments: bool, state, sample, alpha: float, use_length: bool,
               max_length: float, out, valid, alpha_out):
    """One fused ReprojectionCache frame (taps + packed fetch + EMA); see the C source."""
    _run(getattr(_lib, "cache_step_" + _suffix(state.dtype)), args.B * args.H, ctypes.byref(args), channels,
         int(moments), _ptr(state), _ptr(sample), float(alpha), int(use_length), float(max_length), _ptr(out),
         _ptr(valid), _ptr(alpha_out))


# ------------------------------------------------------------------------------------------------
# The interface tctorch.core.reproject and tctorch.core.cache use: the run-time switch, whether
# given tensors may go to the kernels, the G-buffer layers in the form the kernels read, the
# argument block of a frame pair, and the taps of a frame pair.
_SWITCH = {"enabled": True}  # set_enabled(False) sends every caller to the torch reference


def enabled() -> bool:
    """True when the kernels are switched on and available (they compile on the first call)."""
    return _SWITCH["enabled"] and available()


def set_enabled(flag: bool) -> bool:
    """Switch the kernels on or off for every caller; returns the previous switch."""
    old = _SWITCH["enabled"]
    _SWITCH["enabled"] = bool(flag)
    return old


def usable(*tensors) -> bool:
    """True when the kernels may compute with ``tensors`` (``None`` entries skipped): switched on,
    available, every tensor on the CPU and none recording a gradient."""
    if not _SWITCH["enabled"]:
        return False
    for t in tensors:
        if t is not None and (t.device.type != "cpu" or (t.requires_grad and torch.is_grad_enabled())):
            return False
    return available()


def kernel_layer(t: torch.Tensor | None, dtype: torch.dtype) -> torch.Tensor | None:
    """A G-buffer layer as the kernels read it, contiguous: floats in ``dtype`` (the kernel's
    float32 / float64), ids as int32, hits (bool) viewed as uint8; the tensor itself when it is
    already in that form, ``None`` for ``None``."""
    if t is None:
        return None
    if t.dtype == torch.bool:
        return t.contiguous().view(torch.uint8)
    if t.is_floating_point():
        return t.to(dtype).contiguous()
    return t.to(torch.int32).contiguous()


def reprojection_args(cur, prev, s, prev_size, identity: bool = False, prev_slope=None,
                      prev_slope_hit: bool = False, store=None, store_slope_hit: bool = False):
    """The argument block of a frame pair and the tensors it points into (keep them alive while the
    kernel runs).

    ``cur(name)`` / ``prev(name)``: the layer ``name`` of the current / previous G-buffer in the
    kernels' form (:func:`kernel_layer`); only the layers the tests of ``s`` (a
    ``tctorch.core.reproject.ReprojectSettings``) read are asked for. ``prev_size``: ``(H', W')``
    of the previous G-buffer. ``prev_slope``: the previous depth's :func:`slope_map` at
    ``s.slope_scale`` (made here when ``None``); with ``prev_slope_hit`` its sign bit carries the
    previous hits. ``store`` / ``store_slope_hit``: what :func:`cache_step` writes for the next
    frame (:func:`make_args`)."""
    keep = dict(motion=cur("motion"), ze=cur("prev_depth") if s.depth else None,
                ncur=cur("normal") if s.normal else None, idcur=cur("object_id") if s.object_id else None,
                hcur=cur("hit") if s.background else None, pz=prev("depth") if s.depth else None,
                pn=prev("normal") if s.normal else None, pid=prev("object_id") if s.object_id else None,
                phit=prev("hit") if s.background else None)
    k = 1 if (s.filter == "nearest" or identity) else 4
    scale = s.slope_scale
    slope_hit = False
    if s.depth and scale > 0 and not identity:
        if prev_slope is None:
            prev_slope = slope_map(keep["pz"], keep["pid"], scale, torch.empty_like(keep["pz"]))
        else:
            slope_hit = bool(prev_slope_hit)
        keep["pslope"] = prev_slope
    else:
        keep["pslope"] = None
    args = make_args(keep["motion"], keep["ze"], keep["ncur"], keep["idcur"], keep["hcur"], keep["pz"],
                     keep["pslope"], keep["pn"], keep["pid"], keep["phit"], s.outside, s.depth_tolerance,
                     scale, s.normal_cos, s.tap_threshold, s.occluder_weight, k, prev_size, identity, store,
                     slope_hit=slope_hit, store_slope_hit=store_slope_hit)
    return args, keep


def gbuffer_taps(current, previous, s, dtype: torch.dtype):
    """The taps of ``current`` into ``previous`` (GBuffers) under ``s`` by the kernel, as the
    tensors of a ``tctorch.core.reproject.ReprojectionTaps``: ``(index (B, K, H, W) int64, weight
    (B, K, H, W) dtype, valid (B, 1, H, W) bool, coords (B, 2, H, W) dtype)``."""
    b, h, w = current.shape
    _, ph, pw = previous.shape
    k = 1 if s.filter == "nearest" else 4
    dev = current.motion.device
    index = torch.empty(b, k, h, w, dtype=torch.int64, device=dev)
    weight = torch.empty(b, k, h, w, dtype=dtype, device=dev)
    valid = torch.empty(b, 1, h, w, dtype=torch.bool, device=dev)
    coords = torch.empty(b, 2, h, w, dtype=dtype, device=dev)
    args, keep = reprojection_args(lambda name: kernel_layer(getattr(current, name), dtype),
                                   lambda name: kernel_layer(getattr(previous, name), dtype), s, (ph, pw))
    taps(args, dtype, (index, weight, valid.view(torch.uint8), coords))
    del keep
    return index, weight, valid, coords

/* SSAO's frame preparation (tctorch/techniques/ssao.py, prepare_frame) in two passes over the hit pixels
   instead of ~30 tensor passes; included by reproject.h once per float type (its macros). The torch code
   is the reference: it is written as chains of elementwise operations in a fixed order (_dot3, _mat3,
   orthonormal_basis), and this repeats them in the same float type and order, so every SSAOFrame field is
   the same bits. What torch computes with operations C cannot repeat bit for bit stays in torch and is
   passed in: the normals' 1 / sqrt (torch.rsqrt, between the two passes), the rotations' cos / sin (on
   the tile x tile table), A^-T (torch.linalg.inv, once per batch element).

   Work unit: one image row of one batch element (task t = b H + i). The hit pixels' list is the
   row-major order of the hit mask, so row i's entries are a run starting at start[t] (the hits of the
   rows before, within batch element b); the last row of each batch element also fills the padding
   entries [total[b], N) (pixel 0 at depth 1, as the torch path pads). Each row is worked in chunks of
   PREP_CH entries: a scalar loop gathers the chunk's pixels, then straight loops compute its entries
   into consecutive list positions (vectorizable).

   Parameters per batch element (params (B, PREP_PARAMS), T_): jitter (x, y), intrinsics fx, fy, cx,
   cy, skew (Camera.pixel_to_view), the view-from-world rotation R (row-major), A and t of
   pixel_from_view, M = A^-T (row-major). */

#ifndef PREP_PARAMS
#define PREP_PARAMS 37 /* tctorch.core.kernels.PREP_PARAMS */
#define PREP_J 0
#define PREP_K 2
#define PREP_R 7
#define PREP_A 16
#define PREP_T 25
#define PREP_M 28
#define PREP_CH 64 /* entries per chunk: the chunk arrays stay in L1 */
#endif

/* nan_to_num with torch's defaults: NaN -> 0, +-inf -> the largest finite value of T_ */
static inline T_ SUF(prep_finite)(T_ x) {
    return x != x ? (T_)0 : (x > MAXV_ ? MAXV_ : (x < -MAXV_ ? -MAXV_ : x));
}

/* The per-entry arithmetic of the passes, shared by the whole-frame passes and the cut ones below (the
   same operations in the same order: the same bits whichever pass computes an entry). */

/* Camera.pixel_to_view of the jittered centre of pixel (row yc, column xc) at depth zz: P */
static inline __attribute__((always_inline)) void SUF(prep_point)(const T_* restrict pr, int ortho, T_ xc, T_ yc,
                                                                  T_ zz, T_* restrict P) {
    const T_ x = (xc + (T_)0.5) + pr[PREP_J], y = (yc + (T_)0.5) + pr[PREP_J + 1];
    const T_ yv = (y - pr[PREP_K + 3]) / pr[PREP_K + 1], xv = ((x - pr[PREP_K + 2]) - pr[PREP_K + 4] * yv) / pr[PREP_K];
    P[0] = ortho ? xv : xv * zz;
    P[1] = ortho ? yv : yv * zz;
    P[2] = zz;
}

/* _mat3(R, w) of the finite world normal w, then _face_eye up to its normalisation: the faced normal F, its
   squared length *ln and the squared length *tt of the direction toward the eye from P */
static inline __attribute__((always_inline)) void SUF(prep_face)(const T_* restrict pr, int ortho, T_ a0, T_ a1,
                                                                 T_ a2, const T_* restrict P, T_* restrict F,
                                                                 T_* restrict ln, T_* restrict tt) {
    const T_* restrict R = pr + PREP_R;
    const T_ n0 = (R[0] * a0 + R[1] * a1) + R[2] * a2;
    const T_ n1 = (R[3] * a0 + R[4] * a1) + R[5] * a2;
    const T_ n2 = (R[6] * a0 + R[7] * a1) + R[8] * a2;
    const T_ t0 = ortho ? (T_)0 : -P[0], t1 = ortho ? (T_)0 : -P[1], t2 = ortho ? (T_)-1 : -P[2];
    const int flip = (n0 * t0 + n1 * t1) + n2 * t2 < (T_)0;
    F[0] = flip ? -n0 : n0;
    F[1] = flip ? -n1 : n1;
    F[2] = flip ? -n2 : n2;
    *ln = (F[0] * F[0] + F[1] * F[1]) + F[2] * F[2];
    *tt = (t0 * t0 + t1 * t1) + t2 * t2;
}

/* _face_eye's normalisation of the faced normal F (in place): ln > eps ? F inv_n : toward inv_t */
static inline __attribute__((always_inline)) void SUF(prep_unit)(int ortho, const T_* restrict P, T_ ln, T_ inv_n,
                                                                 T_ inv_t, T_ eps, T_* restrict F) {
    const T_ t0 = ortho ? (T_)0 : -P[0], t1 = ortho ? (T_)0 : -P[1], t2 = ortho ? (T_)-1 : -P[2];
    const int ok = ln > eps;
    const T_ u0 = F[0] * inv_n, u1 = F[1] * inv_n, u2 = F[2] * inv_n;
    const T_ v0 = t0 * inv_t, v1 = t1 * inv_t, v2 = t2 * inv_t;
    F[0] = ok ? u0 : v0;
    F[1] = ok ? u1 : v1;
    F[2] = ok ? u2 : v2;
}

/* the tangent plane m . h = d of the unit normal n at P: m = _mat3(M, n), d = _dot3(n, P) + _dot3(m, t) */
static inline __attribute__((always_inline)) void SUF(prep_plane)(const T_* restrict pr, const T_* restrict n,
                                                                  const T_* restrict P, T_* restrict Q) {
    const T_* restrict M = pr + PREP_M;
    const T_ s0 = pr[PREP_T], s1 = pr[PREP_T + 1], s2 = pr[PREP_T + 2];
    const T_ m0 = (M[0] * n[0] + M[1] * n[1]) + M[2] * n[2];
    const T_ m1 = (M[3] * n[0] + M[4] * n[1]) + M[5] * n[2];
    const T_ m2 = (M[6] * n[0] + M[7] * n[1]) + M[8] * n[2];
    Q[0] = m0;
    Q[1] = m1;
    Q[2] = m2;
    Q[3] = ((n[0] * P[0] + n[1] * P[1]) + n[2] * P[2]) + ((m0 * s0 + m1 * s1) + m2 * s2);
}

/* orthonormal_basis (camera.py) of the unit normal n, op by op, rotated by the tile angle (c, s): the rows
   t1, t2 into E[0..5]; _mat3(A, P, t) into HP[3] and _mat3(A, basis[r]) into HB[9] */
static inline __attribute__((always_inline)) void SUF(prep_basis)(const T_* restrict pr, const T_* restrict n,
                                                                  const T_* restrict P, T_ c, T_ s,
                                                                  T_* restrict E, T_* restrict HP,
                                                                  T_* restrict HB) {
    const T_ one = 1, zero = 0;
    const T_* restrict A = pr + PREP_A;
    const T_ n0 = n[0], n1 = n[1], n2 = n[2], p0 = P[0], p1 = P[1], p2 = P[2];
    const T_ sg = n2 >= zero ? one : -one;
    const T_ a = (one / (sg + n2)) * -one;
    const T_ bb = (n0 * n1) * a;
    const T_ u0 = one + ((sg * n0) * n0) * a, u1 = sg * bb, u2 = (-sg) * n0;
    const T_ v0 = bb, v1 = sg + (n1 * n1) * a, v2 = -n1;
    const T_ e0 = c * u0 + s * v0, e1 = c * u1 + s * v1, e2 = c * u2 + s * v2;
    const T_ f0 = c * v0 - s * u0, f1 = c * v1 - s * u1, f2 = c * v2 - s * u2;
    E[0] = e0;
    E[1] = e1;
    E[2] = e2;
    E[3] = f0;
    E[4] = f1;
    E[5] = f2;
    HP[0] = ((A[0] * p0 + A[1] * p1) + A[2] * p2) + pr[PREP_T];
    HP[1] = ((A[3] * p0 + A[4] * p1) + A[5] * p2) + pr[PREP_T + 1];
    HP[2] = ((A[6] * p0 + A[7] * p1) + A[8] * p2) + pr[PREP_T + 2];
    HB[0] = (A[0] * e0 + A[1] * e1) + A[2] * e2;
    HB[1] = (A[3] * e0 + A[4] * e1) + A[5] * e2;
    HB[2] = (A[6] * e0 + A[7] * e1) + A[8] * e2;
    HB[3] = (A[0] * f0 + A[1] * f1) + A[2] * f2;
    HB[4] = (A[3] * f0 + A[4] * f1) + A[5] * f2;
    HB[5] = (A[6] * f0 + A[7] * f1) + A[8] * f2;
    HB[6] = (A[0] * n0 + A[1] * n1) + A[2] * n2;
    HB[7] = (A[3] * n0 + A[4] * n1) + A[5] * n2;
    HB[8] = (A[6] * n0 + A[7] * n1) + A[8] * n2;
}

/* Pass 1 over the rows [r0, r1): per entry o = b N + e of the hit pixels' list (and the padding),
   index[o] (flat pixel i W + j, 0 in padding), valid[o], the view point points (3, BN) (pixel_to_view
   of the jittered pixel centre at depth z; 1 in padding) and into nrm (3, BN) the normal: nmode 0: the
   world normal normal (B, 3, H W) with nan_to_num, rotated by R and flipped to face the eye, and its
   squared length ln (BN) and the squared length tt (BN) of the direction toward the eye (the torch
   path normalises by their rsqrt: the caller, then pass 2); nmode 1: the view normal normal (B, H W, 3)
   as it is (view_normals, final). Also image_depth (B H W) = where(hit, z, 0). */
void SUF(ssao_prepare_points)(int64_t B, int64_t H, int64_t W, int64_t N, int ortho, int nmode,
                              const T_* restrict z, const uint8_t* restrict hit, const int64_t* restrict start,
                              const int64_t* restrict total, const T_* restrict normal,
                              const T_* restrict params, int64_t* restrict index, uint8_t* restrict valid,
                              T_* restrict points, T_* restrict nrm, T_* restrict ln, T_* restrict tt,
                              T_* restrict image_depth, int64_t r0, int64_t r1) {
    const int64_t BN = B * N, HW = H * W;
    int64_t col[PREP_CH];
    /* the chunk's inputs and results (local arrays: the compute loops vectorize) */
    T_ xc[PREP_CH], yc[PREP_CH], zc[PREP_CH], w0[PREP_CH], w1[PREP_CH], w2[PREP_CH];
    T_ P0[PREP_CH], P1[PREP_CH], P2[PREP_CH], N0[PREP_CH], N1[PREP_CH], N2[PREP_CH], LN[PREP_CH], TT[PREP_CH];
    for (int64_t t = r0; t < r1; ++t) {
        const int64_t b = t / H, i = t % H;
        const T_* restrict pr = params + b * PREP_PARAMS;
        const uint8_t* restrict hr = hit + b * HW + i * W;
        const T_* restrict zr = z + b * HW + i * W;
        T_* restrict dr = image_depth + b * HW + i * W;
        for (int64_t j = 0; j < W; ++j) dr[j] = hr[j] ? zr[j] : (T_)0;
        /* the row's hit pixels, then (last row) the padding entries */
        int64_t e = start[t], j = 0;
        const int64_t pad_end = i == H - 1 ? N : 0;
        int64_t pad = total[b];
        for (;;) {
            int n = 0;
            const int64_t o0 = b * N + e;
            int is_pad = 0;
            for (; j < W && n < PREP_CH; ++j)
                if (hr[j]) {
                    col[n] = i * W + j;
                    xc[n] = (T_)j;
                    yc[n] = (T_)i;
                    zc[n] = zr[j];
                    ++n;
                }
            if (!n && pad < pad_end) { /* the row's entries are done: the padding, in chunks */
                is_pad = 1;
                for (; pad < pad_end && n < PREP_CH; ++pad) {
                    col[n] = 0;
                    xc[n] = yc[n] = 0;
                    zc[n] = 1;
                    ++n;
                }
            }
            if (!n) break;
            const int64_t oo = is_pad ? b * N + pad - n : o0;
            for (int k = 0; k < n; ++k) {
                index[oo + k] = col[k];
                valid[oo + k] = (uint8_t)!is_pad;
            }
            /* xy = (col + 0.5, row + 0.5) + jitter; Camera.pixel_to_view */
            for (int k = 0; k < n; ++k) {
                T_ P[3];
                SUF(prep_point)(pr, ortho, xc[k], yc[k], zc[k], P);
                P0[k] = P[0];
                P1[k] = P[1];
                P2[k] = P[2];
            }
            __builtin_memcpy(points + oo, P0, n * sizeof(T_));
            __builtin_memcpy(points + BN + oo, P1, n * sizeof(T_));
            __builtin_memcpy(points + 2 * BN + oo, P2, n * sizeof(T_));
            if (nmode == 0) {
                for (int k = 0; k < n; ++k) {
                    w0[k] = SUF(prep_finite)(normal[(b * 3 + 0) * HW + col[k]]);
                    w1[k] = SUF(prep_finite)(normal[(b * 3 + 1) * HW + col[k]]);
                    w2[k] = SUF(prep_finite)(normal[(b * 3 + 2) * HW + col[k]]);
                }
                for (int k = 0; k < n; ++k) {
                    const T_ P[3] = {P0[k], P1[k], P2[k]};
                    T_ F[3];
                    SUF(prep_face)(pr, ortho, w0[k], w1[k], w2[k], P, F, &LN[k], &TT[k]);
                    N0[k] = F[0];
                    N1[k] = F[1];
                    N2[k] = F[2];
                }
                __builtin_memcpy(nrm + oo, N0, n * sizeof(T_));
                __builtin_memcpy(nrm + BN + oo, N1, n * sizeof(T_));
                __builtin_memcpy(nrm + 2 * BN + oo, N2, n * sizeof(T_));
                __builtin_memcpy(ln + oo, LN, n * sizeof(T_));
                __builtin_memcpy(tt + oo, TT, n * sizeof(T_));
            } else
                for (int k = 0; k < n; ++k) {
                    const T_* restrict v = normal + (b * HW + col[k]) * 3;
                    nrm[oo + k] = v[0];
                    nrm[BN + oo + k] = v[1];
                    nrm[2 * BN + oo + k] = v[2];
                }
            if (!is_pad) e += n;
        }
    }
}

/* Pass 2 over the rows [r0, r1): per entry o, the unit normal into basis[2] (nmode 0: ln[o] > eps ? n
   inv_n[o] : toward inv_t[o], n the faced normal pass 1 left there, inv_n / inv_t torch's rsqrt of the
   clamped ln / tt; nmode 1: as pass 1 left it), the tangent plane (m = M n, d = n . P + m . t), the
   rotated tangent frame basis[0], basis[1] (orthonormal_basis of n, rotated by the cos / sin cs
   (2, tile^2) of the pixel's tile angle), hp (3, BN) = A P + t and hb (3, 3, BN) = A basis[r]; and the
   padded planes of the row (planes (4, B (H + 2) (W + 2)) and interleaved planes_i (B (H + 2) (W + 2),
   4)): (m, d) at hit pixels, 0 elsewhere and in the border. */
void SUF(ssao_prepare_frame)(int64_t B, int64_t H, int64_t W, int64_t N, int ortho, int nmode, int64_t tile,
                             const uint8_t* restrict hit, const int64_t* restrict start,
                             const int64_t* restrict total, const T_* restrict params, const T_* restrict cs,
                             double eps_d, const T_* restrict ln, const T_* restrict inv_n,
                             const T_* restrict inv_t, const int64_t* restrict index, const T_* restrict points,
                             T_* restrict basis, T_* restrict hp, T_* restrict hb, T_* restrict planes,
                             T_* restrict planes_i, int64_t r0, int64_t r1) {
    const int64_t BN = B * N, HW = H * W, PW = W + 2, PHW = (H + 2) * PW, L = B * PHW;
    const T_ eps = (T_)eps_d, zero = 0;
    /* the chunk's inputs and results (local arrays: the compute loops vectorize) */
    T_ ca[PREP_CH], sa[PREP_CH], X0[PREP_CH], X1[PREP_CH], X2[PREP_CH], N0[PREP_CH], N1[PREP_CH], N2[PREP_CH];
    T_ LN[PREP_CH], IN[PREP_CH], IT[PREP_CH];
    T_ Q[4][PREP_CH], E[6][PREP_CH], HP[3][PREP_CH], HB[9][PREP_CH];
    int64_t qc[PREP_CH];
    for (int64_t t = r0; t < r1; ++t) {
        const int64_t b = t / H, i = t % H;
        const T_* restrict pr = params + b * PREP_PARAMS;
        const uint8_t* restrict hr = hit + b * HW + i * W;
        /* the padded rows: the border rows with the first and last row, the row's own zeros first */
        for (int64_t pi = i == 0 ? 0 : i + 1; pi <= (i == H - 1 ? H + 1 : i + 1); ++pi) {
            const int64_t q0 = b * PHW + pi * PW;
            for (int c = 0; c < 4; ++c)
                for (int64_t j = 0; j < PW; ++j) planes[c * L + q0 + j] = zero;
            for (int64_t j = 0; j < 4 * PW; ++j) planes_i[4 * q0 + j] = zero;
        }
        int64_t e = start[t], j = 0;
        const int64_t pad_end = i == H - 1 ? N : 0;
        int64_t pad = total[b];
        for (;;) {
            int n = 0, is_pad = 0;
            for (; j < W && n < PREP_CH; ++j)
                if (hr[j]) qc[n++] = b * PHW + (i + 1) * PW + j + 1;
            if (!n && pad < pad_end) {
                is_pad = 1;
                n = (int)(pad_end - pad < PREP_CH ? pad_end - pad : PREP_CH);
                pad += n;
            }
            if (!n) break;
            const int64_t oo = is_pad ? b * N + pad - n : b * N + e;
            for (int k = 0; k < n; ++k) {
                const int64_t idx = index[oo + k], row = idx / W, cl = idx - row * W;
                const int64_t r = (row % tile) * tile + cl % tile;
                ca[k] = cs[r];
                sa[k] = cs[tile * tile + r];
            }
            __builtin_memcpy(X0, points + oo, n * sizeof(T_));
            __builtin_memcpy(X1, points + BN + oo, n * sizeof(T_));
            __builtin_memcpy(X2, points + 2 * BN + oo, n * sizeof(T_));
            __builtin_memcpy(N0, basis + 6 * BN + oo, n * sizeof(T_));
            __builtin_memcpy(N1, basis + 7 * BN + oo, n * sizeof(T_));
            __builtin_memcpy(N2, basis + 8 * BN + oo, n * sizeof(T_));
            if (nmode == 0) { /* _face_eye's normalisation, toward the eye as in pass 1 */
                __builtin_memcpy(LN, ln + oo, n * sizeof(T_));
                __builtin_memcpy(IN, inv_n + oo, n * sizeof(T_));
                __builtin_memcpy(IT, inv_t + oo, n * sizeof(T_));
                for (int k = 0; k < n; ++k) {
                    const T_ P[3] = {X0[k], X1[k], X2[k]};
                    T_ F[3] = {N0[k], N1[k], N2[k]};
                    SUF(prep_unit)(ortho, P, LN[k], IN[k], IT[k], eps, F);
                    N0[k] = F[0];
                    N1[k] = F[1];
                    N2[k] = F[2];
                }
                __builtin_memcpy(basis + 6 * BN + oo, N0, n * sizeof(T_));
                __builtin_memcpy(basis + 7 * BN + oo, N1, n * sizeof(T_));
                __builtin_memcpy(basis + 8 * BN + oo, N2, n * sizeof(T_));
            }
            for (int k = 0; k < n; ++k) {
                const T_ nn[3] = {N0[k], N1[k], N2[k]}, P[3] = {X0[k], X1[k], X2[k]};
                T_ q[4], ee[6], hq[3], hh[9];
                SUF(prep_plane)(pr, nn, P, q);
                SUF(prep_basis)(pr, nn, P, ca[k], sa[k], ee, hq, hh);
                for (int c = 0; c < 4; ++c) Q[c][k] = q[c];
                for (int c = 0; c < 6; ++c) E[c][k] = ee[c];
                for (int c = 0; c < 3; ++c) HP[c][k] = hq[c];
                for (int c = 0; c < 9; ++c) HB[c][k] = hh[c];
            }
            for (int c = 0; c < 6; ++c) __builtin_memcpy(basis + c * BN + oo, E[c], n * sizeof(T_));
            for (int c = 0; c < 3; ++c) __builtin_memcpy(hp + c * BN + oo, HP[c], n * sizeof(T_));
            for (int c = 0; c < 9; ++c) __builtin_memcpy(hb + c * BN + oo, HB[c], n * sizeof(T_));
            if (!is_pad) {
                for (int k = 0; k < n; ++k) {
                    const int64_t q = qc[k];
                    for (int c = 0; c < 4; ++c) {
                        planes[c * L + q] = Q[c][k];
                        planes_i[4 * q + c] = Q[c][k];
                    }
                }
                e += n;
            }
        }
    }
}

/* prepare_frame cut to some of the hit pixels (ssao.prepare_frame's `where`): the planes of every pixel as
   pass 2 writes them, but per-hit-pixel lists for the chosen entries only, in three passes whose cost is one
   light pass over the image plus the entries. At a pixel that is not hit the depth is taken as 1 (what pass 1
   gives the padding entries at pixel 0), so that a padding entry at pixel 0 gets pass 1's values. */

/* Cut pass 1 over the rows [r0, r1) (nmode 0 only): the squared lengths ln and tt (B H W) of pass 1 at every
   pixel, for torch's rsqrt between the passes. */
void SUF(ssao_prepare_norms)(int64_t B, int64_t H, int64_t W, int ortho, const T_* restrict z,
                             const uint8_t* restrict hit, const T_* restrict normal, const T_* restrict params,
                             T_* restrict ln, T_* restrict tt, int64_t r0, int64_t r1) {
    const int64_t HW = H * W;
    (void)B;
    T_ LN[PREP_CH], TT[PREP_CH];
    for (int64_t t = r0; t < r1; ++t) {
        const int64_t b = t / H, i = t % H, row = b * HW + i * W;
        const T_* restrict pr = params + b * PREP_PARAMS;
        const T_ yf = (T_)(int32_t)i;
        for (int64_t j0 = 0; j0 < W; j0 += PREP_CH) {
            /* chunks of the row into local arrays, the column as int32 (an int64 -> float conversion
               does not vectorize; the same value for the sizes the kernels accept) */
            const int n = (int)(W - j0 < PREP_CH ? W - j0 : PREP_CH);
            const uint8_t* restrict hr = hit + row + j0;
            const T_ *restrict zr = z + row + j0, *restrict w0 = normal + b * 3 * HW + i * W + j0;
            const T_ *restrict w1 = w0 + HW, *restrict w2 = w1 + HW;
            const int32_t jc = (int32_t)j0;
            for (int k = 0; k < n; ++k) {
                T_ P[3], F[3];
                SUF(prep_point)(pr, ortho, (T_)(jc + k), yf, hr[k] ? zr[k] : (T_)1, P);
                SUF(prep_face)(pr, ortho, SUF(prep_finite)(w0[k]), SUF(prep_finite)(w1[k]), SUF(prep_finite)(w2[k]), P,
                               F, &LN[k], &TT[k]);
            }
            __builtin_memcpy(ln + row + j0, LN, n * sizeof(T_));
            __builtin_memcpy(tt + row + j0, TT, n * sizeof(T_));
        }
    }
}

/* Cut pass 2 over the rows [r0, r1): the padded planes (planes (4, B (H + 2) (W + 2)), planes_i (B (H + 2)
   (W + 2), 4)) and image_depth (B H W) as pass 2 and pass 1 write them. nmode 0: the world normal normal
   (B, 3, H W) normalised with inv_n / inv_t (B H W), torch's rsqrt of the clamped ln / tt of the cut pass 1;
   nmode 1: the view normal normal (B, H W, 3) as it is. */
void SUF(ssao_prepare_planes)(int64_t B, int64_t H, int64_t W, int ortho, int nmode, const T_* restrict z,
                              const uint8_t* restrict hit, const T_* restrict normal, const T_* restrict params,
                              double eps_d, const T_* restrict ln, const T_* restrict inv_n, const T_* restrict inv_t,
                              T_* restrict planes, T_* restrict planes_i, T_* restrict image_depth, int64_t r0,
                              int64_t r1) {
    const int64_t HW = H * W, PW = W + 2, PHW = (H + 2) * PW, L = B * PHW;
    const T_ eps = (T_)eps_d, zero = 0;
    for (int64_t t = r0; t < r1; ++t) {
        const int64_t b = t / H, i = t % H, row = b * HW + i * W;
        const T_* restrict pr = params + b * PREP_PARAMS;
        /* the border: the padded rows above the first and below the last row, the row's first and last
           padded columns (its other entries are written below) */
        for (int64_t pi = i == 0 ? 0 : i + 1; pi <= (i == H - 1 ? H + 1 : i + 1); ++pi) {
            const int64_t q0 = b * PHW + pi * PW;
            const int64_t step = pi == i + 1 ? PW - 1 : 1;
            for (int c = 0; c < 4; ++c)
                for (int64_t j = 0; j < PW; j += step) planes[c * L + q0 + j] = zero;
            for (int64_t j = 0; j < PW; j += step)
                for (int c = 0; c < 4; ++c) planes_i[4 * (q0 + j) + c] = zero;
        }
        const int64_t q0 = b * PHW + (i + 1) * PW + 1;
        const T_ yf = (T_)(int32_t)i;
        for (int64_t j0 = 0; j0 < W; j0 += PREP_CH) {
            /* every pixel of the chunk computed, the planes of the hit ones stored (0 elsewhere, as the
               zeroed row holds): branch-free loops over local arrays, which vectorize */
            const int n = (int)(W - j0 < PREP_CH ? W - j0 : PREP_CH);
            const int64_t o0 = row + j0;
            const uint8_t* restrict hr = hit + o0;
            const T_* restrict zr = z + o0;
            const int32_t jc = (int32_t)j0;
            T_ Q0[PREP_CH], Q1[PREP_CH], Q2[PREP_CH], Q3[PREP_CH];
            for (int k = 0; k < n; ++k) image_depth[o0 + k] = hr[k] ? zr[k] : zero;
            if (nmode == 0) {
                const T_ *restrict w0 = normal + b * 3 * HW + i * W + j0, *restrict w1 = w0 + HW, *restrict w2 = w1 + HW;
                const T_ *restrict lr = ln + o0, *restrict nr = inv_n + o0, *restrict tr = inv_t + o0;
                for (int k = 0; k < n; ++k) {
                    T_ P[3], F[3], Q[4], l, tq;
                    SUF(prep_point)(pr, ortho, (T_)(jc + k), yf, zr[k], P);
                    SUF(prep_face)(pr, ortho, SUF(prep_finite)(w0[k]), SUF(prep_finite)(w1[k]), SUF(prep_finite)(w2[k]),
                                   P, F, &l, &tq);
                    SUF(prep_unit)(ortho, P, lr[k], nr[k], tr[k], eps, F);
                    SUF(prep_plane)(pr, F, P, Q);
                    Q0[k] = Q[0];
                    Q1[k] = Q[1];
                    Q2[k] = Q[2];
                    Q3[k] = Q[3];
                }
            } else
                for (int k = 0; k < n; ++k) {
                    T_ P[3], Q[4];
                    const T_* restrict F = normal + 3 * (o0 + k);
                    SUF(prep_point)(pr, ortho, (T_)(jc + k), yf, zr[k], P);
                    SUF(prep_plane)(pr, F, P, Q);
                    Q0[k] = Q[0];
                    Q1[k] = Q[1];
                    Q2[k] = Q[2];
                    Q3[k] = Q[3];
                }
            for (int k = 0; k < n; ++k) {
                const int h = hr[k] != 0;
                Q0[k] = h ? Q0[k] : zero;
                Q1[k] = h ? Q1[k] : zero;
                Q2[k] = h ? Q2[k] : zero;
                Q3[k] = h ? Q3[k] : zero;
            }
            __builtin_memcpy(planes + q0 + j0, Q0, n * sizeof(T_));
            __builtin_memcpy(planes + L + q0 + j0, Q1, n * sizeof(T_));
            __builtin_memcpy(planes + 2 * L + q0 + j0, Q2, n * sizeof(T_));
            __builtin_memcpy(planes + 3 * L + q0 + j0, Q3, n * sizeof(T_));
            for (int k = 0; k < n; ++k) {
                T_* restrict pq = planes_i + 4 * (q0 + j0 + k);
                pq[0] = Q0[k];
                pq[1] = Q1[k];
                pq[2] = Q2[k];
                pq[3] = Q3[k];
            }
        }
    }
}

/* Cut pass 3 over the entries [r0, r1) of the B N chosen ones: the lists points (3, B N), basis (3, 3, B N),
   hp (3, B N), hb (3, 3, B N) of the pixels pix (B, N) int64 (flat i W + j), as passes 1 and 2 make them;
   inputs as the cut pass 2's, cs (2, tile^2) the rotations' cos / sin. */
void SUF(ssao_prepare_entries)(int64_t B, int64_t H, int64_t W, int64_t N, int ortho, int nmode, int64_t tile,
                               const int64_t* restrict pix, const T_* restrict z, const uint8_t* restrict hit,
                               const T_* restrict normal, const T_* restrict params, const T_* restrict cs,
                               double eps_d, const T_* restrict ln, const T_* restrict inv_n,
                               const T_* restrict inv_t, T_* restrict points, T_* restrict basis, T_* restrict hp,
                               T_* restrict hb, int64_t r0, int64_t r1) {
    const int64_t HW = H * W, BN = B * N;
    const T_ eps = (T_)eps_d;
    for (int64_t r = r0; r < r1; ++r) {
        const int64_t b = r / N, q = pix[r], i = q / W, j = q - i * W, o = b * HW + q;
        const T_* restrict pr = params + b * PREP_PARAMS;
        T_ P[3], F[3], E[6], HP[3], HB[9];
        SUF(prep_point)(pr, ortho, (T_)j, (T_)i, hit[o] ? z[o] : (T_)1, P);
        if (nmode == 0) {
            T_ l, tq;
            const int64_t wo = b * 3 * HW + q;
            SUF(prep_face)(pr, ortho, SUF(prep_finite)(normal[wo]), SUF(prep_finite)(normal[wo + HW]),
                           SUF(prep_finite)(normal[wo + 2 * HW]), P, F, &l, &tq);
            SUF(prep_unit)(ortho, P, ln[o], inv_n[o], inv_t[o], eps, F);
        } else
            for (int c = 0; c < 3; ++c) F[c] = normal[3 * o + c];
        const int64_t k = (i % tile) * tile + j % tile;
        SUF(prep_basis)(pr, F, P, cs[k], cs[tile * tile + k], E, HP, HB);
        for (int c = 0; c < 3; ++c) {
            points[c * BN + r] = P[c];
            hp[c * BN + r] = HP[c];
            basis[c * BN + r] = E[c];
            basis[(3 + c) * BN + r] = E[3 + c];
            basis[(6 + c) * BN + r] = F[c];
        }
        for (int c = 0; c < 9; ++c) hb[c * BN + r] = HB[c];
    }
}

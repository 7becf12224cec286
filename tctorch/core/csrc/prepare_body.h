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
        const T_ jx = pr[PREP_J], jy = pr[PREP_J + 1], fx = pr[PREP_K], fy = pr[PREP_K + 1];
        const T_ cx = pr[PREP_K + 2], cy = pr[PREP_K + 3], sk = pr[PREP_K + 4];
        const T_ R0 = pr[PREP_R], R1 = pr[PREP_R + 1], R2 = pr[PREP_R + 2], R3 = pr[PREP_R + 3];
        const T_ R4 = pr[PREP_R + 4], R5 = pr[PREP_R + 5], R6 = pr[PREP_R + 6], R7 = pr[PREP_R + 7];
        const T_ R8 = pr[PREP_R + 8];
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
                const T_ x = (xc[k] + (T_)0.5) + jx, y = (yc[k] + (T_)0.5) + jy;
                const T_ yv = (y - cy) / fy, xv = ((x - cx) - sk * yv) / fx, zz = zc[k];
                P0[k] = ortho ? xv : xv * zz;
                P1[k] = ortho ? yv : yv * zz;
                P2[k] = zz;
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
                    /* _mat3(R, w), then _face_eye up to its normalisation */
                    const T_ a0 = w0[k], a1 = w1[k], a2 = w2[k];
                    const T_ n0 = (R0 * a0 + R1 * a1) + R2 * a2;
                    const T_ n1 = (R3 * a0 + R4 * a1) + R5 * a2;
                    const T_ n2 = (R6 * a0 + R7 * a1) + R8 * a2;
                    const T_ t0 = ortho ? (T_)0 : -P0[k], t1 = ortho ? (T_)0 : -P1[k], t2 = ortho ? (T_)-1 : -P2[k];
                    const int flip = (n0 * t0 + n1 * t1) + n2 * t2 < (T_)0;
                    const T_ f0 = flip ? -n0 : n0, f1 = flip ? -n1 : n1, f2 = flip ? -n2 : n2;
                    N0[k] = f0;
                    N1[k] = f1;
                    N2[k] = f2;
                    LN[k] = (f0 * f0 + f1 * f1) + f2 * f2;
                    TT[k] = (t0 * t0 + t1 * t1) + t2 * t2;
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
    const T_ eps = (T_)eps_d, one = 1, zero = 0;
    /* the chunk's inputs and results (local arrays: the compute loops vectorize) */
    T_ ca[PREP_CH], sa[PREP_CH], X0[PREP_CH], X1[PREP_CH], X2[PREP_CH], N0[PREP_CH], N1[PREP_CH], N2[PREP_CH];
    T_ LN[PREP_CH], IN[PREP_CH], IT[PREP_CH];
    T_ Q[4][PREP_CH], E[6][PREP_CH], HP[3][PREP_CH], HB[9][PREP_CH];
    int64_t qc[PREP_CH];
    for (int64_t t = r0; t < r1; ++t) {
        const int64_t b = t / H, i = t % H;
        const T_* restrict pr = params + b * PREP_PARAMS;
        const T_ A0 = pr[PREP_A], A1 = pr[PREP_A + 1], A2 = pr[PREP_A + 2], A3 = pr[PREP_A + 3];
        const T_ A4 = pr[PREP_A + 4], A5 = pr[PREP_A + 5], A6 = pr[PREP_A + 6], A7 = pr[PREP_A + 7];
        const T_ A8 = pr[PREP_A + 8];
        const T_ M0 = pr[PREP_M], M1 = pr[PREP_M + 1], M2 = pr[PREP_M + 2], M3 = pr[PREP_M + 3];
        const T_ M4 = pr[PREP_M + 4], M5 = pr[PREP_M + 5], M6 = pr[PREP_M + 6], M7 = pr[PREP_M + 7];
        const T_ M8 = pr[PREP_M + 8];
        const T_ s0 = pr[PREP_T], s1 = pr[PREP_T + 1], s2 = pr[PREP_T + 2];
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
                    const T_ t0 = ortho ? zero : -X0[k], t1 = ortho ? zero : -X1[k], t2 = ortho ? -one : -X2[k];
                    const int ok = LN[k] > eps;
                    const T_ a = IN[k], f = IT[k];
                    const T_ u0 = N0[k] * a, u1 = N1[k] * a, u2 = N2[k] * a;
                    const T_ v0 = t0 * f, v1 = t1 * f, v2 = t2 * f;
                    N0[k] = ok ? u0 : v0;
                    N1[k] = ok ? u1 : v1;
                    N2[k] = ok ? u2 : v2;
                }
                __builtin_memcpy(basis + 6 * BN + oo, N0, n * sizeof(T_));
                __builtin_memcpy(basis + 7 * BN + oo, N1, n * sizeof(T_));
                __builtin_memcpy(basis + 8 * BN + oo, N2, n * sizeof(T_));
            }
            for (int k = 0; k < n; ++k) {
                const T_ n0 = N0[k], n1 = N1[k], n2 = N2[k], p0 = X0[k], p1 = X1[k], p2 = X2[k];
                /* the tangent plane m . h = d: m = _mat3(M, n), d = _dot3(n, P) + _dot3(m, t) */
                const T_ m0 = (M0 * n0 + M1 * n1) + M2 * n2;
                const T_ m1 = (M3 * n0 + M4 * n1) + M5 * n2;
                const T_ m2 = (M6 * n0 + M7 * n1) + M8 * n2;
                Q[0][k] = m0;
                Q[1][k] = m1;
                Q[2][k] = m2;
                Q[3][k] = ((n0 * p0 + n1 * p1) + n2 * p2) + ((m0 * s0 + m1 * s1) + m2 * s2);
                /* orthonormal_basis (camera.py), op by op */
                const T_ sg = n2 >= zero ? one : -one;
                const T_ a = (one / (sg + n2)) * -one;
                const T_ bb = (n0 * n1) * a;
                const T_ u0 = one + ((sg * n0) * n0) * a, u1 = sg * bb, u2 = (-sg) * n0;
                const T_ v0 = bb, v1 = sg + (n1 * n1) * a, v2 = -n1;
                /* rotated by the tile angle: (ca t1 + sa t2, ca t2 - sa t1, n) */
                const T_ c = ca[k], s = sa[k];
                const T_ e0 = c * u0 + s * v0, e1 = c * u1 + s * v1, e2 = c * u2 + s * v2;
                const T_ f0 = c * v0 - s * u0, f1 = c * v1 - s * u1, f2 = c * v2 - s * u2;
                E[0][k] = e0;
                E[1][k] = e1;
                E[2][k] = e2;
                E[3][k] = f0;
                E[4][k] = f1;
                E[5][k] = f2;
                /* _mat3(A, P, t) and _mat3(A, basis[r]) */
                HP[0][k] = ((A0 * p0 + A1 * p1) + A2 * p2) + s0;
                HP[1][k] = ((A3 * p0 + A4 * p1) + A5 * p2) + s1;
                HP[2][k] = ((A6 * p0 + A7 * p1) + A8 * p2) + s2;
                HB[0][k] = (A0 * e0 + A1 * e1) + A2 * e2;
                HB[1][k] = (A3 * e0 + A4 * e1) + A5 * e2;
                HB[2][k] = (A6 * e0 + A7 * e1) + A8 * e2;
                HB[3][k] = (A0 * f0 + A1 * f1) + A2 * f2;
                HB[4][k] = (A3 * f0 + A4 * f1) + A5 * f2;
                HB[5][k] = (A6 * f0 + A7 * f1) + A8 * f2;
                HB[6][k] = (A0 * n0 + A1 * n1) + A2 * n2;
                HB[7][k] = (A3 * n0 + A4 * n1) + A5 * n2;
                HB[8][k] = (A6 * n0 + A7 * n1) + A8 * n2;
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

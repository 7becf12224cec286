/* The per-pixel passes of temporal SSAO (tctorch/techniques/tssao.py) that are not the sampler: the
   sample-distance loop of invalidation_confidence (with surface_depth and _occluder_distance inlined)
   and the two 1-D passes of convergence_filter; included by reproject.h once per float type (its
   macros). As in ssao_body.h the torch code is the reference and this follows it operation by
   operation, in the same float type and order, so the outputs are the same bits. What the torch code
   computes once per frame (the entries' previous positions and frames, the filter's radii and
   Gaussian weights, whose exp is torch's) stays in torch and is passed in. */

#ifndef FILTER_R
#define FILTER_R 2 /* the filter's taps each side (tctorch.techniques.tssao.FILTER_TAPS) */
#endif

#ifndef TSSAO_BLOCK
#define TSSAO_BLOCK 128 /* entries per block of the invalidation loop: its arrays stay in L1 */
#endif

typedef struct {
    T_ s[3][TSSAO_BLOCK]; /* the sample point s = P + offset (view space) */
    T_ h[3][TSSAO_BLOCK]; /* h(s) */
    T_ g[4][TSSAO_BLOCK]; /* the planes (m0, m1, m2, d) at its pixel */
    int32_t q[TSSAO_BLOCK];
} SUF(TssaoBlock);

/* The squared distances |Q - P|^2 of the block's entries [o0, o0 + n) for the offset (kx, ky, kz) in
   one frame (tssao._occluder_distance before its square root; Q the depth-buffer surface on the eye
   ray of s = P + kx t1 + ky t2 + kz n), into out[0, n): +inf where Q is not found or lies reach or
   more above P's tangent plane. Lists p (3, BN), bas (3, 3, BN) (rows t1, t2, n), hp (3, BN), hb
   (3, 3, BN); planes (L, 4) interleaved (m0, m1, m2, d); flags (L) uint8 or NULL: mv[0, n) |= flags
   at Q's pixel (untouched without flags). Returns 1 on a NaN pixel coordinate. Three short loops as in
   ssao_step: the points and pixels (vectorized), the plane reads, the tests (vectorized). */
static inline __attribute__((always_inline)) int SUF(tssao_distances)(
    SUF(TssaoBlock)* restrict s, const int ortho, const int fused, int64_t o0, int n, int64_t BN,
    const T_* restrict p, const T_* restrict bas, const T_* restrict hp, const T_* restrict hb, T_ kx, T_ ky, T_ kz,
    const T_* restrict planes, const uint8_t* restrict flags, const int32_t* restrict boff, int32_t rowlen, T_ ulim,
    T_ vlim, T_ reach, T_ grazing, T_* restrict out, uint8_t* restrict mv) {
    const T_ tiny = sizeof(T_) == 4 ? (T_)FLT_MIN : (T_)DBL_MIN, zero = 0, inf = (T_)INFINITY;
    const T_ *restrict px = p + o0, *restrict py = p + BN + o0, *restrict pz = p + 2 * BN + o0;
    const T_* restrict e[9];
    const T_* restrict f[9];
    for (int c = 0; c < 9; ++c) {
        e[c] = bas + c * BN + o0;
        f[c] = hb + c * BN + o0;
    }
    const T_ *restrict hx = hp + o0, *restrict hy = hp + BN + o0, *restrict hz = hp + 2 * BN + o0;
    int bad = 0;
    for (int i = 0; i < n; ++i) {
        /* point(): torch.add(x, b0, alpha=kx).add_(b1, alpha=ky).add_(b2, alpha=kz) */
        T_ s0, s1, s2, h0, h1, h2;
        if (fused) {
            s0 = FMA_(e[6][i], kz, FMA_(e[3][i], ky, FMA_(e[0][i], kx, px[i])));
            s1 = FMA_(e[7][i], kz, FMA_(e[4][i], ky, FMA_(e[1][i], kx, py[i])));
            s2 = FMA_(e[8][i], kz, FMA_(e[5][i], ky, FMA_(e[2][i], kx, pz[i])));
            h0 = FMA_(f[6][i], kz, FMA_(f[3][i], ky, FMA_(f[0][i], kx, hx[i])));
            h1 = FMA_(f[7][i], kz, FMA_(f[4][i], ky, FMA_(f[1][i], kx, hy[i])));
            h2 = FMA_(f[8][i], kz, FMA_(f[5][i], ky, FMA_(f[2][i], kx, hz[i])));
        } else {
            s0 = ((px[i] + kx * e[0][i]) + ky * e[3][i]) + kz * e[6][i];
            s1 = ((py[i] + kx * e[1][i]) + ky * e[4][i]) + kz * e[7][i];
            s2 = ((pz[i] + kx * e[2][i]) + ky * e[5][i]) + kz * e[8][i];
            h0 = ((hx[i] + kx * f[0][i]) + ky * f[3][i]) + kz * f[6][i];
            h1 = ((hy[i] + kx * f[1][i]) + ky * f[4][i]) + kz * f[7][i];
            h2 = ((hz[i] + kx * f[2][i]) + ky * f[5][i]) + kz * f[8][i];
        }
        int nan;
        s->q[i] = SUF(ssao_pixel)(ortho, h0, h1, h2, ulim, vlim, rowlen, boff[i], &nan);
        bad |= nan;
        s->s[0][i] = s0;
        s->s[1][i] = s1;
        s->s[2][i] = s2;
        s->h[0][i] = h0;
        s->h[1][i] = h1;
        s->h[2][i] = h2;
    }
    for (int i = 0; i < n; ++i) {
        const T_* restrict v = planes + 4 * (int64_t)s->q[i];
        s->g[0][i] = v[0];
        s->g[1][i] = v[1];
        s->g[2][i] = v[2];
        s->g[3][i] = v[3];
    }
    if (flags)
        for (int i = 0; i < n; ++i) mv[i] |= flags[s->q[i]];
    for (int i = 0; i < n; ++i) {
        const T_ h0 = s->h[0][i], h1 = s->h[1][i], h2 = s->h[2][i];
        const T_ m0 = s->g[0][i], m1 = s->g[1][i], m2 = s->g[2][i], dq = s->g[3][i];
        const T_ mh = (m0 * h0 + m1 * h1) + m2 * h2;
        int found;
        T_ d0, d1, d2;
        if (ortho) {
            found = m2 < -grazing;
            const T_ zs = h2 + (dq - mh) / (m2 > -grazing ? -grazing : m2);
            d0 = s->s[0][i] - px[i];
            d1 = s->s[1][i] - py[i];
            d2 = zs - pz[i];
        } else {
            found = (h2 > zero) & (dq < zero) & (mh < zero);
            const T_ zs = h2 * dq / (mh > -tiny ? -tiny : mh);
            const T_ ratio = zs / (h2 < tiny ? tiny : h2);
            d0 = s->s[0][i] * ratio - px[i];
            d1 = s->s[1][i] * ratio - py[i];
            d2 = s->s[2][i] * ratio - pz[i];
        }
        const T_ nd = (e[6][i] * d0 + e[7][i] * d1) + e[8][i] * d2;
        const T_ sq = (d0 * d0 + d1 * d1) + d2 * d2;
        out[i] = (found & (nd < reach)) ? sq : inf;
    }
    return bad;
}

/* The squared occluder distances of invalidation_confidence at the entries [r0, r1) of the B M lists, for
   the K offsets kern (K, 3) float64 (unit offsets times R), in this frame (p, bas, hp, hb, planes, flags)
   and the previous one (p1, bas1, hp1, hb1, planes1, flags1) (lists (3, B M) and (3, 3, B M), planes
   (B (H + 2) (W + 2), 4) interleaved, flags NULL: unknown, any pixel may move): dist2 (2, K, B M) (+inf:
   capped), and moved (K, B M) uint8 = whether either surface point lies on a moving object (1 without
   flags). The square roots and what follows stay in torch: its sqrt is not always the correctly rounded
   one. Returns 1 when a pixel coordinate was NaN (the outputs then incomplete), -1 when the block
   memory could not be allocated, else 0. */
int SUF(tssao_invalidation)(int64_t B, int64_t M, int64_t H, int64_t W, int64_t K, int ortho, int fused,
                            const T_* restrict p, const T_* restrict bas, const T_* restrict hp,
                            const T_* restrict hb, const T_* restrict planes, const uint8_t* restrict flags,
                            const T_* restrict p1, const T_* restrict bas1, const T_* restrict hp1,
                            const T_* restrict hb1, const T_* restrict planes1, const uint8_t* restrict flags1,
                            const double* restrict kern, double reach_d, double grazing_d, T_* restrict dist2,
                            uint8_t* restrict moved, int64_t r0, int64_t r1) {
    const int64_t BM = B * M, PHW = (H + 2) * (W + 2);
    const T_ reach = (T_)reach_d, grazing = (T_)grazing_d;
    const T_ ulim = (T_)((double)W + 1.5), vlim = (T_)((double)H + 1.5);
    const int32_t rowlen = (int32_t)(W + 2);
    const int any_flags = flags != NULL || flags1 != NULL;
    SUF(TssaoBlock)* s = (SUF(TssaoBlock)*)aligned_alloc(64, (sizeof(SUF(TssaoBlock)) + 63) / 64 * 64);
    if (!s) return -1;
    int32_t boff[TSSAO_BLOCK];
    int bad = 0;
    /* block by block, every offset in both frames: the lookups of neighbouring entries stay near each
       other (a band of rows about the entries' own) */
    for (int64_t o0 = r0; o0 < r1; o0 += TSSAO_BLOCK) {
        const int n = (int)(r1 - o0 < TSSAO_BLOCK ? r1 - o0 : TSSAO_BLOCK);
        for (int i = 0; i < n; ++i) boff[i] = (int32_t)(((o0 + i) / M) * PHW);
        for (int64_t k = 0; k < K; ++k) {
            const T_ kx = (T_)kern[3 * k], ky = (T_)kern[3 * k + 1], kz = (T_)kern[3 * k + 2];
            uint8_t* restrict mk = moved + k * BM + o0;
            for (int i = 0; i < n; ++i) mk[i] = (uint8_t)!any_flags;
            /* the four specialisations (projection x rounding), each with its branches folded */
#define TSSAO_CALL(o_, f_, P, E, HP, HB, PL, FL, OUT)                                                           \
    SUF(tssao_distances)(s, o_, f_, o0, n, BM, P, E, HP, HB, kx, ky, kz, PL, FL, boff, rowlen, ulim, vlim, reach, \
                         grazing, OUT, mk)
#define TSSAO_BOTH(o_, f_)                                                                       \
    (TSSAO_CALL(o_, f_, p, bas, hp, hb, planes, flags, dist2 + k * BM + o0) |                    \
     TSSAO_CALL(o_, f_, p1, bas1, hp1, hb1, planes1, flags1, dist2 + (K + k) * BM + o0))
            bad |= ortho ? (fused ? TSSAO_BOTH(1, 1) : TSSAO_BOTH(1, 0)) : (fused ? TSSAO_BOTH(0, 1) : TSSAO_BOTH(0, 0));
#undef TSSAO_BOTH
#undef TSSAO_CALL
            if (any_flags) /* a frame without flags: any of its pixels may move */
                for (int i = 0; i < n; ++i) mk[i] |= (uint8_t)(flags == NULL || flags1 == NULL);
        }
    }
    free(s);
    return bad;
}

/* One 1-D pass of convergence_filter over the image rows [r0, r1) of the B H rows: axis 0 along each row
   (the columns pass), 1 along each column (the rows pass). planes (4, B (H + 2) (W + 2)) the padded
   tangent planes; z (B H W) the view depth (0 at background); inv (B H W) 1 / (2 sigma^2), e1 / e4 its
   Gaussian weights at distance 1 / 2 (torch's exp(-inv), exp(-4 inv)); value, weight (B H W) the pass's
   input; tol the plane tolerance, world units. Writes the pass's value and weight (B H W). Each row runs
   in chunks of TSSAO_BLOCK pixels, tap by tap (vectorized); the neighbours outside the image are the
   zeros the torch passes pad with. */
void SUF(tssao_filter)(int64_t B, int64_t H, int64_t W, int axis, int ortho, const T_* restrict planes,
                       const T_* restrict z, const T_* restrict inv, const T_* restrict e1, const T_* restrict e4,
                       const T_* restrict value, const T_* restrict weight, double tol_d, T_* restrict out_value,
                       T_* restrict out_weight, int64_t r0, int64_t r1) {
    const int64_t PHW = (H + 2) * (W + 2), L = B * PHW, HW = H * W;
    const T_ tol = (T_)tol_d, tiny = sizeof(T_) == 4 ? (T_)FLT_MIN : (T_)DBL_MIN, zero = 0, one = 1;
    enum { C = TSSAO_BLOCK, PAD = C + 2 * FILTER_R };
    T_ slope[C], d0[C], acc[C], wsum[C], g0[C], zeros[C];
    for (int j = 0; j < C; ++j) zeros[j] = 0;
    /* axis 0: the chunk's neighbours along the row, padded (z, value * weight, weight) */
    T_ zr[PAD], vr[PAD], wr[PAD];
    for (int64_t r = r0; r < r1; ++r) {
        const int64_t b = r / H, i = r % H;
        const T_ vv = (T_)i + (T_)1.5;
        const int64_t row = b * HW + i * W, prow = b * PHW + (i + 1) * (W + 2) + 1;
        const T_ *restrict m0 = planes + prow, *restrict m1 = planes + L + prow, *restrict m2 = planes + 2 * L + prow,
                 *restrict dq = planes + 3 * L + prow;
        for (int64_t j0 = 0; j0 < W; j0 += C) {
            const int n = (int)(W - j0 < C ? W - j0 : C);
            for (int j = 0; j < n; ++j) {
                const int64_t jj = j0 + j;
                T_ sl = axis == 0 ? m0[jj] : m1[jj];
                if (ortho) sl = sl / m2[jj];
                slope[j] = sl;
                d0[j] = (m0[jj] * ((T_)jj + (T_)1.5) + m1[jj] * vv) + m2[jj];
                const T_ x0 = inv[row + jj] * zero;
                g0[j] = x0 == x0 ? one : x0; /* exp(inv * 0): 1, or NaN where inv is */
                acc[j] = 0;
                wsum[j] = 0;
            }
            if (axis == 0)
                for (int j = -FILTER_R; j < n + FILTER_R; ++j) {
                    const int64_t jj = j0 + j;
                    const int in = jj >= 0 && jj < W;
                    zr[j + FILTER_R] = in ? z[row + jj] : zero;
                    vr[j + FILTER_R] = in ? value[row + jj] * weight[row + jj] : zero;
                    wr[j + FILTER_R] = in ? weight[row + jj] : zero;
                }
            const T_* restrict zp = z + row + j0;
            const T_ *restrict e1p = e1 + row + j0, *restrict e4p = e4 + row + j0;
            const T_* restrict dqp = dq + j0;
            for (int o = -FILTER_R; o <= FILTER_R; ++o) {
                const T_ fo = (T_)o;
                const T_ *restrict zq, *restrict vq = NULL, *restrict wq;
                int rowtap = 0;
                if (axis == 0) {
                    zq = zr + FILTER_R + o;
                    vq = vr + FILTER_R + o;
                    wq = wr + FILTER_R + o;
                } else {
                    if (i + o < 0 || i + o >= H) { /* the padding's zeros (g * 0 is NaN where g is) */
                        zq = vq = wq = zeros;
                    } else {
                        zq = z + row + (int64_t)o * W + j0;
                        wq = weight + row + (int64_t)o * W + j0;
                        vq = value + row + (int64_t)o * W + j0;
                        rowtap = 1;
                    }
                }
                const T_* restrict ge = o == 0 ? g0 : ((o == 1 || o == -1) ? e1p : e4p);
                for (int j = 0; j < n; ++j) {
                    const T_ zexp = ortho ? zp[j] - fo * slope[j] : dqp[j] / (d0[j] + fo * slope[j]);
                    const T_ g = ge[j] * (T_)(FABS_(zq[j] - zexp) < tol);
                    const T_ v = rowtap ? vq[j] * wq[j] : vq[j];
                    acc[j] = acc[j] + g * v;
                    wsum[j] = wsum[j] + g * wq[j];
                }
            }
            for (int j = 0; j < n; ++j) {
                out_value[row + j0 + j] = wsum[j] > zero ? acc[j] / (wsum[j] < tiny ? tiny : wsum[j]) : value[row + j0 + j];
                out_weight[row + j0 + j] = wsum[j];
            }
        }
    }
}

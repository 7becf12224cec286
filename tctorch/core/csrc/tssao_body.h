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

/* |Q - P|^2, Q the depth-buffer surface on the eye ray of s = P + (kx, ky, kz) in the tangent frame
   (tssao._occluder_distance before its square root), +inf where Q is not found or lies reach or more
   above P's tangent plane: entry o of the lists p (3, BN), bas (3, 3, BN) (rows t1, t2, n), hp (3, BN),
   hb (3, 3, BN), the planes (4, L) channel first (surface_depth's); flags (L) uint8 or NULL: *moving =
   flags at Q's pixel. Sets *bad on a NaN pixel coordinate. */
static inline T_ SUF(tssao_distance)(int ortho, int fused, int64_t o, int64_t BN, const T_* restrict p,
                                     const T_* restrict bas, const T_* restrict hp, const T_* restrict hb, T_ kx,
                                     T_ ky, T_ kz, const T_* restrict planes, int64_t L,
                                     const uint8_t* restrict flags, int32_t boff, int32_t rowlen, T_ ulim, T_ vlim,
                                     T_ reach, T_ grazing, int* moving, int* bad) {
    const T_ tiny = sizeof(T_) == 4 ? (T_)FLT_MIN : (T_)DBL_MIN, one = 1, zero = 0;
    T_ s[3], h[3];
    for (int c = 0; c < 3; ++c) {
        /* point(): torch.add(x, b0, alpha=kx).add_(b1, alpha=ky).add_(b2, alpha=kz) */
        const T_ x = p[c * BN + o], e0 = bas[c * BN + o], e1 = bas[(3 + c) * BN + o], e2 = bas[(6 + c) * BN + o];
        const T_ y = hp[c * BN + o], g0 = hb[c * BN + o], g1 = hb[(3 + c) * BN + o], g2 = hb[(6 + c) * BN + o];
        if (fused) {
            s[c] = FMA_(e2, kz, FMA_(e1, ky, FMA_(e0, kx, x)));
            h[c] = FMA_(g2, kz, FMA_(g1, ky, FMA_(g0, kx, y)));
        } else {
            s[c] = ((x + kx * e0) + ky * e1) + kz * e2;
            h[c] = ((y + kx * g0) + ky * g1) + kz * g2;
        }
    }
    /* surface_depth */
    T_ u = h[0], v = h[1];
    if (!ortho) {
        const T_ inv = one / (h[2] < tiny ? tiny : h[2]);
        u = h[0] * inv;
        v = h[1] * inv;
    }
    u = u < zero ? zero : u;
    u = u > ulim ? ulim : u;
    v = v < zero ? zero : v;
    v = v > vlim ? vlim : v;
    if ((u != u) | (v != v)) {
        *bad = 1;
        return (T_)INFINITY;
    }
    const int64_t q = (int64_t)((int32_t)v * rowlen + (int32_t)u + boff);
    const T_ m0 = planes[q], m1 = planes[L + q], m2 = planes[2 * L + q], dq = planes[3 * L + q];
    if (flags) *moving = flags[q] != 0;
    const T_ hz = h[2];
    const T_ mh = (m0 * h[0] + m1 * h[1]) + m2 * hz;
    int found;
    T_ zs, d[3];
    if (ortho) {
        found = m2 < -grazing;
        zs = hz + (dq - mh) / (m2 > -grazing ? -grazing : m2);
        d[0] = s[0] - p[o];
        d[1] = s[1] - p[BN + o];
        d[2] = zs - p[2 * BN + o];
    } else {
        found = (hz > zero) & (dq < zero) & (mh < zero);
        zs = hz * dq / (mh > -tiny ? -tiny : mh);
        const T_ ratio = zs / (hz < tiny ? tiny : hz);
        for (int c = 0; c < 3; ++c) d[c] = s[c] * ratio - p[c * BN + o];
    }
    const T_ nd = (bas[6 * BN + o] * d[0] + bas[7 * BN + o] * d[1]) + bas[8 * BN + o] * d[2];
    if (!(found & (nd < reach))) return (T_)INFINITY;
    return (d[0] * d[0] + d[1] * d[1]) + d[2] * d[2];
}

/* The squared occluder distances of invalidation_confidence at the entries [r0, r1) of the B M lists, for
   the K offsets kern (K, 3) float64 (unit offsets times R), in this frame (p, bas, hp, hb, planes, flags)
   and the previous one (p1, bas1, hp1, hb1, planes1, flags1) (lists (3, B M) and (3, 3, B M), planes
   (4, B (H + 2) (W + 2)), flags NULL: unknown, any pixel may move): dist2 (2, K, B M) (+inf: capped),
   and moved (K, B M) uint8 = whether either surface point lies on a moving object (1 without flags).
   The square roots and what follows stay in torch: its sqrt is not always the correctly rounded one.
   Returns 1 when a pixel coordinate was NaN (the outputs then incomplete), else 0. */
int SUF(tssao_invalidation)(int64_t B, int64_t M, int64_t H, int64_t W, int64_t K, int ortho, int fused,
                            const T_* restrict p, const T_* restrict bas, const T_* restrict hp,
                            const T_* restrict hb, const T_* restrict planes, const uint8_t* restrict flags,
                            const T_* restrict p1, const T_* restrict bas1, const T_* restrict hp1,
                            const T_* restrict hb1, const T_* restrict planes1, const uint8_t* restrict flags1,
                            const double* restrict kern, double reach_d, double grazing_d, T_* restrict dist2,
                            uint8_t* restrict moved, int64_t r0, int64_t r1) {
    const int64_t BM = B * M, PHW = (H + 2) * (W + 2), L = B * PHW;
    const T_ reach = (T_)reach_d, grazing = (T_)grazing_d;
    const T_ ulim = (T_)((double)W + 1.5), vlim = (T_)((double)H + 1.5);
    const int32_t rowlen = (int32_t)(W + 2);
    int bad = 0;
    for (int64_t k = 0; k < K; ++k) {
        const T_ kx = (T_)kern[3 * k], ky = (T_)kern[3 * k + 1], kz = (T_)kern[3 * k + 2];
        T_* restrict d0 = dist2 + k * BM;
        T_* restrict d1 = dist2 + (K + k) * BM;
        uint8_t* restrict mk = moved + k * BM;
        for (int64_t o = r0; o < r1; ++o) {
            const int32_t boff = (int32_t)((o / M) * PHW);
            int mv = 1, mv1 = 1;
            d0[o] = SUF(tssao_distance)(ortho, fused, o, BM, p, bas, hp, hb, kx, ky, kz, planes, L, flags, boff, rowlen,
                                        ulim, vlim, reach, grazing, &mv, &bad);
            d1[o] = SUF(tssao_distance)(ortho, fused, o, BM, p1, bas1, hp1, hb1, kx, ky, kz, planes1, L, flags1, boff,
                                        rowlen, ulim, vlim, reach, grazing, &mv1, &bad);
            mk[o] = (uint8_t)(mv | mv1);
        }
    }
    return bad;
}

/* One 1-D pass of convergence_filter over the image rows [r0, r1) of the B H rows: axis 0 along each row
   (the columns pass), 1 along each column (the rows pass). planes (4, B (H + 2) (W + 2)) the padded
   tangent planes; z (B H W) the view depth (0 at background); inv (B H W) 1 / (2 sigma^2), e1 / e4 its
   Gaussian weights at distance 1 / 2 (torch's exp(-inv), exp(-4 inv)); value, weight (B H W) the pass's
   input; tol the plane tolerance, world units. Writes the pass's value and weight (B H W). */
void SUF(tssao_filter)(int64_t B, int64_t H, int64_t W, int axis, int ortho, const T_* restrict planes,
                       const T_* restrict z, const T_* restrict inv, const T_* restrict e1, const T_* restrict e4,
                       const T_* restrict value, const T_* restrict weight, double tol_d, T_* restrict out_value,
                       T_* restrict out_weight, int64_t r0, int64_t r1) {
    const int64_t PHW = (H + 2) * (W + 2), L = B * PHW, HW = H * W;
    const T_ tol = (T_)tol_d, tiny = sizeof(T_) == 4 ? (T_)FLT_MIN : (T_)DBL_MIN, zero = 0;
    const int64_t step = axis == 0 ? 1 : W, size = axis == 0 ? W : H;
    for (int64_t r = r0; r < r1; ++r) {
        const int64_t b = r / H, i = r % H;
        const T_ vv = (T_)i + (T_)1.5;
        for (int64_t j = 0; j < W; ++j) {
            const int64_t px = b * HW + i * W + j, pq = b * PHW + (i + 1) * (W + 2) + (j + 1);
            const T_ m0 = planes[pq], m1 = planes[L + pq], m2 = planes[2 * L + pq], dq = planes[3 * L + pq];
            T_ slope = axis == 0 ? m0 : m1;
            if (ortho) slope = slope / m2;
            const T_ d0 = (m0 * ((T_)j + (T_)1.5) + m1 * vv) + m2;
            const T_ zp = z[px], x0 = inv[px] * zero;
            const T_ g0 = x0 == x0 ? (T_)1 : x0; /* exp(inv * 0): 1, or NaN where inv is */
            const int64_t pos = axis == 0 ? j : i;
            T_ acc = 0, wsum = 0;
            for (int o = -FILTER_R; o <= FILTER_R; ++o) {
                T_ zq = 0, vq = 0, wq = 0;
                if (pos + o >= 0 && pos + o < size) { /* the torch passes pad with zeros */
                    const int64_t qx = px + o * step;
                    zq = z[qx];
                    vq = value[qx] * weight[qx];
                    wq = weight[qx];
                }
                const T_ fo = (T_)o;
                const T_ zexp = ortho ? zp - fo * slope : dq / (d0 + fo * slope);
                const T_ ge = o == 0 ? g0 : ((o == 1 || o == -1) ? e1[px] : e4[px]);
                const T_ g = ge * (T_)(FABS_(zq - zexp) < tol);
                acc = acc + g * vq;
                wsum = wsum + g * wq;
            }
            out_value[px] = wsum > zero ? acc / (wsum < tiny ? tiny : wsum) : value[px];
            out_weight[px] = wsum;
        }
    }
}

/* The per-pixel passes of temporal SSAO (tctorch/techniques/tssao.py) that are not the sampler:
   invalidation_confidence after its entry selection (the previous positions and rotated bases, the
   sample-distance loop with surface_depth and _occluder_distance inlined, the comparison and the
   confidence, in two passes around torch's square roots) and the two 1-D passes of convergence_filter; included by reproject.h once per float type (its
   macros). As in ssao_body.h the torch code is the reference and this follows it operation by
   operation, in the same float type and order, so the outputs are the same bits. What the torch code
   computes once per frame (the entries' previous positions and frames, the filter's radii and
   Gaussian weights, whose exp is torch's) stays in torch and is passed in. */

#ifndef FILTER_R
#define FILTER_R 2 /* the filter's taps each side (tctorch.techniques.tssao.FILTER_TAPS) */
#endif

#ifndef TSSAO_CAM
#define TSSAO_CAM 28 /* per-batch camera values of tssao_confidence_pre (kernels.TSSAO_CAM) */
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

/* The entries' lists of both frames for one block of invalidation_confidence's fused pass: this frame's
   gathered from its per-hit-pixel lists, the previous frame's computed from the motion (as the torch path
   builds pp, basis_prev, hp_prev, hb_prev). */
typedef struct {
    T_ p[3][TSSAO_BLOCK], bas[9][TSSAO_BLOCK], hp[3][TSSAO_BLOCK], hb[9][TSSAO_BLOCK];
} SUF(TssaoLists);

/* x' = M x, M (3, 3) row-major, as tssao.py's _rotate: ((m0 x0 + m1 x1) + m2 x2) per row */
#define TSSAO_ROT(M_, x0_, x1_, x2_, c_) (((M_)[3 * (c_)] * (x0_) + (M_)[3 * (c_) + 1] * (x1_)) + (M_)[3 * (c_) + 2] * (x2_))

/* The first of invalidation_confidence's two fused passes, at the entries [r0, r1) of the B M selected
   entries: sel (B, M) int64 positions into the N per-hit-pixel lists of this frame (index (B, N) flat pixel
   indices; p (3, B N), bas (3, 3, B N), hp (3, B N), hb (3, 3, B N); planes (B (H + 2) (W + 2), 4)
   interleaved; flags NULL or (B (H + 2) (W + 2)) uint8 moving-object flags), motion (B, 2, H, W) backward
   motion in pixels and pdepth (B, H, W) the previous view z, both in T_; cam (B, TSSAO_CAM) per batch
   element: jitter (x, y), the previous camera's fx, fy, cx, cy, skew, the rotation current view ->
   previous view (3, 3), the previous camera's pixel_from_view A (3, 3) and t (3), all rounded to T_; the
   previous frame's planes1 / flags1; kern (K, 3) float64 the offsets times R. Writes dist2 (2, K, B M) the
   squared occluder distances in both frames (+inf: none within reach), moved (K, B M) uint8 (see
   tssao_distances; 1 without flags) and ok (B M) uint8: the entry is selected (selok) and has a finite
   previous position. Returns 1 on a NaN pixel coordinate (outputs incomplete), -1 when the block memory
   could not be allocated, else 0. */
int SUF(tssao_confidence_pre)(int64_t B, int64_t N, int64_t M, int64_t H, int64_t W, int64_t K, int ortho,
                              int fused, const int64_t* restrict sel, const uint8_t* restrict selok,
                              const int64_t* restrict index, const T_* restrict p, const T_* restrict bas,
                              const T_* restrict hp, const T_* restrict hb, const T_* restrict planes,
                              const uint8_t* restrict flags, const T_* restrict motion, const T_* restrict pdepth,
                              const T_* restrict cam, const T_* restrict planes1, const uint8_t* restrict flags1,
                              const double* restrict kern, double reach_d, double grazing_d, T_* restrict dist2,
                              uint8_t* restrict moved, uint8_t* restrict ok, int64_t r0, int64_t r1) {
    const int64_t BM = B * M, BN = B * N, HW = H * W, PHW = (H + 2) * (W + 2);
    const T_ reach = (T_)reach_d, grazing = (T_)grazing_d, zero = 0, one = 1, half = (T_)0.5;
    const T_ ulim = (T_)((double)W + 1.5), vlim = (T_)((double)H + 1.5);
    const int32_t rowlen = (int32_t)(W + 2);
    const int any_flags = flags != NULL || flags1 != NULL;
    SUF(TssaoBlock)* s = (SUF(TssaoBlock)*)aligned_alloc(64, (sizeof(SUF(TssaoBlock)) + 63) / 64 * 64);
    SUF(TssaoLists)* cur = (SUF(TssaoLists)*)aligned_alloc(64, (2 * sizeof(SUF(TssaoLists)) + 63) / 64 * 64);
    if (!s || !cur) {
        free(s);
        free(cur);
        return -1;
    }
    SUF(TssaoLists)* prv = cur + 1;
    int32_t boff[TSSAO_BLOCK];
    int bad = 0;
    const int32_t w32 = (int32_t)W;
    int64_t b = M > 0 ? r0 / M : 0, bend = (b + 1) * M; /* the batch element of entry r, stepped (no division) */
    for (int64_t o0 = r0; o0 < r1; o0 += TSSAO_BLOCK) {
        const int n = (int)(r1 - o0 < TSSAO_BLOCK ? r1 - o0 : TSSAO_BLOCK);
        for (int i = 0; i < n; ++i) {
            const int64_t r = o0 + i;
            while (r >= bend) {
                ++b;
                bend += M;
            }
            const int64_t e = b * N + sel[r];
            const int32_t idx = (int32_t)index[e], row = idx / w32, col = idx - row * w32; /* size_ok: int32 */
            const T_* restrict c = cam + b * TSSAO_CAM;
            boff[i] = (int32_t)(b * PHW);
            for (int a = 0; a < 3; ++a) {
                cur->p[a][i] = p[a * BN + e];
                cur->hp[a][i] = hp[a * BN + e];
            }
            for (int a = 0; a < 9; ++a) {
                cur->bas[a][i] = bas[a * BN + e];
                cur->hb[a][i] = hb[a * BN + e];
            }
            /* without a finite previous position the taps miss the pixel: nothing to invalidate */
            T_ mx = motion[b * 2 * HW + idx], my = motion[(b * 2 + 1) * HW + idx], zp = pdepth[b * HW + idx];
            const int has = (zp == zp) & (zp > zero) & (zp < (T_)INFINITY) & (mx - mx == zero) & (my - my == zero);
            ok[r] = (uint8_t)(has & (selok[r] != 0));
            if (!has) {
                mx = zero;
                my = zero;
                zp = one;
            }
            /* pixel_to_view of the previous camera at (col + 0.5 + jitter + motion, row + 0.5 + ...) */
            const T_ qx = (((T_)col + half) + c[0]) + mx, qy = (((T_)row + half) + c[1]) + my;
            const T_ yv = (qy - c[5]) / c[3], xv = ((qx - c[4]) - c[6] * yv) / c[2];
            T_ q0 = xv, q1 = yv;
            if (!ortho) {
                q0 = xv * zp;
                q1 = yv * zp;
            }
            prv->p[0][i] = q0;
            prv->p[1][i] = q1;
            prv->p[2][i] = zp;
            const T_ *restrict rot = c + 7, *restrict am = c + 16, *restrict t = c + 25;
            for (int a = 0; a < 3; ++a) prv->hp[a][i] = TSSAO_ROT(am, q0, q1, zp, a) + t[a];
            for (int v = 0; v < 3; ++v) {
                const T_ x0 = cur->bas[3 * v][i], x1 = cur->bas[3 * v + 1][i], x2 = cur->bas[3 * v + 2][i];
                const T_ y0 = TSSAO_ROT(rot, x0, x1, x2, 0), y1 = TSSAO_ROT(rot, x0, x1, x2, 1),
                         y2 = TSSAO_ROT(rot, x0, x1, x2, 2);
                prv->bas[3 * v][i] = y0;
                prv->bas[3 * v + 1][i] = y1;
                prv->bas[3 * v + 2][i] = y2;
                for (int a = 0; a < 3; ++a) prv->hb[3 * v + a][i] = TSSAO_ROT(am, y0, y1, y2, a);
            }
        }
        for (int64_t k = 0; k < K; ++k) {
            const T_ kx = (T_)kern[3 * k], ky = (T_)kern[3 * k + 1], kz = (T_)kern[3 * k + 2];
            uint8_t* restrict mk = moved + k * BM + o0;
            for (int i = 0; i < n; ++i) mk[i] = (uint8_t)!any_flags;
#define TSSAO_CALL(o_, f_, L, PL, FL, OUT)                                                                     \
    SUF(tssao_distances)(s, o_, f_, 0, n, TSSAO_BLOCK, &L->p[0][0], &L->bas[0][0], &L->hp[0][0], &L->hb[0][0], \
                         kx, ky, kz, PL, FL, boff, rowlen, ulim, vlim, reach, grazing, OUT, mk)
#define TSSAO_BOTH(o_, f_)                                                \
    (TSSAO_CALL(o_, f_, cur, planes, flags, dist2 + k * BM + o0) |        \
     TSSAO_CALL(o_, f_, prv, planes1, flags1, dist2 + (K + k) * BM + o0))
            bad |= ortho ? (fused ? TSSAO_BOTH(1, 1) : TSSAO_BOTH(1, 0)) : (fused ? TSSAO_BOTH(0, 1) : TSSAO_BOTH(0, 0));
#undef TSSAO_BOTH
#undef TSSAO_CALL
            if (any_flags) /* a frame without flags: any of its pixels may move */
                for (int i = 0; i < n; ++i) mk[i] |= (uint8_t)(flags == NULL || flags1 == NULL);
        }
    }
    free(s);
    free(cur);
    return bad;
}
#undef TSSAO_ROT

/* torch.maximum: NaN where either is */
static inline T_ SUF(tssao_max)(T_ a, T_ b) { return (a != a || b != b) ? a + b : (a > b ? a : b); }

/* The second fused pass of invalidation_confidence, after torch's square roots of dist2 (the first pass's
   output, in place: its sqrt is not the correctly rounded one, so it stays torch's): at the entries
   [r0, r1) of the B M selected ones, the relative change of the distances capped at cap and floored at
   floor, times moved (K, B M) unless it is NULL (no flags in either frame), its maximum over the K
   offsets, the confidence clamp(2 - delta / thr, 0, 1) (NaN: 0) where ok, lowered into out (B, N) at the
   entry's position sel (out starts at 1; the unselected padding entries are skipped). */
void SUF(tssao_confidence_post)(int64_t B, int64_t N, int64_t M, int64_t K, const T_* restrict dist,
                                const uint8_t* restrict moved, const uint8_t* restrict ok,
                                const uint8_t* restrict selok, const int64_t* restrict sel, double cap_d,
                                double floor_d, double thr_d, T_* restrict out, int64_t r0, int64_t r1) {
    const int64_t BM = B * M;
    const T_ cap = (T_)cap_d, floor_ = (T_)floor_d, thr = (T_)thr_d, zero = 0, one = 1, two = 2;
    for (int64_t r = r0; r < r1; ++r) {
        if (!selok[r]) continue;
        T_ delta = zero;
        for (int64_t k = 0; k < K; ++k) {
            T_ a = dist[k * BM + r], b = dist[(K + k) * BM + r];
            a = a > cap ? cap : a; /* clamp_(max=cap): NaN stays */
            b = b > cap ? cap : b;
            T_ den = SUF(tssao_max)(a, b);
            den = den < floor_ ? floor_ : den;
            T_ change = FABS_(a - b) / den;
            if (moved) change = change * (T_)moved[k * BM + r];
            delta = SUF(tssao_max)(delta, change);
        }
        T_ c = two - delta / thr;
        c = c < zero ? zero : (c > one ? one : c);
        c = c == c ? c : zero;
        if (!ok[r]) c = one;
        T_* restrict o = out + (r / M) * N + sel[r];
        *o = c < *o ? c : *o;
    }
}

/* The reductions of invalidation_region over the B H W pixels in one pass: moving (B, H, W) uint8, depth
   (B, H, W) and motion (B, 2, H, W) in T_. Writes coarse (B, ceil(H / blk), ceil(W / blk)) uint8, 1 where a
   pixel of the blk x blk block moves (max_pool2d's ceil_mode blocks), and stats[3]: the number of moving
   pixels, their least depth (+inf without any) and their largest finite |motion| component (0 without
   any; a pixel with a non-finite component counts for none, as torch's amax makes it NaN or inf). */
void SUF(tssao_region_stats)(int64_t B, int64_t H, int64_t W, int64_t blk, const uint8_t* restrict moving,
                             const T_* restrict depth, const T_* restrict motion, uint8_t* restrict coarse,
                             double* restrict stats) {
    const int64_t HW = H * W, hb = (H + blk - 1) / blk, wb = (W + blk - 1) / blk;
    const T_ zero = 0;
    int64_t count = 0;
    T_ zmin = (T_)INFINITY, vmax = zero;
    for (int64_t i = 0; i < B * hb * wb; ++i) coarse[i] = 0;
    for (int64_t b = 0; b < B; ++b)
        for (int64_t y = 0; y < H; ++y) {
            const int64_t row = b * HW + y * W;
            uint8_t* restrict crow = coarse + (b * hb + y / blk) * wb;
            const T_ *restrict mx = motion + b * 2 * HW + y * W, *restrict my = mx + HW;
            for (int64_t x = 0; x < W; ++x) {
                if (!moving[row + x]) continue;
                ++count;
                crow[x / blk] = 1;
                const T_ z = depth[row + x];
                zmin = z < zmin ? z : zmin;
                const T_ u = FABS_(mx[x]), v = FABS_(my[x]);
                if (u - u == zero && v - v == zero) { /* both finite */
                    const T_ s = u > v ? u : v;
                    vmax = s > vmax ? s : vmax;
                }
            }
        }
    stats[0] = (double)count;
    stats[1] = (double)zmin;
    stats[2] = (double)vmax;
}

/* The radii of convergence_filter before its square roots, at the pixels [r0, r1) of n (B H W) the sample
   counts: q = (1 / max(n, k)) k (torch's k / n.clamp(min=k), whose rdiv is reciprocal() * k). */
void SUF(tssao_filter_ratio)(const T_* restrict n, double k_d, T_* restrict q, int64_t r0, int64_t r1) {
    const T_ k = (T_)k_d, one = 1;
    for (int64_t i = r0; i < r1; ++i) {
        const T_ c = n[i] < k ? k : n[i]; /* clamp(min=k): NaN stays */
        q[i] = (one / c) * k;
    }
}

/* The rest of convergence_filter's radii after torch's square roots s = sqrt(q) (B H W), at the pixels
   [r0, r1): rad = radius * clamp((s - floor) / (1 - floor), 0, 1) with floor = sqrt(k / f); todo = hit &
   (rad >= rmin) (uint8); inv = 2 / max(rad, rmin)^2 (torch's rdiv: reciprocal() * 2), and the arguments
   of the Gaussian weights at 1 and 2 pixels, e1 = inv * -1 and e4 = inv * -4 (their exp is torch's).
   Returns the number of pixels to filter. */
int64_t SUF(tssao_filter_radius)(const T_* restrict s, const uint8_t* restrict hit, double floor_d, double radius_d,
                                 double rmin_d, T_* restrict inv, T_* restrict e1, T_* restrict e4,
                                 uint8_t* restrict todo, int64_t r0, int64_t r1) {
    const T_ floor_ = (T_)floor_d, span = (T_)(1.0 - floor_d), radius = (T_)radius_d, rmin = (T_)rmin_d;
    const T_ zero = 0, one = 1, two = 2, m1 = -1, m4 = -4;
    int64_t count = 0;
    for (int64_t i = r0; i < r1; ++i) {
        T_ f = (s[i] - floor_) / span;
        f = f < zero ? zero : (f > one ? one : f); /* clamp(0, 1): NaN stays */
        const T_ rad = radius * f;
        const uint8_t t = (uint8_t)(hit[i] & (rad >= rmin));
        todo[i] = t;
        count += t;
        const T_ c = rad < rmin ? rmin : rad;
        const T_ v = (one / (c * c)) * two;
        inv[i] = v;
        e1[i] = v * m1;
        e4[i] = v * m4;
    }
    return count;
}

/* One 1-D pass of convergence_filter at the pixels [j0, j0 + n) (n <= TSSAO_BLOCK) of image row i of batch
   element b: axis 0 along the row (the columns pass), 1 along the column (the rows pass); arguments as
   tssao_filter's. The pixels run tap by tap (vectorized); the neighbours outside the image are the zeros the
   torch passes pad with. */
static inline __attribute__((always_inline)) void SUF(tssao_filter_span)(
    int64_t B, int64_t H, int64_t W, int axis, int ortho, const T_* restrict planes, const T_* restrict z,
    const T_* restrict inv, const T_* restrict e1, const T_* restrict e4, const T_* restrict value,
    const T_* restrict weight, T_ tol, T_* restrict out_value, T_* restrict out_weight, int64_t b, int64_t i,
    int64_t j0, int n) {
    const int64_t PHW = (H + 2) * (W + 2), L = B * PHW, HW = H * W;
    const T_ tiny = sizeof(T_) == 4 ? (T_)FLT_MIN : (T_)DBL_MIN, zero = 0, one = 1;
    enum { C = TSSAO_BLOCK, PAD = C + 2 * FILTER_R };
    T_ slope[C], d0[C], acc[C], wsum[C], g0[C], zeros[C];
    /* axis 0: the chunk's neighbours along the row, padded (z, value * weight, weight) */
    T_ zr[PAD], vr[PAD], wr[PAD];
    const T_ vv = (T_)i + (T_)1.5;
    const int64_t row = b * HW + i * W, prow = b * PHW + (i + 1) * (W + 2) + 1;
    const T_ *restrict m0 = planes + prow, *restrict m1 = planes + L + prow, *restrict m2 = planes + 2 * L + prow,
             *restrict dq = planes + 3 * L + prow;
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
        zeros[j] = 0;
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

/* One 1-D pass of convergence_filter over the image rows [r0, r1) of the B H rows: axis 0 along each row
   (the columns pass), 1 along each column (the rows pass). planes (4, B (H + 2) (W + 2)) the padded
   tangent planes; z (B H W) the view depth (0 at background); inv (B H W) 1 / (2 sigma^2), e1 / e4 its
   Gaussian weights at distance 1 / 2 (torch's exp(-inv), exp(-4 inv)); value, weight (B H W) the pass's
   input; tol the plane tolerance, world units; mask NULL (every pixel) or (B H W) uint8: the pixels to
   compute (the others are not written; inv, e1, e4 are read at these only, value and weight at them and
   their neighbours along the axis). Writes the pass's value and weight (B H W). Each row runs in chunks of
   TSSAO_BLOCK pixels (with a mask: its runs, in such chunks; a row without any is skipped). */
void SUF(tssao_filter)(int64_t B, int64_t H, int64_t W, int axis, int ortho, const T_* restrict planes,
                       const T_* restrict z, const T_* restrict inv, const T_* restrict e1, const T_* restrict e4,
                       const T_* restrict value, const T_* restrict weight, double tol_d,
                       const uint8_t* restrict mask, T_* restrict out_value, T_* restrict out_weight, int64_t r0,
                       int64_t r1) {
    const T_ tol = (T_)tol_d;
    for (int64_t r = r0; r < r1; ++r) {
        const int64_t b = r / H, i = r % H;
        const uint8_t* restrict mr = mask ? mask + r * W : NULL;
        for (int64_t j0 = 0; j0 < W;) {
            int64_t n = W - j0 < TSSAO_BLOCK ? W - j0 : TSSAO_BLOCK;
            if (mr) {
                while (j0 < W && !mr[j0]) ++j0;
                n = 0;
                while (j0 + n < W && n < TSSAO_BLOCK && mr[j0 + n]) ++n;
                if (!n) break;
            }
            SUF(tssao_filter_span)(B, H, W, axis, ortho, planes, z, inv, e1, e4, value, weight, tol, out_value,
                                   out_weight, b, i, j0, (int)n);
            j0 += n;
        }
    }
}

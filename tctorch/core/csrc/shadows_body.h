/* The shadow kernels of tctorch/techniques/shadows.py, included by reproject.h once per float type (its
   macros): shadow_nearest (below), shadow_test (the shadow-map test of one map), shadow_settle_rows /
   shadow_settle_update (the settled path around the test) and shadow_equal / shadow_same_bytes (the static
   check's comparison of G-buffer layers).

   The selection of PixelCorrectShadows' update="nearest" (tctorch/techniques/shadows.py,
   PixelCorrectShadows._nearest), one pass over the pixels instead of ~30 tensor passes; included by
   reproject.h once per float type (its macros). The torch code is the reference: this follows it
   operation by operation, in the same float type and order (no FMA contraction), so the results
   are the same bits.

   Per pixel p of batch b (planes of HW = H * W pixels):
     this frame's sample: c = (texel % ws + jit_x, texel / ws + jit_y, map[texel])
       (jit = the map camera's jitter + 0.5, per batch element or one for all; map (Bm, N), Bm 1 or B);
     the stored one: s = hist[b, :, q], q = p (identity: index and weight NULL) or the index of the tap of
       largest weight (the first of equal ones), when the pixel may use history (valid, inside, facing);
     use = that, and max(|s_x - c_x - off_x|, |s_y - c_y - off_y|) < max(|off_x|, |off_y|);
     out = use ? (depth - cbias * foot - (bias - cbias * foot) * min(2 d, 1) <= s_d) : vis;
     sample = use ? s : c;
     dist = use ? d : max(|off_x|, |off_y|) (the max-norm distance of the stored sample from the pixel's own
       map coordinate, texels), kept = use; dist and kept NULL: not written.
   hist NULL: no history (use = 0). A tap index outside the previous plane [0, PHW) uses no history.
   rows (B, HW) int64 or NULL: pixel p of the HW outputs is the pixel rows[b * HW + p] of the history's
   plane (identity taps only: the settled path's gathered rows), and valid is read there too. */

void SUF(shadow_nearest)(int64_t B, int64_t HW, int64_t ws, int64_t N, int64_t Bm, int64_t Bj, int64_t K,
                         int64_t PHW, int identity, const int64_t* restrict texel, const T_* restrict off,
                         const uint8_t* restrict inside, const uint8_t* restrict facing,
                         const uint8_t* restrict valid, const T_* restrict bias, const T_* restrict foot,
                         const T_* restrict depth, const T_* restrict vis, const T_* restrict map,
                         const T_* restrict jit, const T_* restrict hist, const int64_t* restrict index,
                         const T_* restrict weight, const int64_t* restrict rows, double cbias_d,
                         T_* restrict out, T_* restrict sample, T_* restrict dist, uint8_t* restrict kept,
                         int64_t r0, int64_t r1) {
    const T_ cbias = (T_)cbias_d, one = (T_)1, two = (T_)2;
    const int64_t blocks = (HW + 1023) / 1024; /* the "rows" _run splits: blocks of 1024 pixels per batch element */
    for (int64_t br = r0; br < r1; ++br) {
        const int64_t b = br / blocks, p0 = (br % blocks) * 1024;
        const int64_t p1 = p0 + 1024 < HW ? p0 + 1024 : HW;
        const T_ jx = jit[(Bj == 1 ? 0 : b) * 2], jy = jit[(Bj == 1 ? 0 : b) * 2 + 1];
        const T_* restrict mb = map + (Bm == 1 ? 0 : b) * N;
        const int64_t o1 = b * HW, o2 = b * 2 * HW, o3 = b * 3 * HW;
        for (int64_t p = p0; p < p1; ++p) {
            const int64_t t = texel[o1 + p];
            const T_ cx = (T_)(t % ws) + jx, cy = (T_)(t / ws) + jy, cd = mb[t];
            int use = 0;
            T_ sx = cx, sy = cy, sd = cd, lit = 0, dsel = 0;
            const int64_t vq = rows ? b * PHW + rows[o1 + p] : o1 + p;
            if (hist && valid[vq] && inside[o1 + p] && facing[o1 + p]) {
                int64_t q = rows ? rows[o1 + p] : p;
                if (!identity) {
                    T_ top = weight[b * K * HW + p];
                    q = index[b * K * HW + p];
                    for (int64_t k = 1; k < K; ++k) {
                        const T_ wk = weight[(b * K + k) * HW + p];
                        if (wk > top) { top = wk; q = index[(b * K + k) * HW + p]; }
                    }
                }
                if (q >= 0 && q < PHW) {
                    const T_* restrict h = hist + b * 3 * PHW + q;
                    const T_ hx = h[0], hy = h[PHW], hd = h[2 * PHW];
                    const T_ ox = off[o2 + p], oy = off[o2 + HW + p];
                    const T_ nx = FABS_(hx - cx - ox), ny = FABS_(hy - cy - oy);
                    T_ d = nx > ny ? nx : ny;
                    const T_ ax = FABS_(ox), ay = FABS_(oy);
                    if (d < (ax > ay ? ax : ay)) {
                        const T_ c = cbias * foot[o1 + p];
                        dsel = d;
                        d = d * two;
                        if (d > one) d = one;
                        const T_ slope = (bias[o1 + p] - c) * d;
                        const T_ recv = depth[o1 + p] - c - slope;
                        use = 1;
                        lit = recv <= hd ? one : (T_)0;
                        sx = hx; sy = hy; sd = hd;
                    }
                }
            }
            out[o1 + p] = use ? lit : vis[o1 + p];
            if (dist) {
                if (!use) {
                    const T_ ax = FABS_(off[o2 + p]), ay = FABS_(off[o2 + HW + p]);
                    dsel = ax > ay ? ax : ay;
                }
                dist[o1 + p] = dsel;
                kept[o1 + p] = (uint8_t)use;
            }
            sample[o3 + p] = sx;
            sample[o3 + HW + p] = sy;
            sample[o3 + 2 * HW + p] = sd;
        }
    }
}

/* The shadow-map test of one map (tctorch/techniques/shadows.py, _test_one), one pass over the receivers
   instead of ~100 tensor passes; the torch code is the reference, followed operation by operation in the
   same float type and order (its dot products and the 3x4 transform are written there as the same
   fixed-order sums), so the results are the same bits.

   Per receiver p of batch b (planes of HWi pixels; with rows, output pixel p of the HWo reads receiver
   rows[b * HWo + p], else HWo = HWi and p reads p), camera c = b (or 0 for one camera), its parameters
   cam[c * SHADOW_CAM_PARAMS + ...]: view_from_world rows 0-2 (12, row major), fx, fy, cx, cy, skew,
   jitter x, y, the view direction in world (3), the eye (3) (SHADOW_CAM_* below):
     v = the 3x4 transform of p (((m0 x + m1 y) + m2 z) + m3 per row); orthographic: (u, w) = (v_x, v_y),
       perspective: (v_x / v_z, v_y / v_z); q = ((fx u + skew w) + cx, fy w + cy), z = v_z;
     footprint: 1 / fx (orthographic), max(z, min_depth) / fx (perspective);
     to-light: -forward (orthographic), (eye - p) / max(|eye - p|, min_depth) (perspective, the norm the
       square root of ((dx dx + dy dy) + dz dz));
     with normals n: cos = (n_x l_x + n_y l_y) + n_z l_z, facing = cos > 0, sin = sqrt(max(1 - cos cos, 0)),
       tan = min(facing ? sin / max(cos, 1e-30) : 0, max_slope); the normal offset (normal_scale > 0) moves
       p by n (normal_scale footprint) and projects it again (q, z, footprint of the moved point);
     bias = (constant + slope_reach tan) footprint; u = q - jitter, zeroed unless u and z are finite; cell =
       floor(u); inside = hit, finite, cell in the map, z > min_depth and -(l . forward) >= cos_cone
       (perspective; the cone only with one); receiver = z - bias;
     pcf 0: lit = receiver <= map[texel], texel = clamp(cell_y) ws + clamp(cell_x);
     pcf k: lit = clamp((sum over the k x k grid and its 2x2 bilinear taps, in the torch loop's order, of
       (wx wy) (receiver <= map[tap])) / (k k), 0, 1);
     vis = hit and facing ? (inside ? lit : outside) : 0; offset = inside ? (u - cell) - 1/2 : 0;
     texel, depth = inside ? texel, z : 0; facing out = hit and facing.
   Outputs of map l of L (channel l of (B, L, HWo); offset channels 2l, 2l + 1 of (B, 2L, HWo)).
   The square roots: float32 rounds the double root (the torch reference's x.double().sqrt().float(): the
   correctly rounded float root); float64 reads them from sq_norm / sq_sin, which the caller fills between
   stages (stage 1 writes |eye - p|^2 to sq_norm, stage 2 max(1 - cos cos, 0) to sq_sin, each in place of
   the root torch then takes; stage 0 computes everything), so that they are torch's own roots. */
#ifndef TCTORCH_SHADOW_TEST_ARGS
#define TCTORCH_SHADOW_TEST_ARGS
#define SHADOW_CAM_PARAMS 25
#define SHADOW_CAM_FX 12
#define SHADOW_CAM_JIT 17
#define SHADOW_CAM_FWD 19
#define SHADOW_CAM_EYE 22
typedef struct {
    int64_t B, HWi, HWo, Bc, Bm, hs, ws, L, l;
    int32_t ortho, cone, pcf, stage;
    double min_depth, cos_cone, normal_scale, constant, slope_reach, max_slope, tiny, outside;
    const void *pts, *nrm, *hit, *rows, *cam, *map;
    void *sq_norm, *sq_sin;
    void *vis, *offset, *inside, *texel, *bias, *foot, *depth, *facing;
} tc_shadow_test_args;
#endif

static inline T_ SUF(sh_root)(T_ x) {
    return (T_)sqrt((double)x); /* float: the correctly rounded root (double rounding is exact for a root) */
}

/* clamps as torch's clamp_min / clamp_max: a NaN stays NaN */
static inline T_ SUF(sh_max)(T_ x, T_ lo) { return x < lo ? lo : x; }
static inline T_ SUF(sh_min)(T_ x, T_ hi) { return x > hi ? hi : x; }

static inline int64_t SUF(sh_texel)(T_ x, T_ y, int64_t hs, int64_t ws) {
    const T_ cx = SUF(sh_min)(SUF(sh_max)(x, (T_)0), (T_)(ws - 1)), cy = SUF(sh_min)(SUF(sh_max)(y, (T_)0), (T_)(hs - 1));
    return (int64_t)cy * ws + (int64_t)cx;
}

static inline void SUF(sh_project)(const T_* restrict c, int ortho, T_ x, T_ y, T_ z, T_* restrict qx,
                                   T_* restrict qy, T_* restrict qz) {
    const T_ vx = ((c[0] * x + c[1] * y) + c[2] * z) + c[3];
    const T_ vy = ((c[4] * x + c[5] * y) + c[6] * z) + c[7];
    const T_ vz = ((c[8] * x + c[9] * y) + c[10] * z) + c[11];
    T_ u = vx, w = vy;
    if (!ortho) { u = vx / vz; w = vy / vz; }
    const T_* restrict k = c + SHADOW_CAM_FX;
    *qx = (k[0] * u + k[4] * w) + k[2];
    *qy = k[1] * w + k[3];
    *qz = vz;
}

#ifndef SH_CH
#define SH_CH 64 /* receivers per chunk: the stage arrays stay in L1 */
#endif

/* One chunk of n receivers (output pixels q0 .. q0 + n - 1 of batch element b) of shadow_test, the formulas
   above in branch-free loops over local arrays (they vectorize; ortho and with_nrm are constants where this
   is inlined). The texel is made in int32 (the map has fewer than 2^31 texels: the caller checks), widened
   at the store. */
static inline __attribute__((always_inline)) void SUF(shadow_test_chunk)(
        const tc_shadow_test_args* restrict a, const int ortho, const int with_nrm, int64_t b, int64_t q0, int n,
        const T_* restrict c, const T_* restrict mb) {
    const int64_t HWi = a->HWi, HWo = a->HWo, hs = a->hs, ws = a->ws, L = a->L, l = a->l;
    const int pcf = a->pcf, stage = a->stage;
    const T_ min_depth = (T_)a->min_depth, cos_cone = (T_)a->cos_cone, nscale = (T_)a->normal_scale;
    const T_ cbias = (T_)a->constant, sreach = (T_)a->slope_reach, max_slope = (T_)a->max_slope;
    const T_ tiny = (T_)a->tiny, outside = (T_)a->outside, one = (T_)1, zero = (T_)0, half = (T_)0.5;
    const int cone = !ortho && a->cone, offset_on = with_nrm && nscale > zero;
    const T_ fx = c[SHADOW_CAM_FX], jx = c[SHADOW_CAM_JIT], jy = c[SHADOW_CAM_JIT + 1];
    const T_ f0 = c[SHADOW_CAM_FWD], f1 = c[SHADOW_CAM_FWD + 1], f2 = c[SHADOW_CAM_FWD + 2];
    const T_ e0 = c[SHADOW_CAM_EYE], e1 = c[SHADOW_CAM_EYE + 1], e2 = c[SHADOW_CAM_EYE + 2];
    const T_ wsf = (T_)ws, hsf = (T_)hs, wsm = (T_)(ws - 1), hsm = (T_)(hs - 1);
    const int32_t ws32 = (int32_t)ws;
    const int64_t* restrict rows = (const int64_t*)a->rows;
    const T_* restrict pts = (const T_*)a->pts + b * 3 * HWi;
    const T_* restrict nrm = with_nrm ? (const T_*)a->nrm + b * 3 * HWi : NULL;
    const uint8_t* restrict hitp = (const uint8_t*)a->hit + b * HWi;
    const int64_t oi = (b * L + l) * HWo + q0, oo = (b * 2 * L + 2 * l) * HWo + q0, os = b * HWo + q0;
    T_ X[SH_CH], Y[SH_CH], Z[SH_CH], NX[SH_CH], NY[SH_CH], NZ[SH_CH], QX[SH_CH], QY[SH_CH], QZ[SH_CH];
    T_ FT[SH_CH], TN[SH_CH], CN[SH_CH], RC[SH_CH], UX[SH_CH], UY[SH_CH], CX[SH_CH], CY[SH_CH], LT[SH_CH];
    int32_t HT[SH_CH], FC[SH_CH], IN[SH_CH], TX[SH_CH];
    /* the receivers (gathered through rows) */
    for (int k = 0; k < n; ++k) {
        const int64_t ip = rows ? rows[b * HWo + q0 + k] : q0 + k;
        X[k] = pts[ip];
        Y[k] = pts[HWi + ip];
        Z[k] = pts[2 * HWi + ip];
        HT[k] = hitp[ip] != 0;
        if (with_nrm) {
            NX[k] = nrm[ip];
            NY[k] = nrm[HWi + ip];
            NZ[k] = nrm[2 * HWi + ip];
        }
    }
    if (stage == 1) { /* |eye - p|^2 (perspective) for torch's root */
        if (!ortho) {
            T_* restrict sqn = (T_*)a->sq_norm + os;
            for (int k = 0; k < n; ++k) {
                const T_ dx = e0 - X[k], dy = e1 - Y[k], dz = e2 - Z[k];
                sqn[k] = (dx * dx + dy * dy) + dz * dz;
            }
        }
        return;
    }
    const T_* restrict sqn = (const T_*)a->sq_norm;
    const T_* restrict sqs = (const T_*)a->sq_sin;
    for (int k = 0; k < n; ++k) {
        T_ qx, qy, z;
        SUF(sh_project)(c, ortho, X[k], Y[k], Z[k], &qx, &qy, &z);
        QX[k] = qx;
        QY[k] = qy;
        QZ[k] = z;
        FT[k] = ortho ? one / fx : SUF(sh_max)(z, min_depth) / fx;
    }
    /* the direction to the light, the cone's cosine, and with normals the slope of the bias */
    T_ LX[SH_CH], LY[SH_CH], LZ[SH_CH];
    if (ortho)
        for (int k = 0; k < n; ++k) {
            LX[k] = -f0;
            LY[k] = -f1;
            LZ[k] = -f2;
        }
    else {
        if (sqn)
            for (int k = 0; k < n; ++k) CN[k] = sqn[os + k];
        else
            for (int k = 0; k < n; ++k) {
                const T_ dx = e0 - X[k], dy = e1 - Y[k], dz = e2 - Z[k];
                CN[k] = SUF(sh_root)((dx * dx + dy * dy) + dz * dz);
            }
        for (int k = 0; k < n; ++k) {
            const T_ dx = e0 - X[k], dy = e1 - Y[k], dz = e2 - Z[k];
            const T_ norm = SUF(sh_max)(CN[k], min_depth);
            LX[k] = dx / norm;
            LY[k] = dy / norm;
            LZ[k] = dz / norm;
        }
    }
    if (with_nrm) {
        for (int k = 0; k < n; ++k) {
            const T_ cs = (NX[k] * LX[k] + NY[k] * LY[k]) + NZ[k] * LZ[k];
            FC[k] = cs > zero;
            CN[k] = cs;
            TN[k] = SUF(sh_max)(one - cs * cs, zero); /* sin^2 */
        }
        if (stage == 2) { /* max(1 - cos cos, 0) for torch's root */
            T_* restrict o = (T_*)a->sq_sin + os;
            for (int k = 0; k < n; ++k) o[k] = TN[k];
            return;
        }
        if (sqs)
            for (int k = 0; k < n; ++k) TN[k] = sqs[os + k];
        else
            for (int k = 0; k < n; ++k) TN[k] = SUF(sh_root)(TN[k]);
        for (int k = 0; k < n; ++k) {
            const T_ cs = CN[k];
            TN[k] = SUF(sh_min)(FC[k] ? TN[k] / SUF(sh_max)(cs, tiny) : zero, max_slope);
        }
        if (offset_on) /* the normal offset: the moved point projected again */
            for (int k = 0; k < n; ++k) {
                const T_ kk = nscale * FT[k];
                T_ qx, qy, z;
                SUF(sh_project)(c, ortho, X[k] + NX[k] * kk, Y[k] + NY[k] * kk, Z[k] + NZ[k] * kk, &qx, &qy, &z);
                QX[k] = qx;
                QY[k] = qy;
                QZ[k] = z;
                FT[k] = ortho ? one / fx : SUF(sh_max)(z, min_depth) / fx;
            }
    } else {
        if (stage) return;
        for (int k = 0; k < n; ++k) {
            FC[k] = 1;
            TN[k] = zero;
        }
    }
    if (stage) return;
    for (int k = 0; k < n; ++k) {
        const T_ z = QZ[k];
        const T_ dbias = (cbias + sreach * TN[k]) * FT[k];
        T_ ux = QX[k] - jx, uy = QY[k] - jy;
        const int finite = (ux - ux == zero) & (uy - uy == zero) & (z - z == zero);
        ux = finite ? ux : zero;
        uy = finite ? uy : zero;
        const T_ cx = FLOOR_(ux), cy = FLOOR_(uy);
        int in = HT[k] & finite & (cx >= zero) & (cx < wsf) & (cy >= zero) & (cy < hsf);
        if (!ortho) in &= z > min_depth;
        if (cone) in &= -((LX[k] * f0 + LY[k] * f1) + LZ[k] * f2) >= cos_cone;
        const T_ tcx = SUF(sh_min)(SUF(sh_max)(cx, zero), wsm), tcy = SUF(sh_min)(SUF(sh_max)(cy, zero), hsm);
        TX[k] = (int32_t)tcy * ws32 + (int32_t)tcx;
        IN[k] = in;
        UX[k] = ux;
        UY[k] = uy;
        CX[k] = cx;
        CY[k] = cy;
        RC[k] = z - dbias;
        CN[k] = dbias;
    }
    if (pcf == 0)
        for (int k = 0; k < n; ++k) LT[k] = RC[k] <= mb[TX[k]] ? one : zero;
    else {
        const T_ kk = (T_)(pcf * pcf), khalf = (T_)((pcf - 1) / 2.0);
        for (int k = 0; k < n; ++k) {
            const T_ ux = UX[k], uy = UY[k], recv = RC[k];
            T_ lit = zero;
            for (int ga = 0; ga < pcf; ++ga) {
                for (int gc = 0; gc < pcf; ++gc) {
                    const T_ tx = (ux + ((T_)gc - khalf)) - half, ty = (uy + ((T_)ga - khalf)) - half;
                    const T_ x0 = FLOOR_(tx), y0 = FLOOR_(ty);
                    const T_ wx1 = tx - x0, wy1 = ty - y0;
                    for (int dy = 0; dy < 2; ++dy) {
                        const T_ wy = dy ? wy1 : one - wy1;
                        for (int dx = 0; dx < 2; ++dx) {
                            const T_ wx = dx ? wx1 : one - wx1;
                            const int64_t t = SUF(sh_texel)(x0 + (T_)dx, y0 + (T_)dy, hs, ws);
                            lit = lit + (wx * wy) * (recv <= mb[t] ? one : zero);
                        }
                    }
                }
            }
            LT[k] = SUF(sh_min)(SUF(sh_max)(lit / kk, zero), one);
        }
    }
    T_* restrict o_vis = (T_*)a->vis + oi;
    T_* restrict o_ox = (T_*)a->offset + oo;
    T_* restrict o_oy = o_ox + HWo;
    uint8_t* restrict o_in = (uint8_t*)a->inside + oi;
    int64_t* restrict o_tex = (int64_t*)a->texel + oi;
    T_* restrict o_bias = (T_*)a->bias + oi;
    T_* restrict o_foot = (T_*)a->foot + oi;
    T_* restrict o_depth = (T_*)a->depth + oi;
    uint8_t* restrict o_face = (uint8_t*)a->facing + oi;
    for (int k = 0; k < n; ++k) {
        const int in = IN[k], lit_face = HT[k] & FC[k];
        const T_ vis = in ? LT[k] : outside;
        o_vis[k] = lit_face ? vis : zero;
        o_ox[k] = in ? (UX[k] - CX[k]) - half : zero;
        o_oy[k] = in ? (UY[k] - CY[k]) - half : zero;
        o_in[k] = (uint8_t)in;
        o_tex[k] = in ? (int64_t)TX[k] : 0;
        o_bias[k] = CN[k];
        o_foot[k] = FT[k];
        o_depth[k] = in ? QZ[k] : zero;
        o_face[k] = (uint8_t)lit_face;
    }
}

void SUF(shadow_test)(const tc_shadow_test_args* a, int64_t r0, int64_t r1) {
    const int64_t HWo = a->HWo, hs = a->hs, ws = a->ws;
    const int64_t blocks = (HWo + 1023) / 1024; /* the "rows" _run splits: blocks of 1024 pixels per batch element */
    const int ortho = a->ortho, with_nrm = a->nrm != NULL;
    for (int64_t br = r0; br < r1; ++br) {
        const int64_t b = br / blocks, p0 = (br % blocks) * 1024;
        const int64_t p1 = p0 + 1024 < HWo ? p0 + 1024 : HWo;
        const T_* restrict c = (const T_*)a->cam + (a->Bc == 1 ? 0 : b) * SHADOW_CAM_PARAMS;
        const T_* restrict mb = (const T_*)a->map + (a->Bm == 1 ? 0 : b) * (hs * ws);
        for (int64_t q0 = p0; q0 < p1; q0 += SH_CH) {
            const int n = (int)(p1 - q0 < SH_CH ? p1 - q0 : SH_CH);
            if (ortho) {
                if (with_nrm) SUF(shadow_test_chunk)(a, 1, 1, b, q0, n, c, mb);
                else SUF(shadow_test_chunk)(a, 1, 0, b, q0, n, c, mb);
            } else {
                if (with_nrm) SUF(shadow_test_chunk)(a, 0, 1, b, q0, n, c, mb);
                else SUF(shadow_test_chunk)(a, 0, 0, b, q0, n, c, mb);
            }
        }
    }
}

/* The settled path of PixelCorrectShadows (shadows.py, PixelCorrectShadows._step_settled), around the test of
   the gathered rows: which pixels to test, and the state after it, instead of ~60 small tensor operations.
   Planes of HW pixels, B batch elements; bools as uint8. */

/* Pass over the pixels of batch element b (one band per element): todo = hit and (not settled or phase ==
   phase_value) (the refresh_mask of the frame); rows[b * HW + k] the k-th todo pixel in raster order,
   counts[b] their number, hits[b] the hit pixels. */
void SUF(shadow_settle_rows)(int64_t HW, const uint8_t* restrict hit, const uint8_t* restrict settled,
                             const int64_t* restrict phase, int64_t phase_value, uint8_t* restrict todo,
                             int64_t* restrict rows, int64_t* restrict counts, int64_t* restrict hits, int64_t r0,
                             int64_t r1) {
    for (int64_t b = r0; b < r1; ++b) {
        const uint8_t* restrict hb = hit + b * HW;
        const uint8_t* restrict sb = settled + b * HW;
        uint8_t* restrict tb = todo + b * HW;
        int64_t* restrict rb = rows + b * HW;
        int64_t n = 0, nh = 0;
        for (int64_t p = 0; p < HW; ++p) {
            const int t = hb[p] && (!sb[p] || phase[p] == phase_value);
            tb[p] = (uint8_t)t;
            nh += hb[p] != 0;
            if (t) rb[n++] = p;
        }
        counts[b] = n;
        hits[b] = nh;
    }
}

/* _settled's rules at pixel q of batch element b: background, a kept sample nearer than settle_distance, or
   settle_frames agreeing tests away from an edge (settle_frames 0: that rule off). */
static inline uint8_t SUF(sh_settled)(int64_t q, const uint8_t* restrict hit, const T_* restrict dist,
                                      const uint8_t* restrict kept, const uint8_t* restrict agree,
                                      const uint8_t* restrict edge, T_ settle_distance, int64_t settle_frames) {
    int s = !hit[q] || (kept[q] && dist[q] < settle_distance);
    if (settle_frames > 0) s = s || (agree[q] >= settle_frames && edge[q]);
    return (uint8_t)s;
}

/* _uniform at pixel (i, j) of a plane: a hit pixel whose 3x3 neighbourhood of hit pixels holds one value of
   out > 1/2 */
static inline uint8_t SUF(sh_uniform)(int64_t i, int64_t j, int64_t H, int64_t W, const T_* restrict out,
                                      const uint8_t* restrict hit) {
    if (!hit[i * W + j]) return 0;
    int lit = 0, dark = 0;
    for (int64_t a = i - 1; a <= i + 1; ++a) {
        if (a < 0 || a >= H) continue;
        for (int64_t c = j - 1; c <= j + 1; ++c) {
            if (c < 0 || c >= W || !hit[a * W + c]) continue;
            if (out[a * W + c] > (T_)0.5) lit = 1; else dark = 1;
        }
    }
    return (uint8_t)!(lit && dark);
}

/* After the test and the selection of the N gathered rows per batch element (rows (B, N), the first counts[b]
   of them real; out, vis, dist (B, N), sample (B, 3, N), kept (B, N)): agree = out == vis == the previous output ?
   min(agree, 254) + 1 : 0, then the output, sample, dist, kept and agree of each row's pixel written into the
   full planes (shadow (B, HW), sample_full (B, 3, HW), ...); then the edge guard (edge) of the 3x3 neighbours
   of every pixel whose output changed is evaluated again and the settled rules at them and at every row's
   pixel (_update_settled). changed (B, N) scratch. One thread: the second pass writes across rows. */
void SUF(shadow_settle_update)(int64_t B, int64_t H, int64_t W, int64_t N, const int64_t* restrict rows,
                               const int64_t* restrict counts, const T_* restrict out, const T_* restrict vis,
                               const T_* restrict sample, const T_* restrict dist, const uint8_t* restrict kept,
                               T_* restrict shadow, T_* restrict sample_full, T_* restrict dist_full,
                               uint8_t* restrict kept_full, uint8_t* restrict agree_full,
                               const uint8_t* restrict hit, uint8_t* restrict edge, uint8_t* restrict settled,
                               uint8_t* restrict changed, double settle_distance_d, int64_t settle_frames) {
    const int64_t HW = H * W;
    const T_ settle_distance = (T_)settle_distance_d;
    for (int64_t b = 0; b < B; ++b) {
        const int64_t n = counts[b];
        for (int64_t p = 0; p < n; ++p) {
            const int64_t k = b * N + p, q = b * HW + rows[k];
            const T_ o = out[k], prev = shadow[q];
            const uint8_t ag = agree_full[q];
            agree_full[q] = (o == vis[k] && o == prev) ? (uint8_t)((ag < 254 ? ag : 254) + 1) : 0;
            changed[k] = o != prev;
            shadow[q] = o;
            for (int c = 0; c < 3; ++c) sample_full[(b * 3 + c) * HW + rows[k]] = sample[(b * 3 + c) * N + p];
            dist_full[q] = dist[k];
            kept_full[q] = kept[k];
        }
    }
    for (int64_t b = 0; b < B; ++b) {
        const int64_t n = counts[b], o = b * HW;
        for (int64_t p = 0; p < n; ++p) {
            const int64_t k = b * N + p;
            if (changed[k]) {
                const int64_t i = rows[k] / W, j = rows[k] % W;
                for (int64_t a = i - 1; a <= i + 1; ++a) {
                    if (a < 0 || a >= H) continue;
                    for (int64_t c = j - 1; c <= j + 1; ++c) {
                        if (c < 0 || c >= W) continue;
                        edge[o + a * W + c] = SUF(sh_uniform)(a, c, H, W, shadow + o, hit + o);
                        settled[o + a * W + c] = SUF(sh_settled)(o + a * W + c, hit, dist_full, kept_full,
                                                                 agree_full, edge, settle_distance, settle_frames);
                    }
                }
            }
            settled[o + rows[k]] = SUF(sh_settled)(o + rows[k], hit, dist_full, kept_full, agree_full, edge,
                                                   settle_distance, settle_frames);
        }
    }
}

/* 1 when a[i] == b[i] for every i < n (torch.equal of two float tensors: NaN differs from everything, -0 equals
   +0), stopping at the first block that differs (PixelCorrectShadows._may_skip: a G-buffer layer against the
   previous frame's). */
int SUF(shadow_equal)(const T_* restrict a, const T_* restrict b, int64_t n) {
    for (int64_t i0 = 0; i0 < n; i0 += 1024) {
        const int64_t i1 = i0 + 1024 < n ? i0 + 1024 : n;
        int same = 1;
        for (int64_t i = i0; i < i1; ++i) same &= a[i] == b[i];
        if (!same) return 0;
    }
    return 1;
}

/* 1 when the n bytes at a and b are equal (shadow_equal of bool layers) */
int SUF(shadow_same_bytes)(const void* a, const void* b, int64_t n) {
    return __builtin_memcmp(a, b, (size_t)n) == 0;
}

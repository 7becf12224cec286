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

void SUF(shadow_test)(const tc_shadow_test_args* a, int64_t r0, int64_t r1) {
    const int64_t HWi = a->HWi, HWo = a->HWo, hs = a->hs, ws = a->ws, L = a->L, l = a->l;
    const int ortho = a->ortho, pcf = a->pcf, stage = a->stage;
    const T_ min_depth = (T_)a->min_depth, cos_cone = (T_)a->cos_cone, nscale = (T_)a->normal_scale;
    const T_ cbias = (T_)a->constant, sreach = (T_)a->slope_reach, max_slope = (T_)a->max_slope;
    const T_ tiny = (T_)a->tiny, outside = (T_)a->outside, one = (T_)1, zero = (T_)0, half = (T_)0.5;
    const T_ kk = (T_)(pcf * pcf), khalf = (T_)((pcf - 1) / 2.0);
    const T_* restrict pts = (const T_*)a->pts;
    const T_* restrict nrm = (const T_*)a->nrm;
    const uint8_t* restrict hitp = (const uint8_t*)a->hit;
    const int64_t* restrict rows = (const int64_t*)a->rows;
    T_* restrict sqn = (T_*)a->sq_norm;
    T_* restrict sqs = (T_*)a->sq_sin;
    T_* restrict o_vis = (T_*)a->vis;
    T_* restrict o_off = (T_*)a->offset;
    uint8_t* restrict o_in = (uint8_t*)a->inside;
    int64_t* restrict o_tex = (int64_t*)a->texel;
    T_* restrict o_bias = (T_*)a->bias;
    T_* restrict o_foot = (T_*)a->foot;
    T_* restrict o_depth = (T_*)a->depth;
    uint8_t* restrict o_face = (uint8_t*)a->facing;
    const int64_t blocks = (HWo + 1023) / 1024; /* the "rows" _run splits: blocks of 1024 pixels per batch element */
    for (int64_t br = r0; br < r1; ++br) {
        const int64_t b = br / blocks, p0 = (br % blocks) * 1024;
        const int64_t p1 = p0 + 1024 < HWo ? p0 + 1024 : HWo;
        const T_* restrict c = (const T_*)a->cam + (a->Bc == 1 ? 0 : b) * SHADOW_CAM_PARAMS;
        const T_* restrict mb = (const T_*)a->map + (a->Bm == 1 ? 0 : b) * (hs * ws);
        const T_ fx = c[SHADOW_CAM_FX], jx = c[SHADOW_CAM_JIT], jy = c[SHADOW_CAM_JIT + 1];
        const T_* restrict fwd = c + SHADOW_CAM_FWD;
        const T_* restrict eye = c + SHADOW_CAM_EYE;
        const int64_t oi = (b * L + l) * HWo, oo = (b * 2 * L + 2 * l) * HWo, os = b * HWo;
        for (int64_t p = p0; p < p1; ++p) {
            const int64_t ip = rows ? rows[b * HWo + p] : p;
            const T_* restrict pb = pts + b * 3 * HWi + ip;
            T_ px = pb[0], py = pb[HWi], pz = pb[2 * HWi];
            const int hit = hitp[b * HWi + ip] != 0;
            T_ qx, qy, z;
            SUF(sh_project)(c, ortho, px, py, pz, &qx, &qy, &z);
            T_ foot = ortho ? one / fx : SUF(sh_max)(z, min_depth) / fx;
            T_ lx, ly, lz;
            if (ortho) {
                lx = -fwd[0]; ly = -fwd[1]; lz = -fwd[2];
            } else {
                const T_ dx = eye[0] - px, dy = eye[1] - py, dz = eye[2] - pz;
                T_ norm;
                if (stage == 1) { sqn[os + p] = (dx * dx + dy * dy) + dz * dz; continue; }
                norm = sqn ? sqn[os + p] : SUF(sh_root)((dx * dx + dy * dy) + dz * dz);
                norm = SUF(sh_max)(norm, min_depth);
                lx = dx / norm; ly = dy / norm; lz = dz / norm;
            }
            int facing = 1;
            T_ tan = zero;
            if (nrm) {
                const T_* restrict nb = nrm + b * 3 * HWi + ip;
                const T_ nx = nb[0], ny = nb[HWi], nz = nb[2 * HWi];
                const T_ cs = (nx * lx + ny * ly) + nz * lz;
                facing = cs > zero;
                const T_ s2 = SUF(sh_max)(one - cs * cs, zero);
                if (stage == 2) { sqs[os + p] = s2; continue; }
                const T_ sn = sqs ? sqs[os + p] : SUF(sh_root)(s2);
                tan = SUF(sh_min)(facing ? sn / SUF(sh_max)(cs, tiny) : zero, max_slope);
                if (nscale > zero) {
                    const T_ k = nscale * foot;
                    px = px + nx * k; py = py + ny * k; pz = pz + nz * k;
                    SUF(sh_project)(c, ortho, px, py, pz, &qx, &qy, &z);
                    foot = ortho ? one / fx : SUF(sh_max)(z, min_depth) / fx;
                }
            }
            if (stage) continue;
            const T_ dbias = (cbias + sreach * tan) * foot;
            T_ ux = qx - jx, uy = qy - jy;
            const int finite = isfinite(ux) && isfinite(uy) && isfinite(z);
            if (!finite) { ux = zero; uy = zero; }
            const T_ cx = FLOOR_(ux), cy = FLOOR_(uy);
            int in = hit && finite && cx >= zero && cx < (T_)ws && cy >= zero && cy < (T_)hs;
            if (!ortho) {
                in = in && z > min_depth;
                if (a->cone) in = in && -((lx * fwd[0] + ly * fwd[1]) + lz * fwd[2]) >= cos_cone;
            }
            const T_ recv = z - dbias;
            const int64_t texel = SUF(sh_texel)(cx, cy, hs, ws);
            T_ lit;
            if (pcf == 0) {
                lit = recv <= mb[texel] ? one : zero;
            } else {
                lit = zero;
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
                lit = SUF(sh_min)(SUF(sh_max)(lit / kk, zero), one);
            }
            T_ vis = in ? lit : outside;
            if (!(hit && facing)) vis = zero;
            o_vis[oi + p] = vis;
            o_off[oo + p] = in ? (ux - cx) - half : zero;
            o_off[oo + HWo + p] = in ? (uy - cy) - half : zero;
            o_in[oi + p] = (uint8_t)in;
            o_tex[oi + p] = in ? texel : 0;
            o_bias[oi + p] = dbias;
            o_foot[oi + p] = foot;
            o_depth[oi + p] = in ? z : zero;
            o_face[oi + p] = (uint8_t)(hit && facing);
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

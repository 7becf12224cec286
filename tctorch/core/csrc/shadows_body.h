/* The selection of PixelCorrectShadows' update="nearest" (tctorch/techniques/shadows.py,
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
   hist NULL: no history (use = 0). A tap index outside the previous plane [0, PHW) uses no history. */

void SUF(shadow_nearest)(int64_t B, int64_t HW, int64_t ws, int64_t N, int64_t Bm, int64_t Bj, int64_t K,
                         int64_t PHW, int identity, const int64_t* restrict texel, const T_* restrict off,
                         const uint8_t* restrict inside, const uint8_t* restrict facing,
                         const uint8_t* restrict valid, const T_* restrict bias, const T_* restrict foot,
                         const T_* restrict depth, const T_* restrict vis, const T_* restrict map,
                         const T_* restrict jit, const T_* restrict hist, const int64_t* restrict index,
                         const T_* restrict weight, double cbias_d, T_* restrict out, T_* restrict sample,
                         T_* restrict dist, uint8_t* restrict kept, int64_t r0, int64_t r1) {
    const T_ cbias = (T_)cbias_d, one = (T_)1, two = (T_)2;
    const int64_t rows = (HW + 1023) / 1024; /* the "rows" _run splits: blocks of 1024 pixels per batch element */
    for (int64_t br = r0; br < r1; ++br) {
        const int64_t b = br / rows, p0 = (br % rows) * 1024;
        const int64_t p1 = p0 + 1024 < HW ? p0 + 1024 : HW;
        const T_ jx = jit[(Bj == 1 ? 0 : b) * 2], jy = jit[(Bj == 1 ? 0 : b) * 2 + 1];
        const T_* restrict mb = map + (Bm == 1 ? 0 : b) * N;
        const int64_t o1 = b * HW, o2 = b * 2 * HW, o3 = b * 3 * HW;
        for (int64_t p = p0; p < p1; ++p) {
            const int64_t t = texel[o1 + p];
            const T_ cx = (T_)(t % ws) + jx, cy = (T_)(t / ws) + jy, cd = mb[t];
            int use = 0;
            T_ sx = cx, sy = cy, sd = cd, lit = 0, dsel = 0;
            if (hist && valid[o1 + p] && inside[o1 + p] && facing[o1 + p]) {
                int64_t q = p;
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

/* The combination pass of AlternateFrameDissolve (tctorch/techniques/lod.py, _step) in one pass over
   the pixels instead of ~40 tensor passes; included by reproject.h once per float type (its macros).
   The torch code is the reference: this follows it operation by operation, in the same float type
   (no FMA contraction), so the results are the same bits.

   Per pixel p of batch b (planes of HW = H * W pixels; the previous buffer's of PHW = PH * PW):
     v     = the visibility value of this frame's fragment: noise[p] when given, else the default tile's
             texel (VisibilityTexture.__call__): u = (x + z) * f, w = (y + z) * f in T_,
             col = floor(u) mod S, row = floor(w) mod S (torch.remainder: the sign of S), texel
             row * S + col in T_, 0 where that is NaN;
     i     = the pixel's entry of the per-object tables: clamp(id, -1, n) + 1 (lod._table_index);
     keep  = side FINE (0): v >= bound[i]; COARSE (1): v < bound[i] (lod._keep), bound = tab (B, n + 2);
   with a previous buffer buf (B, C + 3, PH, PW: colour, value, depth, object id):
     the taps (q_k, w_k, found) of p: computed here from the argument block ta (chunk_taps, as
             reprojection_taps computes them) or read from index / weight / valid (a frame's shared taps;
             index and weight NULL: the identity, q = p);
     the other fragment's colour the taps' sum w_0 buf[q_0] + w_1 buf[q_1] + ... (K = 1: nearest, 4:
             bilinear; in fetch's order), its value ov, depth oz and id read at the tap of largest weight
             (the first of equal ones, as torch.argmax: a texel's value and an id are not blended);
     oi    = i, or (by_id) the table entry of the fetched id (its round());
     okeep = found & (1 - side's test of ov with other[oi]) (the other side's table);
     take  = side FINE: okeep & (!keep | oz <= here * grow)  (lod._coarse_wins(keep, here, okeep, oz));
             COARSE: okeep & !(keep & (!okeep | here <= oz * grow)), here = prev_depth[p], grow = (T_)(1 + same)
             (the factor rounded once, as torch rounds the Python float it multiplies by);
     out   = take ? the other colour : sample;
   without one, out is NULL (the caller shows the sample) and not written. And every pixel writes the buffer the next frame reads: nbuf (B, C + 3, H, W)
   = (sample, v, min(depth, far) (NaN stays NaN, as torch.clamp), (T_)id). */

/* floor(x) mod S in [0, S) as torch's remainder of floor(x) (fmod, shifted by S where negative: the floor
   modulo, exact), or -1 where x is not finite (torch: NaN) */
static inline int64_t SUF(texel_mod)(T_ x, int64_t S) {
    double fx = floor((double)x);
    if (!(fabs(fx) < 4.0e18)) {  /* NaN, inf, or beyond int64: the floating-point formula */
        if (!(fx - fx == 0)) return -1;
        double m = fmod(fx, (double)S);
        return (int64_t)(m < 0 ? m + (double)S : m);
    }
    int64_t k = (int64_t)fx;
    if ((S & (S - 1)) == 0) return k & (S - 1);  /* two's complement: the floor modulo of a power of 2 */
    int64_t m = k % S;
    return m < 0 ? m + S : m;
}

void SUF(lod_combine)(int64_t H, int64_t W, int64_t PH, int64_t PW, int64_t C, int side, int64_t n,
                      const T_* restrict sample, const T_* restrict coords, const T_* restrict noise,
                      const T_* restrict tile, int64_t S, double f_d, const int32_t* restrict ids,
                      const T_* restrict prev_depth, const T_* restrict depth, const T_* restrict buf,
                      const SUF(Args)* ta, int64_t K, const int64_t* restrict index, const T_* restrict weight,
                      const uint8_t* restrict valid, int by_id,
                      const T_* restrict tab, const T_* restrict other, double grow_d, double far_d,
                      T_* restrict out, T_* restrict nbuf, int64_t r0, int64_t r1) {
    const int64_t HW = H * W, PHW = PH * PW, NT = n + 2;
    const T_ f = (T_)f_d, Sf = (T_)S, grow = (T_)grow_d, far = (T_)far_d, one = (T_)1;
    SUF(Args) la;
    if (ta) { la = *ta; K = la.K; }
    SUF(Chunk) c;
    for (int64_t bi = r0; bi < r1; ++bi) {  /* rows r0 .. r1-1 of the B*H rows */
        const int64_t b = bi / H, i = bi % H;
        const T_* tb = tab + b * NT;
        const T_* ob = other + b * NT;
        for (int64_t j0 = 0; j0 < W; j0 += CH) {
            const int m = (int)(W - j0 < CH ? W - j0 : CH);
            const int64_t p0 = i * W + j0;
            if (buf && ta) {
                SUF(chunk_taps)(&la, b, i, j0, m, &c);
            } else if (buf) {
                const uint8_t* v = valid + b * HW + p0;
                for (int t = 0; t < m; ++t) c.v[t] = v[t];
                if (index) {
                    for (int64_t k = 0; k < K; ++k) {
                        const int64_t* ix = index + (b * K + k) * HW + p0;
                        const T_* wt = weight + (b * K + k) * HW + p0;
                        for (int t = 0; t < m; ++t) { c.q[k][t] = (int32_t)ix[t]; c.w[k][t] = wt[t]; }
                    }
                } else {
                    for (int t = 0; t < m; ++t) { c.q[0][t] = (int32_t)(p0 + t); c.w[0][t] = one; }
                }
            }
            const int kk = (buf && (ta ? 1 : index != 0)) ? (int)K : 1;
            for (int t = 0; t < m; ++t) {
                const int64_t p = p0 + t;
                T_ v;
                if (noise) {
                    v = noise[b * HW + p];
                } else {
                    const T_* cp = coords + b * 3 * HW + p;
                    T_ z = cp[2 * HW];
                    T_ u = (cp[0] + z) * f, w = (cp[HW] + z) * f;
                    int64_t col = SUF(texel_mod)(u, S), row = SUF(texel_mod)(w, S);
                    /* row * S + col in T_ (exact: both below S), 0 where either is NaN (torch.nan_to_num) */
                    T_ flat = (T_)row * Sf + (T_)col;
                    v = tile[(row < 0) | (col < 0) ? 0 : (int64_t)flat];
                }
                int32_t id = ids[b * HW + p];
                int64_t ti = (id < -1 ? -1 : (id > n ? n : id)) + 1;
                int keep = side == 0 ? v >= tb[ti] : v < tb[ti];
                int take = 0;
                if (buf && c.v[t]) {
                    T_ best = c.w[0][t];
                    int64_t q = c.q[0][t];  /* the tap of largest weight */
                    for (int k = 1; k < kk; ++k) if (c.w[k][t] > best) { best = c.w[k][t]; q = c.q[k][t]; }
                    const T_* bq = buf + b * (C + 3) * PHW + q;
                    T_ ov = bq[C * PHW], oz = bq[(C + 1) * PHW];
                    int64_t oi = ti;
                    if (by_id) {
                        double r = nearbyint((double)bq[(C + 2) * PHW]);
                        oi = (r < -1 ? -1 : (r > (double)n ? n : (int64_t)r)) + 1;
                    }
                    int okeep = side == 0 ? ov < ob[oi] : ov >= ob[oi];
                    T_ here = prev_depth[b * HW + p];
                    if (side == 0) take = okeep & (!keep | (oz <= here * grow));
                    else take = okeep & !(keep & (!okeep | (here <= oz * grow)));
                }
                const T_* sp = sample + b * C * HW + p;
                T_* np = nbuf + b * (C + 3) * HW + p;
                if (!out) {  /* no history: the caller shows the sample itself */
                } else if (take) {
                    T_* op = out + b * C * HW + p;
                    for (int64_t ch = 0; ch < C; ++ch) {
                        const T_* h = buf + (b * (C + 3) + ch) * PHW;
                        T_ acc = h[c.q[0][t]] * c.w[0][t];
                        for (int k = 1; k < kk; ++k) acc = acc + h[c.q[k][t]] * c.w[k][t];
                        op[ch * HW] = acc;
                    }
                } else {
                    T_* op = out + b * C * HW + p;
                    for (int64_t ch = 0; ch < C; ++ch) op[ch * HW] = sp[ch * HW];
                }
                for (int64_t ch = 0; ch < C; ++ch) np[ch * HW] = sp[ch * HW];
                T_ d = depth[b * HW + p];
                np[C * HW] = v;
                np[(C + 1) * HW] = d > far ? far : d;
                np[(C + 2) * HW] = (T_)id;
            }
        }
    }
}

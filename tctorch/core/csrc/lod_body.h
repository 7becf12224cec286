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
    const T_ f = (T_)f_d, grow = (T_)grow_d, far = (T_)far_d, one = (T_)1;
    const T_ exact = (T_)16777216; /* 2^24: below it floor(x) converts to int32 exactly (the fast path) */
    const int pow2 = (S & (S - 1)) == 0;
    const int32_t mask = (int32_t)(S - 1), n32 = (int32_t)n;
    SUF(Args) la;
    if (ta) { la = *ta; K = la.K; }
    SUF(Chunk) c;
    T_ v[CH], fu[CH], fw[CH], bound[CH];
    int32_t col[CH], row[CH], ti[CH], keep[CH], take[CH], slow[CH], lane[CH];
    int nl = 0;
    for (int64_t bi = r0; bi < r1; ++bi) {  /* rows r0 .. r1-1 of the B*H rows */
        const int64_t b = bi / H, i = bi % H;
        const T_* tb = tab + b * NT;
        const T_* ob = other + b * NT;
        for (int64_t j0 = 0; j0 < W; j0 += CH) {
            const int m = (int)(W - j0 < CH ? W - j0 : CH);
            const int64_t p0 = i * W + j0, o0 = b * HW + p0;
            /* this frame's visibility values */
            if (noise) {
                for (int t = 0; t < m; ++t) v[t] = noise[o0 + t];
            } else {
                const T_* cx = coords + b * 3 * HW + p0;
                const T_* cy = cx + HW;
                const T_* cz = cy + HW;
                int any_slow = !pow2;
                for (int t = 0; t < m; ++t) {
                    T_ z = cz[t];
                    T_ u = FLOOR_((cx[t] + z) * f), w = FLOOR_((cy[t] + z) * f);
                    int sl = !((FABS_(u) < exact) & (FABS_(w) < exact));  /* NaN / inf / large: the exact path */
                    fu[t] = u; fw[t] = w; slow[t] = sl; any_slow |= sl;
                    int32_t ku = (int32_t)(sl ? 0 : u), kw = (int32_t)(sl ? 0 : w);
                    col[t] = ku & mask; row[t] = kw & mask;  /* two's complement: the floor modulo of 2^k */
                }
                if (any_slow) for (int t = 0; t < m; ++t) if (slow[t] | !pow2) {
                    int64_t cc = SUF(texel_mod)(fu[t], S), rr = SUF(texel_mod)(fw[t], S);
                    int bad = (cc < 0) | (rr < 0);  /* NaN: texel 0 (torch.nan_to_num of the flat index) */
                    col[t] = bad ? 0 : (int32_t)cc; row[t] = bad ? 0 : (int32_t)rr;
                }
                /* row * S + col, exact in T_ as in torch (both below S) */
                for (int t = 0; t < m; ++t) v[t] = tile[row[t] * (int32_t)S + col[t]];
            }
            /* the threshold test of this side */
            const int32_t* id = ids + o0;
            for (int t = 0; t < m; ++t) {
                int32_t x = id[t];
                ti[t] = (x < -1 ? -1 : (x > n32 ? n32 : x)) + 1;
            }
            for (int t = 0; t < m; ++t) bound[t] = tb[ti[t]];
            if (side == 0) for (int t = 0; t < m; ++t) keep[t] = v[t] >= bound[t];
            else for (int t = 0; t < m; ++t) keep[t] = v[t] < bound[t];
            int kk = 1;
            for (int t = 0; t < m; ++t) take[t] = 0;
            const T_ none = side == 0 ? -(T_)INFINITY : (T_)INFINITY;  /* the other side keeps nothing */
            int any = by_id;
            if (buf && !by_id) for (int t = 0; t < m; ++t) any |= ob[ti[t]] != none;
            nl = 0;
            if (buf && any) {  /* (a chunk without an object in transition has nothing to fetch) */
                if (ta) {
                    SUF(chunk_taps)(&la, b, i, j0, m, &c);
                    kk = (int)K;
                } else {
                    const uint8_t* vv = valid + o0;
                    for (int t = 0; t < m; ++t) c.v[t] = vv[t];
                    if (index) {
                        kk = (int)K;
                        for (int k = 0; k < kk; ++k) {
                            const int64_t* ix = index + (b * K + k) * HW + p0;
                            const T_* wt = weight + (b * K + k) * HW + p0;
                            for (int t = 0; t < m; ++t) { c.q[k][t] = (int32_t)ix[t]; c.w[k][t] = wt[t]; }
                        }
                    } else {
                        for (int t = 0; t < m; ++t) { c.q[0][t] = (int32_t)(p0 + t); c.w[0][t] = one; }
                    }
                }
                /* the lanes whose other fragment may show: a hit of the taps, of an object whose other
                   buffer keeps something (by_id: its id is known only after the read) */
                for (int t = 0; t < m; ++t) {
                    int cand = c.v[t] & (by_id | (ob[ti[t]] != none));
                    lane[nl] = t; nl += cand;
                }
                const T_* bb = buf + b * (C + 3) * PHW;
                const T_* hz = prev_depth + o0;
                for (int l = 0; l < nl; ++l) {
                    const int t = lane[l];
                    /* the tap of largest weight (the first of equal ones) holds the discrete data */
                    T_ best = c.w[0][t];
                    int32_t q = c.q[0][t];
                    for (int k = 1; k < kk; ++k) if (c.w[k][t] > best) { best = c.w[k][t]; q = c.q[k][t]; }
                    T_ vo = bb[C * PHW + q], zo = bb[(C + 1) * PHW + q];
                    int32_t o = ti[t];
                    if (by_id) {
                        double r = nearbyint((double)bb[(C + 2) * PHW + q]);
                        o = (int32_t)(r < -1 ? -1 : (r > (double)n ? n : (int64_t)r)) + 1;
                    }
                    T_ bo = ob[o];
                    if (side == 0) {
                        int ok = vo < bo;
                        take[t] = ok & (!keep[t] | (zo <= hz[t] * grow));
                    } else {
                        int ok = vo >= bo;
                        take[t] = ok & !(keep[t] & (!ok | (hz[t] <= zo * grow)));
                    }
                }
            }
            /* the output (NULL without history: the caller shows the sample) and the buffer of the next frame */
            for (int64_t ch = 0; ch < C; ++ch) {
                const T_* sp = sample + (b * C + ch) * HW + p0;
                T_* np = nbuf + (b * (C + 3) + ch) * HW + p0;
                for (int t = 0; t < m; ++t) np[t] = sp[t];
                if (!out) continue;
                T_* op = out + (b * C + ch) * HW + p0;
                for (int t = 0; t < m; ++t) op[t] = sp[t];
                const T_* h = buf + (b * (C + 3) + ch) * PHW;
                for (int l = 0; l < nl; ++l) {
                    const int t = lane[l];
                    if (!take[t]) continue;
                    T_ a = h[c.q[0][t]] * c.w[0][t];  /* in fetch's order */
                    for (int k = 1; k < kk; ++k) a = a + h[c.q[k][t]] * c.w[k][t];
                    op[t] = a;
                }
            }
            T_* nv = nbuf + (b * (C + 3) + C) * HW + p0;
            const T_* dz = depth + o0;
            for (int t = 0; t < m; ++t) {
                nv[t] = v[t];
                nv[HW + t] = dz[t] > far ? far : dz[t];  /* NaN stays NaN, as torch.clamp */
                nv[2 * HW + t] = (T_)id[t];
            }
        }
    }
}

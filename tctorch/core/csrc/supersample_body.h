/* The tent reconstruction of AmortizedSupersampler (tctorch/techniques/supersample.py, _reconstruct) in one
   pass over the pixels instead of ~40 tensor passes per (target, buffer, pixel) triple, and the output
   mean of its update; included by reproject.h once per float type (its macros). The torch code is the
   reference: this follows it operation by operation, in the same float type and order (no FMA
   contraction, the sums over the buffers in their order), so the results are the same bits.

   Per pixel p = (b, y, x) and target t (sub-pixel offset tgt_t), for each buffer k of the K buffers
   (index buf_k, offset off_k, displacement d = disp[b, buf_k, :, y, x]):
     z     = ((centre_p + tgt_t) + d) - off_k          (buffer k's pixel-centre grid, pixels)
     cell  = floor(z), u = (z - cell) - 0.5,  tent = (1 - |u_x| / 0.5) (1 - |u_y| / 0.5)
     e     = the entry (buf_k, clamp(cell_y, -1, H), clamp(cell_x, -1, W)) of the (B, 4, H + 2, W + 2)
             planes (the one-entry border holds UNWRITTEN: beyond the edge nothing is read)
     ok    = (code_e equals one of the D allowed codes of p, or free[b, buf_k, y, x] and code_e is
             written) and reach[b, buf_k, y, x]
     w_k   = tent * ok,  wsum = ((w_0 + w_1) + ...),  num_c = ((f_c(e_0) w_0 + f_c(e_1) w_1) + ...)
   out[c, b, t, y, x] = (num_c / max(wsum, min_w)) * (wsum >= min_w),  valid[b, t, y, x] = wsum >= min_w.
   A chunk where a buffer's displacements are all 0 (a still view) has one tent weight for that buffer; where it
   is 0 the buffer's terms (+-0) are not read, so such a chunk's zero results may differ in sign (not value). */

#ifndef SS_CHUNK
#define SS_CHUNK 512 /* pixels per chunk of a row: long runs of each plane's reads, the arrays in L1 / L2 */
#endif

/* dst[0 .. n-1] = src[..]: an output written once and read by a later pass, larger than the caches at the
   sizes where it matters, so (float32, AVX2 / AVX-512) an aligned run of whole vectors goes out with
   streaming stores (no read for ownership); else plain stores. The passes that use it end with a fence. */
static inline void SUF(ss_stream)(T_* restrict dst, const T_* restrict src, int n) {
#if FASTWIN_
    if (((uintptr_t)dst & 31) == 0 && (n & 7) == 0) {
        for (int t = 0; t < n; t += 8) _mm256_stream_ps(dst + t, _mm256_loadu_ps(src + t));
        return;
    }
#endif
    for (int t = 0; t < n; ++t) dst[t] = src[t];
}

static inline void SUF(ss_fence)(void) {
#if FASTWIN_
    _mm_sfence();
#endif
}

/* fields per pass over a chunk's entries (SUF(ss_chunk)'s switch has 1 to 4; measured on AVX2: 2, 3 and 8 slower) */
#define SS_GROUP 4

/* G fields (each a plane fstride after the last, f the first) of the K entries e[k] of each pixel, weighted
   by wk[k] and summed in buffer order, then divided by div and times hitf: res[g][i] (G <= SS_GROUP rows of
   SS_CHUNK). */
static inline __attribute__((always_inline)) void SUF(ss_fields)(
    const int K, const int G, int n, const T_* restrict f, int64_t fstride, int32_t (*restrict e)[SS_CHUNK],
    T_ (*restrict wk)[SS_CHUNK], const T_* restrict div, const T_* restrict hitf, T_* restrict res) {
    for (int i = 0; i < n; ++i) {
        const T_ q = div[i], h = hitf[i];
        for (int g = 0; g < G; ++g) {
            const T_* restrict fg = f + g * fstride;
            T_ num = fg[e[0][i]] * wk[0][i];
            for (int k = 1; k < K; ++k) num = num + fg[e[k][i]] * wk[k][i];
            res[g * SS_CHUNK + i] = (num / q) * h;
        }
    }
}

/* SUF(ss_fields) where each buffer's entries are a run: e[k][i] = run[k] + i (SUF(ss_chunk)'s still chunks);
   plain loads instead of gathers, the same sums, but for the buffers whose tent weight is 0 (zero[k]): their
   terms, f * 0 = +-0 for the finite entries, are not read, which changes no sum but the sign of a zero one */
static inline __attribute__((always_inline)) void SUF(ss_fields_run)(
    const int K, const int G, int n, const T_* restrict f, int64_t fstride, const int32_t* restrict run,
    const int* restrict zero, T_ (*restrict wk)[SS_CHUNK], const T_* restrict div, const T_* restrict hitf,
    T_* restrict res) {
    for (int g = 0; g < G; ++g) {
        const T_* restrict fg = f + g * fstride;
        T_* restrict rg = res + g * SS_CHUNK;
        int first = 1;
        for (int k = 0; k < K; ++k) {
            if (zero[k]) continue;
            const T_* restrict fk = fg + run[k];
            if (first)
                for (int i = 0; i < n; ++i) rg[i] = fk[i] * wk[k][i];
            else
                for (int i = 0; i < n; ++i) rg[i] = rg[i] + fk[i] * wk[k][i];
            first = 0;
        }
        if (first)
            for (int i = 0; i < n; ++i) rg[i] = 0;
        for (int i = 0; i < n; ++i) rg[i] = (rg[i] / div[i]) * hitf[i];
    }
}

/* One target over one chunk of n pixels (p0 the first, in batch element b) from the K buffers: the loops
   are short and simple so that they vectorize (K and one_code are constants where this is inlined). */
static inline __attribute__((always_inline)) void SUF(ss_chunk)(
    const int K, const int one_code, int n, int64_t b, int64_t p0, int64_t HW, int64_t D, int32_t pw, int32_t base0,
    int32_t planestep, T_ tx, T_ ty, T_ lox, T_ hix, T_ hiy, T_ min_w, T_ unwritten, int64_t NC, int64_t fstride,
    int64_t ostride, const T_* restrict fields, const T_* restrict codes, const T_* restrict centres,
    const T_* restrict disp, const uint8_t* restrict reach, const uint8_t* restrict free_,
    const T_* restrict allowed, const T_* restrict off, const int64_t* restrict buf,
    const uint8_t* restrict still, T_* restrict out,
    uint8_t* restrict valid, int32_t (*restrict e)[SS_CHUNK], T_ (*restrict wk)[SS_CHUNK], T_* restrict div,
    T_* restrict hitf, T_* restrict res) {
    const T_ half = (T_)0.5, one = (T_)1;
    T_ cd[SS_CHUNK];
    int32_t ok[SS_CHUNK];
    const T_ *restrict cxs = centres + p0, *restrict cys = centres + HW + p0;
    int32_t run[4];
    int zero[4] = {0, 0, 0, 0}; /* a run whose tent weight is 0: nothing of it is read */
    int runs = 1; /* every buffer's entries a run (SUF(ss_fields_run)) */
    for (int k = 0; k < K; ++k) {
        const int64_t bk = buf[k];
        const T_ ox = off[2 * k], oy = off[2 * k + 1];
        const T_ *restrict dx = disp + (b * 4 + bk) * 2 * HW + p0, *restrict dy = dx + HW;
        const uint8_t* restrict rk = reach + (b * 4 + bk) * HW + p0;
        const int32_t base = base0 + (int32_t)bk * planestep;
        int32_t* restrict ek = e[k];
        T_* restrict wkk = wk[k];
        /* a still chunk (every displacement 0, as on a still view): the centres are x + 0.5 along the row and
           the offsets multiples of 0.25, so z - cell and the cell's offset from the pixel are exact and the
           same at every pixel: the tent weight is one number and the entries a run, unless the run leaves
           the clamp's range (then the general loop) */
        int moved = 0; /* a moving chunk stops at its first displacement (a still one reads them all) */
        if (!(still && still[bk]))
            for (int i = 0; i < n && !moved; ++i) moved = (dx[i] != 0) | (dy[i] != 0);
        run[k] = -1;
        if (!moved) {
            const T_ zx = ((cxs[0] + tx) + dx[0]) - ox, zy = ((cys[0] + ty) + dy[0]) - oy;
            const T_ fx = FLOOR_(zx), fy = FLOOR_(zy);
            if (fx >= lox && fx + (T_)(n - 1) <= hix && fy >= lox && fy <= hiy) {
                const T_ w = (one - FABS_((zx - fx) - half) / half) * (one - FABS_((zy - fy) - half) / half);
                run[k] = base + (int32_t)fy * pw + (int32_t)fx;
                for (int i = 0; i < n; ++i) {
                    ek[i] = run[k] + i;
                    wkk[i] = w;
                }
                /* w * ok is +0 whatever the codes: the weight sum gets +0 (no change), the fields nothing */
                zero[k] = !(w != 0);
                if (zero[k]) continue;
            }
        }
        if (run[k] < 0) {
            runs = 0;
            for (int i = 0; i < n; ++i) {
                const T_ zx = ((cxs[i] + tx) + dx[i]) - ox;
                const T_ zy = ((cys[i] + ty) + dy[i]) - oy;
                T_ fx = FLOOR_(zx), fy = FLOOR_(zy);
                const T_ ux = one - FABS_((zx - fx) - half) / half;
                const T_ uy = one - FABS_((zy - fy) - half) / half;
                /* clamped to the border (NaN too: nothing is read there) */
                fx = !(fx >= lox) ? lox : fx;
                fx = fx > hix ? hix : fx;
                fy = !(fy >= lox) ? lox : fy;
                fy = fy > hiy ? hiy : fy;
                ek[i] = base + (int32_t)fy * pw + (int32_t)fx;
                wkk[i] = ux * uy;
            }
        }
        const uint8_t* restrict fk = free_ ? free_ + (b * 4 + bk) * HW + p0 : NULL;
        const T_* restrict a0 = allowed + b * D * HW + p0;
        /* the gather alone, then the tests in loops that vectorize */
        if (run[k] >= 0) {
            const T_* restrict c0 = codes + run[k];
            for (int i = 0; i < n; ++i) cd[i] = c0[i];
        } else
            for (int i = 0; i < n; ++i) cd[i] = codes[ek[i]];
        for (int i = 0; i < n; ++i) ok[i] = cd[i] == a0[i];
        if (!one_code)
            for (int64_t m = 1; m < D; ++m) {
                const T_* restrict am = a0 + m * HW;
                for (int i = 0; i < n; ++i) ok[i] |= cd[i] == am[i];
            }
        if (fk)
            for (int i = 0; i < n; ++i) ok[i] |= fk[i] & (cd[i] != unwritten);
        for (int i = 0; i < n; ++i) wkk[i] = wkk[i] * (T_)(ok[i] & rk[i]);
    }
    for (int i = 0; i < n; ++i) {
        T_ s = wk[0][i];
        for (int k = 1; k < K; ++k) s = s + wk[k][i];
        const int hit = s >= min_w;
        div[i] = hit ? s : (s == s ? min_w : s); /* clamp_min (NaN stays NaN) */
        hitf[i] = (T_)hit;
        valid[i] = (uint8_t)hit;
    }
    /* the fields in groups of up to SS_GROUP: each entry's index is loaded once per group */
    for (int64_t c0 = 0; c0 < NC; c0 += SS_GROUP) {
        const T_* restrict f = fields + c0 * fstride;
        if (runs)
            switch (NC - c0 < SS_GROUP ? (int)(NC - c0) : SS_GROUP) {
                case 4: SUF(ss_fields_run)(K, 4, n, f, fstride, run, zero, wk, div, hitf, res); break;
                case 3: SUF(ss_fields_run)(K, 3, n, f, fstride, run, zero, wk, div, hitf, res); break;
                case 2: SUF(ss_fields_run)(K, 2, n, f, fstride, run, zero, wk, div, hitf, res); break;
                default: SUF(ss_fields_run)(K, 1, n, f, fstride, run, zero, wk, div, hitf, res); break;
            }
        else
            switch (NC - c0 < SS_GROUP ? (int)(NC - c0) : SS_GROUP) {
                case 4: SUF(ss_fields)(K, 4, n, f, fstride, e, wk, div, hitf, res); break;
                case 3: SUF(ss_fields)(K, 3, n, f, fstride, e, wk, div, hitf, res); break;
                case 2: SUF(ss_fields)(K, 2, n, f, fstride, e, wk, div, hitf, res); break;
                default: SUF(ss_fields)(K, 1, n, f, fstride, e, wk, div, hitf, res); break;
            }
        for (int64_t g = 0; g < SS_GROUP && c0 + g < NC; ++g)
            SUF(ss_stream)(out + (c0 + g) * ostride, res + g * SS_CHUNK, n);
    }
}

/* The reconstruction of targets tgt (T, 2) from the K <= 4 buffers buf (K) (offsets off (K, 2)) over the
   rows [r0, r1) of the B H image rows: fields (NC fields, each a (B, 4, H + 2, W + 2) plane, fstride
   elements apart, fewer than 2^31 entries per plane) and codes (one such plane); centres (2, H, W) the
   pixel centres x + 0.5, y + 0.5 (SUF(ss_chunk)'s still chunks rely on it); disp (B, 4, 2, H, W); still (4)
   uint8 or NULL: still[j] promises that buffer j's displacements are all 0 (its chunks are not scanned for
   motion); reach, free_ (B, 4, H, W) uint8 (free_ NULL: none); allowed
   (B, D, H, W); out (NC, B, T, H, W); valid (B, T, H, W) uint8. A chunk of a row is done buffer by
   buffer (the id codes read in a loop of their own, tested in loops that vectorize), then the fields in
   groups of up to SS_GROUP (SUF(ss_fields)): a group's loop reads K neighbourhoods of entries of its few
   fields, each entry's index loaded once for the group (the loads, not the arithmetic, bound this pass). */
void SUF(ss_reconstruct)(int64_t B, int64_t H, int64_t W, int64_t T, int64_t K, int64_t NC, int64_t D,
                         const T_* restrict fields, int64_t fstride, const T_* restrict codes,
                         const T_* restrict centres, const T_* restrict disp, const uint8_t* restrict reach,
                         const uint8_t* restrict free_, const T_* restrict allowed, const T_* restrict tgt,
                         const T_* restrict off, const int64_t* restrict buf, const uint8_t* restrict still,
                         double min_w_d, double unwritten_d,
                         T_* restrict out, uint8_t* restrict valid, int64_t r0, int64_t r1) {
    const int64_t HW = H * W;
    const int32_t pw = (int32_t)(W + 2), planestep = (int32_t)((H + 2) * (W + 2));
    const int64_t ostride = B * T * HW; /* between the output's fields */
    const T_ min_w = (T_)min_w_d, unwritten = (T_)unwritten_d;
    const T_ lox = (T_)-1, hix = (T_)W, hiy = (T_)H;
    int32_t e[4][SS_CHUNK];
    T_ wk[4][SS_CHUNK], div[SS_CHUNK], hitf[SS_CHUNK], res[SS_GROUP * SS_CHUNK];
    for (int64_t r = r0; r < r1; ++r) {
        const int64_t b = r / H, y = r % H;
        const int32_t base0 = (int32_t)(b * 4) * planestep + pw + 1; /* + buffer * planestep + cell_y * pw + cell_x */
        for (int64_t x0 = 0; x0 < W; x0 += SS_CHUNK) {
            const int n = (int)(W - x0 < SS_CHUNK ? W - x0 : SS_CHUNK);
            const int64_t p0 = y * W + x0;
            for (int64_t t = 0; t < T; ++t) {
                const int64_t o = (b * T + t) * HW + p0;
#define SS_CHUNK_CALL(k_, one_)                                                                                 \
    SUF(ss_chunk)(k_, one_, n, b, p0, HW, D, pw, base0, planestep, tgt[2 * t], tgt[2 * t + 1], lox, hix, hiy,  \
                  min_w, unwritten, NC, fstride, ostride, fields, codes, centres, disp, reach, free_, allowed, \
                  off, buf, still, out + o, valid + o, e, wk, div, hitf, res)
#define SS_CHUNK_K(k_) (D == 1 ? SS_CHUNK_CALL(k_, 1) : SS_CHUNK_CALL(k_, 0))
                switch (K) {
                    case 4: SS_CHUNK_K(4); break;
                    case 3: SS_CHUNK_K(3); break;
                    case 2: SS_CHUNK_K(2); break;
                    default: SS_CHUNK_K(1); break;
                }
#undef SS_CHUNK_K
#undef SS_CHUNK_CALL
            }
        }
    }
    SUF(ss_fence)();
}

/* The chain's valid over a chunk of n pixels: va = tv and, with the taps' coordinates cx, cy (cx NULL: no
   test), the outside test lo <= (cx + jx, cy + jy) <= (limx, limy); copied to vo. */
static inline __attribute__((always_inline)) void SUF(ss_chain_valid)(
    int n, const uint8_t* restrict tv, const T_* restrict cx, const T_* restrict cy, T_ jx, T_ jy, T_ lo, T_ limx,
    T_ limy, uint8_t* restrict va, uint8_t* restrict vo) {
    if (cx)
        for (int i = 0; i < n; ++i) {
            const T_ qx = cx[i] + jx, qy = cy[i] + jy;
            va[i] = (uint8_t)(tv[i] & (qx >= lo) & (qx <= limx) & (qy >= lo) & (qy <= limy));
        }
    else
        for (int i = 0; i < n; ++i) va[i] = tv[i];
    for (int i = 0; i < n; ++i) vo[i] = va[i];
}

/* The end of the chain step at one buffer (plane bj = b 4 + j) over a chunk of n pixels (p0 the first): with
   the fetched gx, gy (displacement) and gr (reach) and as the torch code does,
     wsum  = tv ? gr : 0,  ok = (wsum >= chain_min) & va,
     disp' = ok ? (tv ? g : 0) / wsum + motion : 0,  reach' = ok,  intact = ok & hit. */
static inline __attribute__((always_inline)) void SUF(ss_chain_finish)(
    int n, int64_t bj, int64_t p0, int64_t HW, const uint8_t* restrict tv, const uint8_t* restrict va,
    const uint8_t* restrict hi, T_ chain_min, const T_* restrict gx, const T_* restrict gy, const T_* restrict gr,
    const T_* restrict mx, const T_* restrict my, T_* restrict disp_out, uint8_t* restrict reach_out,
    uint8_t* restrict intact) {
    const T_ zero = 0, one = 1;
    T_ ox[SS_CHUNK], oy[SS_CHUNK];
    uint8_t *restrict ro = reach_out + bj * HW + p0, *restrict it = intact + bj * HW + p0;
    for (int i = 0; i < n; ++i) {
        const T_ wsum = tv[i] ? gr[i] : zero;
        const int ok = (wsum >= chain_min) & va[i];
        const T_ d = ok ? wsum : one;
        const T_ fx = tv[i] ? gx[i] : zero, fy = tv[i] ? gy[i] : zero;
        ox[i] = ok ? fx / d + mx[i] : zero;
        oy[i] = ok ? fy / d + my[i] : zero;
        ro[i] = (uint8_t)ok;
        it[i] = (uint8_t)(ok & hi[i]);
    }
    SUF(ss_stream)(disp_out + bj * 2 * HW + p0, ox, n);
    SUF(ss_stream)(disp_out + bj * 2 * HW + HW + p0, oy, n);
}

/* The chain's fetch and normalisation over one chunk of n pixels (p0 the first, in batch element b): the
   taps of each pixel q[k] (int32 into an (H, W) plane), ws[k] (k < K), their tvalid tv and the valid va
   (tvalid and the outside test); every buffer j's displacement and reachability read through the taps
   (tctorch.core.reproject.fetch of the packed (disp * reach, reach) planes, the sums over the taps in their
   order), then SUF(ss_chain_finish). */
static inline __attribute__((always_inline)) void SUF(ss_chain_fetch)(
    int n, int K, int64_t b, int64_t p0, int64_t HW, const int32_t* const q[4], const T_* const ws[4],
    const uint8_t* restrict tv, const uint8_t* restrict va, const uint8_t* restrict hi, T_ chain_min,
    const T_* restrict disp, const uint8_t* restrict reach, const T_* restrict motion, T_* restrict disp_out,
    uint8_t* restrict reach_out, uint8_t* restrict intact, T_* restrict gx, T_* restrict gy, T_* restrict gr) {
    const T_ *restrict mx = motion + b * 2 * HW + p0, *restrict my = mx + HW;
    for (int64_t j = 0; j < 4; ++j) {
        const T_ *restrict dx = disp + (b * 4 + j) * 2 * HW, *restrict dy = dx + HW;
        const uint8_t* restrict rj = reach + (b * 4 + j) * HW;
        for (int k = 0; k < K; ++k) {
            const T_* restrict wt = ws[k];
            const int32_t* restrict qk = q[k];
            for (int i = 0; i < n; ++i) {
                const T_ rr = (T_)rj[qk[i]], w = wt[i];
                const T_ vx = (dx[qk[i]] * rr) * w, vy = (dy[qk[i]] * rr) * w, vr = rr * w;
                gx[i] = k == 0 ? vx : gx[i] + vx;
                gy[i] = k == 0 ? vy : gy[i] + vy;
                gr[i] = k == 0 ? vr : gr[i] + vr;
            }
        }
        SUF(ss_chain_finish)(n, b * 4 + j, p0, HW, tv, va, hi, chain_min, gx, gy, gr, mx, my, disp_out, reach_out,
                             intact);
    }
}

/* The chain step of AmortizedSupersampler._chain after the taps. The taps of each pixel: set a (index
   (B, K, H, W) int64 into a (H, W) plane, weight (B, K, H, W), tvalid (B, H, W) uint8) where hit, else
   set b (index_b, weight_b, tvalid_b; NULL: set a everywhere), as _select_taps picks them; valid = their
   tvalid and, with coords (B, 2, H, W) the taps' coordinates of set a (NULL: no test), the outside test
   lo <= coords + (jx, jy) <= (limx, limy) in both components. Then SUF(ss_chain_fetch): disp (B, 4, 2, H, W)
   and reach (B, 4, H, W) uint8 the previous state, motion (B, 2, H, W), hit (B, H, W) uint8; writes
   disp_out, reach_out, intact (not the inputs) and valid_out (B, H, W) uint8, rows [r0, r1) of the B H rows. */
void SUF(ss_chain)(int64_t B, int64_t H, int64_t W, int64_t K, const int64_t* restrict index,
                   const T_* restrict weight, const uint8_t* restrict tvalid, const int64_t* restrict index_b,
                   const T_* restrict weight_b, const uint8_t* restrict tvalid_b, const T_* restrict coords,
                   double jx_d, double jy_d, double limx_d, double limy_d, double edge_d,
                   const T_* restrict disp, const uint8_t* restrict reach, const T_* restrict motion,
                   const uint8_t* restrict hit, double chain_min_d, T_* restrict disp_out,
                   uint8_t* restrict reach_out, uint8_t* restrict intact, uint8_t* restrict valid_out, int64_t r0,
                   int64_t r1) {
    const int64_t HW = H * W;
    const T_ chain_min = (T_)chain_min_d;
    const T_ jx = (T_)jx_d, jy = (T_)jy_d, lo = -(T_)edge_d, limx = (T_)limx_d + (T_)edge_d,
             limy = (T_)limy_d + (T_)edge_d;
    (void)B;
    int32_t q[4][SS_CHUNK];
    T_ ws[4][SS_CHUNK], gx[SS_CHUNK], gy[SS_CHUNK], gr[SS_CHUNK];
    uint8_t tv[SS_CHUNK], va[SS_CHUNK];
    const int32_t* const qp[4] = {q[0], q[1], q[2], q[3]};
    const T_* const wp[4] = {ws[0], ws[1], ws[2], ws[3]};
    for (int64_t r = r0; r < r1; ++r) {
        const int64_t b = r / H, y = r % H;
        for (int64_t x0 = 0; x0 < W; x0 += SS_CHUNK) {
            const int n = (int)(W - x0 < SS_CHUNK ? W - x0 : SS_CHUNK);
            const int64_t p0 = y * W + x0;
            const uint8_t* restrict hi = hit + b * HW + p0;
            for (int k = 0; k < K; ++k) {
                const int64_t* restrict ix = index + (b * K + k) * HW + p0;
                const T_* restrict wt = weight + (b * K + k) * HW + p0;
                if (index_b) {
                    const int64_t* restrict jb = index_b + (b * K + k) * HW + p0;
                    const T_* restrict wb = weight_b + (b * K + k) * HW + p0;
                    for (int i = 0; i < n; ++i) {
                        q[k][i] = (int32_t)(hi[i] ? ix[i] : jb[i]);
                        ws[k][i] = hi[i] ? wt[i] : wb[i];
                    }
                } else
                    for (int i = 0; i < n; ++i) {
                        q[k][i] = (int32_t)ix[i];
                        ws[k][i] = wt[i];
                    }
            }
            const uint8_t *restrict ta = tvalid + b * HW + p0, *restrict tb = tvalid_b ? tvalid_b + b * HW + p0 : ta;
            for (int i = 0; i < n; ++i) tv[i] = hi[i] ? ta[i] : tb[i];
            const T_* restrict cx = coords ? coords + b * 2 * HW + p0 : NULL;
            SUF(ss_chain_valid)(n, tv, cx, cx ? cx + HW : NULL, jx, jy, lo, limx, limy, va, valid_out + b * HW + p0);
            SUF(ss_chain_fetch)(n, (int)K, b, p0, HW, qp, wp, tv, va, hi, chain_min, disp, reach, motion, disp_out,
                                reach_out, intact, gx, gy, gr);
        }
    }
    SUF(ss_fence)();
}

/* out[t] = (T_)p[q[t]] for a uint8 plane p, through the windows of SUF(win_prepare) (reproject_body.h): a
   group of taps within a window is read with two 8-byte loads widened and permuted (AVX2), else byte by
   byte; the same values either way */
static inline void SUF(ss_take_u8)(const uint8_t* restrict p, const int32_t* restrict q, const SUF(Win)* restrict w,
                                   int n, T_* restrict out) {
    int t = 0;
#if FASTWIN_ == 8
    for (; t + WG <= n; t += WG) {
        const int g = t / WG;
        if (w->fit[g]) {
            const uint8_t* pb = p + w->base[g];
            const __m256i rel = _mm256_sub_epi32(_mm256_loadu_si256((const __m256i*)(q + t)),
                                                 _mm256_set1_epi32(w->base[g]));
            const __m256i lo = _mm256_cvtepu8_epi32(_mm_loadl_epi64((const __m128i*)pb));
            const __m256i hi = _mm256_cvtepu8_epi32(_mm_loadl_epi64((const __m128i*)(pb + 8)));
            const __m256 vl = _mm256_cvtepi32_ps(_mm256_permutevar8x32_epi32(lo, rel));
            const __m256 vh = _mm256_cvtepi32_ps(_mm256_permutevar8x32_epi32(hi, rel));
            _mm256_storeu_ps(out + t, _mm256_blendv_ps(vl, vh, _mm256_castsi256_ps(
                                                           _mm256_cmpgt_epi32(rel, _mm256_set1_epi32(7)))));
        } else
            for (int u = t; u < t + WG; ++u) out[u] = (T_)p[q[u]];
    }
#else
    (void)w;
#endif
    for (; t < n; ++t) out[t] = (T_)p[q[t]];
}

/* SUF(ss_chain_fetch) over a chunk of CH (or fewer) pixels of the taps of SUF(chunk_taps) (each index into
   an (H, W) plane), the planes read through windows (SUF(take)): the same sums in the same order. */
static inline __attribute__((always_inline)) void SUF(ss_chain_fetch_win)(
    int n, int K, int64_t b, int64_t p0, int64_t HW, const SUF(Chunk)* restrict c, const uint8_t* restrict tv,
    const uint8_t* restrict va, const uint8_t* restrict hi, T_ chain_min, const T_* restrict disp,
    const uint8_t* restrict reach, const T_* restrict motion, T_* restrict disp_out, uint8_t* restrict reach_out,
    uint8_t* restrict intact) {
    const T_ *restrict mx = motion + b * 2 * HW + p0, *restrict my = mx + HW;
    SUF(Win) win[4];
    for (int k = 0; k < K; ++k) SUF(win_prepare)(c->q[k], n, HW, &win[k]);
    T_ gx[CH], gy[CH], gr[CH], tx[CH], ty[CH], tr[CH];
    for (int64_t j = 0; j < 4; ++j) {
        const T_ *restrict dx = disp + (b * 4 + j) * 2 * HW, *restrict dy = dx + HW;
        const uint8_t* restrict rj = reach + (b * 4 + j) * HW;
        for (int k = 0; k < K; ++k) {
            const T_* restrict wt = c->w[k];
            SUF(take)(dx, c->q[k], &win[k], n, tx);
            SUF(take)(dy, c->q[k], &win[k], n, ty);
            SUF(ss_take_u8)(rj, c->q[k], &win[k], n, tr);
            if (k == 0)
                for (int i = 0; i < n; ++i) {
                    const T_ rr = tr[i], w = wt[i];
                    gx[i] = (tx[i] * rr) * w;
                    gy[i] = (ty[i] * rr) * w;
                    gr[i] = rr * w;
                }
            else
                for (int i = 0; i < n; ++i) {
                    const T_ rr = tr[i], w = wt[i];
                    gx[i] = gx[i] + (tx[i] * rr) * w;
                    gy[i] = gy[i] + (ty[i] * rr) * w;
                    gr[i] = gr[i] + rr * w;
                }
        }
        SUF(ss_chain_finish)(n, b * 4 + j, p0, HW, tv, va, hi, chain_min, gx, gy, gr, mx, my, disp_out, reach_out,
                             intact);
    }
}

/* The whole chain step of AmortizedSupersampler._chain, its taps included: per chunk of CH pixels of a row
   the taps are computed here (SUF(chunk_taps) of reproject_body.h, the kernel of
   tctorch.core.reproject.reprojection_taps: the same taps, bit for bit) and used at once, so that no index
   or weight plane is written or read back. ta: the taps' arguments of the hit pixels; tb: the background
   pixels' (NULL: ta's everywhere; both non-identity, the same K, the same motion, so the same coordinates).
   A chunk computes only the sets its pixels use. Then as SUF(ss_chain): the outside test (outside != 0) of
   the coordinates, and SUF(ss_chain_fetch); the same arguments after those of the taps, rows [r0, r1). */
void SUF(ss_chain_taps)(const SUF(Args)* ta_in, const SUF(Args)* tb_in, int32_t outside, double jx_d, double jy_d,
                        double limx_d, double limy_d, double edge_d, const T_* restrict disp,
                        const uint8_t* restrict reach, const T_* restrict motion, const uint8_t* restrict hit,
                        double chain_min_d, T_* restrict disp_out, uint8_t* restrict reach_out,
                        uint8_t* restrict intact, uint8_t* restrict valid_out, int64_t r0, int64_t r1) {
    const SUF(Args) la = *ta_in, lb = tb_in ? *tb_in : *ta_in;
    const SUF(Args)* a = &la;
    const SUF(Args)* bg = tb_in ? &lb : NULL;
    const int64_t H = a->H, W = a->W, HW = H * W;
    const int K = (int)a->K;
    const T_ chain_min = (T_)chain_min_d;
    const T_ jx = (T_)jx_d, jy = (T_)jy_d, lo = -(T_)edge_d, limx = (T_)limx_d + (T_)edge_d,
             limy = (T_)limy_d + (T_)edge_d;
    SUF(Chunk) ca, cb;
    uint8_t tv[CH], va[CH];
    for (int64_t r = r0; r < r1; ++r) {
        const int64_t b = r / H, i = r % H;
        for (int64_t j0 = 0; j0 < W; j0 += CH) {
            const int n = (int)(W - j0 < CH ? W - j0 : CH);
            const int64_t p0 = i * W + j0;
            const uint8_t* restrict hi = hit + b * HW + p0;
            int hits = 0;
            for (int t = 0; t < n; ++t) hits += hi[t] != 0;
            /* the set of the hit pixels, and the background pixels' where some pixel is background */
            SUF(Chunk)* c = &ca;
            if (!bg || hits > 0) SUF(chunk_taps)(a, b, i, j0, n, &ca);
            if (bg && hits < n) {
                SUF(chunk_taps)(bg, b, i, j0, n, &cb);
                if (hits == 0) c = &cb;
                else {
                    for (int k = 0; k < K; ++k)
                        for (int t = 0; t < n; ++t) {
                            ca.q[k][t] = hi[t] ? ca.q[k][t] : cb.q[k][t];
                            ca.w[k][t] = hi[t] ? ca.w[k][t] : cb.w[k][t];
                        }
                    for (int t = 0; t < n; ++t) ca.v[t] = hi[t] ? ca.v[t] : cb.v[t];
                }
            }
            for (int t = 0; t < n; ++t) tv[t] = (uint8_t)(c->v[t] != 0);
            SUF(ss_chain_valid)(n, tv, outside ? c->qx : NULL, c->qy, jx, jy, lo, limx, limy, va,
                                valid_out + b * HW + p0);
            SUF(ss_chain_fetch_win)(n, K, b, p0, HW, c, tv, va, hi, chain_min, disp, reach, motion, disp_out,
                                    reach_out, intact);
        }
    }
    SUF(ss_fence)();
}

/* AmortizedSupersampler._repair: an entry (b, j, y, x) whose chain broke (ok 0) in a buffer with some
   intact chain (lenders[b 4 + j]) takes the displacement of its first 3x3 neighbour (4-neighbours first,
   the order of the torch code) inside the image with an intact chain (ok, before any repair), the same id
   code and a motion within tol in both components (|m_q - m_p| <= tol, false where not finite); fixed = 1
   there (the caller ORs it into ok). disp (B, 4, 2, H, W) is repaired in place (only broken entries are
   written, only intact ones read); ok, fixed (B, 4, H, W) uint8; ids (B, H, W); motion (B, 2, H, W);
   rows [r0, r1) of the B H rows. */
void SUF(ss_repair)(int64_t B, int64_t H, int64_t W, const uint8_t* restrict lenders, const T_* restrict ids,
                    const T_* restrict motion, const uint8_t* restrict ok, double tol_d, T_* restrict disp,
                    uint8_t* restrict fixed, int64_t r0, int64_t r1) {
    static const int DY[8] = {-1, 0, 0, 1, -1, -1, 1, 1}, DX[8] = {0, -1, 1, 0, -1, 1, -1, 1};
    const int64_t HW = H * W;
    const T_ tol = (T_)tol_d;
    (void)B;
    for (int64_t r = r0; r < r1; ++r) {
        const int64_t b = r / H, y = r % H;
        const T_ *restrict id = ids + b * HW, *restrict mx = motion + b * 2 * HW, *restrict my = mx + HW;
        for (int64_t j = 0; j < 4; ++j) {
            const uint8_t* restrict okj = ok + (b * 4 + j) * HW;
            uint8_t* restrict fx = fixed + (b * 4 + j) * HW + y * W;
            T_ *restrict dx = disp + (b * 4 + j) * 2 * HW, *restrict dy = dx + HW;
            if (!lenders[b * 4 + j]) {
                for (int64_t x = 0; x < W; ++x) fx[x] = 0;
                continue;
            }
            for (int64_t x = 0; x < W; ++x) {
                const int64_t p = y * W + x;
                fx[x] = 0;
                if (okj[p]) continue;
                for (int m = 0; m < 8; ++m) {
                    const int64_t ny = y + DY[m], nx = x + DX[m];
                    if (ny < 0 || ny >= H || nx < 0 || nx >= W) continue;
                    const int64_t q = ny * W + nx;
                    if (!okj[q] || !(id[q] == id[p])) continue;
                    if (!(FABS_(mx[q] - mx[p]) <= tol) || !(FABS_(my[q] - my[p]) <= tol)) continue;
                    dx[p] = dx[q];
                    dy[p] = dy[q];
                    fx[x] = 1;
                    break;
                }
            }
        }
    }
}

/* ---- the update of the current buffer (AmortizedSupersampler._update_compiled): the signal bound
   (_signal_alpha, tctorch.core.accumulate.signal_residual) and tctorch.core.accumulate.accumulate in two
   passes, following the torch code operation by operation as above. The reductions of the torch code are
   fixed-order here and there: the channel means are sums in channel order then one division by C, the
   box is avg_pool2d's row-major sum over the window's pixels inside the image divided by (2R + 1)^2;
   torch.lerp is its own formula (a fused multiply-add: FMA_, not a contraction), torch.maximum / clamp
   propagate NaN. */

#ifndef SS_MAXNAN
#define SS_MAXNAN(a, b) ((((a) != (a)) | ((b) != (b))) ? (a) + (b) : ((a) > (b) ? (a) : (b)))
#define SS_MINNAN(a, b) ((((a) != (a)) | ((b) != (b))) ? (a) + (b) : ((a) < (b) ? (a) : (b)))
#endif

/* The residual of the signal bound at rows [r0, r1) of the B H rows: res[b, y, x] = valid ? ((s_0 - h_0)
   + (s_1 - h_1) + ...) / C : 0, with sample (B, C, H, W), the history mean the first C fields of hist
   (each (B, H, W), fstride elements apart), valid (B, H, W) uint8; res (B, H, W). fresh (B, H, W) uint8
   (NULL: every pixel): a valid pixel that is not fresh is kept (its sample is taken to be the history mean,
   so every term is +0): res = +0 there, the bits of the torch path's sum of (h_c - h_c). */
void SUF(ss_residual)(int64_t B, int64_t C, int64_t H, int64_t W, const T_* restrict sample,
                      const T_* restrict hist, int64_t fstride, const uint8_t* restrict valid,
                      const uint8_t* restrict fresh, T_* restrict res, int64_t r0, int64_t r1) {
    const int64_t HW = H * W;
    const T_ nc = (T_)C, zero = 0;
    (void)B;
    for (int64_t r = r0; r < r1; ++r) {
        const int64_t b = r / H, p0 = (r % H) * W;
        const T_* restrict s0 = sample + b * C * HW + p0;
        const T_* restrict h0 = hist + b * HW + p0;
        const uint8_t* restrict v = valid + b * HW + p0;
        T_* restrict o = res + b * HW + p0;
        for (int64_t x = 0; x < W; ++x) {
            const T_ s = s0[x];
            o[x] = s - (v[x] ? h0[x] : s);
        }
        for (int64_t c = 1; c < C; ++c) {
            const T_ *restrict sc = s0 + c * HW, *restrict hc = h0 + c * fstride;
            for (int64_t x = 0; x < W; ++x) {
                const T_ s = sc[x];
                o[x] = o[x] + (s - (v[x] ? hc[x] : s));
            }
        }
        if (fresh) {
            const uint8_t* restrict f = fresh + b * HW + p0;
            for (int64_t x = 0; x < W; ++x) o[x] = v[x] & f[x] ? o[x] / nc : zero;
        } else
            for (int64_t x = 0; x < W; ++x) o[x] = v[x] ? o[x] / nc : zero;
    }
}

/* The update of buffer k at rows [r0, r1): per pixel, with hist the reconstruction (fields: C means, C
   second moments, the length, each (B, H, W), fstride apart) and valid its hits,
     signal (signal != 0):  eps = valid ? |box(res) / box(valid)| : 0 (0 where no valid pixel in the window;
                            radius 0: |res|), 0 where the length < min_samples;
                            tol = sdev ? (valid ? sdev : 0) sigma + tau : tau, with sdev (B, H, W) the channel
                            mean of the entries' standard deviations sqrt(max(m2_c - h_c h_c, 0)), computed
                            by the caller with torch (float64: torch.sqrt is not always the correctly rounded
                            root) or, with spread != 0 (sdev NULL), here from hist with sh_root (float32: the
                            correctly rounded root, as the torch path's kernels.rounded_sqrt);
                            a_min = max(clamp(1 - tol / max(eps, tol), 0, 1), alpha)   (else a_min = alpha)
     restart (restart != 0, with signal): where a_min > alpha, length = min(length, (1 / a_min - 1) keep) first
     length  n = min((valid ? length : 0) + 1, max_length);  a = max(1 / max(n, 1), a_min)
     blur (blur != 0):      v = frac(disp_k / 0.5) (0 where not finite), w = (v_x (1 - v_x) + v_y (1 - v_y)) / 2,
                            a = max(a, w / (w + tau_b))
     a = valid ? a : 1;  mean_c = lerp(valid ? h_c : s_c, s_c, a),  m2_c = lerp(valid ? m2_c : s_c^2, s_c^2, a)
   written into buffer k's entries of planes (2C + 2 fields, each (B, 4, H + 2, W + 2), the last the id
   code, which gets ids (B, H, W)). disp (B, 4, 2, H, W); res (B, H, W) from ss_residual over all rows.
   fresh (B, H, W) uint8 (NULL: every pixel): a valid pixel that is not fresh is kept: its entry gets the
   reconstruction's means, second moments and length as they are (alpha 0), its id code as any other.
   A chunk of a row is done step by step over arrays, so that each step's loop vectorizes. The box sum
   adds the window's pixels inside the image in row-major order from 0, as avg_pool2d does; its loop
   per window offset runs over the chunk's pixels whose neighbour there is inside the image (a sum
   that starts at +0 never becomes -0, so skipping a term and adding +0 are the same). */
void SUF(ss_update)(int64_t B, int64_t C, int64_t H, int64_t W, int64_t R, const T_* restrict sample,
                    const T_* restrict hist, int64_t fstride, const uint8_t* restrict valid,
                    const uint8_t* restrict fresh, const T_* restrict res, const T_* restrict sdev,
                    const T_* restrict ids, const T_* restrict disp, int64_t k,
                    int32_t signal, double tau_d, double sigma_d, double min_samples_d, double alpha_d,
                    double max_length_d, int32_t blur, double tau_b_d, int32_t restart, double keep_d,
                    int32_t spread, T_* restrict planes,
                    int64_t r0, int64_t r1) {
    const int64_t HW = H * W, PW = W + 2, PHW = (H + 2) * (W + 2);
    const int64_t pstride = B * 4 * PHW; /* between the planes' fields */
    const T_ tau = (T_)tau_d, sigma = (T_)sigma_d, min_samples = (T_)min_samples_d, alpha = (T_)alpha_d;
    const T_ max_length = (T_)max_length_d, tau_b = (T_)tau_b_d, zero = 0, one = 1, half = (T_)0.5, two = 2;
    const T_ keep = (T_)keep_d;
    const T_ box_n = (T_)((2 * R + 1) * (2 * R + 1));
    T_ num[SS_CHUNK], cnt[SS_CHUNK], sd[SS_CHUNK], am[SS_CHUNK], aa[SS_CHUNK], co[SS_CHUNK];
    uint8_t sm[SS_CHUNK];
    for (int64_t r = r0; r < r1; ++r) {
        const int64_t b = r / H, y = r % H;
        const int64_t y0 = y - R < 0 ? 0 : y - R, y1 = y + R >= H ? H - 1 : y + R;
        for (int64_t x0 = 0; x0 < W; x0 += SS_CHUNK) {
            const int n = (int)(W - x0 < SS_CHUNK ? W - x0 : SS_CHUNK);
            const int64_t p0 = y * W + x0;
            const T_* restrict s0 = sample + b * C * HW + p0;
            const T_* restrict h0 = hist + b * HW + p0;
            const T_* restrict len = h0 + 2 * C * fstride;
            const uint8_t* restrict v = valid + b * HW + p0;
            if (signal) {
                if (R == 0) {
                    const T_* restrict rr = res + b * HW + p0;
                    for (int i = 0; i < n; ++i) num[i] = v[i] ? FABS_(rr[i]) : zero;
                } else {
                    for (int i = 0; i < n; ++i) num[i] = cnt[i] = zero;
                    for (int64_t yy = y0; yy <= y1; ++yy) {
                        const T_* restrict rr = res + b * HW + yy * W;
                        const uint8_t* restrict vv = valid + b * HW + yy * W;
                        for (int64_t dx = -R; dx <= R; ++dx) {
                            const int64_t xs = x0 > -dx ? x0 : -dx, xe = x0 + n < W - dx ? x0 + n : W - dx;
                            for (int64_t x = xs; x < xe; ++x) {
                                num[x - x0] = num[x - x0] + rr[x + dx];
                                cnt[x - x0] = cnt[x - x0] + (T_)vv[x + dx];
                            }
                        }
                    }
                    for (int i = 0; i < n; ++i) {
                        const T_ nb = num[i] / box_n, db = cnt[i] / box_n;
                        const T_ box = db > zero ? nb / db : zero;
                        num[i] = v[i] ? FABS_(box) : zero; /* eps */
                    }
                }
                if (sdev) {
                    const T_* restrict q = sdev + b * HW + p0;
                    for (int i = 0; i < n; ++i) sd[i] = (v[i] ? q[i] : zero) * sigma + tau; /* tol */
                } else if (spread) {
                    /* the channel mean (a sum in channel order, then / C) of sqrt(max(m2_c - h_c h_c, 0)):
                       clamp_min keeps a NaN, as torch's */
                    for (int64_t c = 0; c < C; ++c) {
                        const T_ *restrict hc = h0 + c * fstride, *restrict qc = h0 + (C + c) * fstride;
                        for (int i = 0; i < n; ++i) {
                            T_ var = qc[i] - hc[i] * hc[i];
                            var = var < zero ? zero : var;
                            const T_ r = SUF(sh_root)(var);
                            sd[i] = c ? sd[i] + r : r;
                        }
                    }
                    const T_ cn = (T_)C;
                    for (int i = 0; i < n; ++i) sd[i] = (v[i] ? sd[i] / cn : zero) * sigma + tau; /* tol */
                } else
                    for (int i = 0; i < n; ++i) sd[i] = tau;
                for (int i = 0; i < n; ++i) {
                    const T_ eps = len[i] >= min_samples ? num[i] : zero, tol = sd[i];
                    T_ a = one - tol / SS_MAXNAN(eps, tol);
                    a = SS_MINNAN(SS_MAXNAN(a, zero), one);
                    am[i] = SS_MAXNAN(a, alpha);
                }
            } else
                for (int i = 0; i < n; ++i) am[i] = alpha;
            T_* restrict e0 = planes + (b * 4 + k) * PHW + (y + 1) * PW + 1 + x0;
            T_* restrict eln = e0 + 2 * C * pstride;
            const uint8_t* restrict fr = fresh ? fresh + b * HW + p0 : NULL;
            uint8_t kp[SS_CHUNK]; /* kept: valid and not fresh */
            if (fr)
                for (int i = 0; i < n; ++i) kp[i] = v[i] & !fr[i];
            else
                for (int i = 0; i < n; ++i) kp[i] = 0;
            for (int i = 0; i < n; ++i) {
                /* restart (with the signal bound): a raised minimum alpha caps the previous length at
                   (1 / a - 1) keep */
                const T_ lp = restart && am[i] > alpha ? SS_MINNAN(len[i], (one / am[i] - one) * keep) : len[i];
                T_ hn = (v[i] ? lp : zero) + one;
                hn = SS_MINNAN(hn, max_length);
                eln[i] = kp[i] ? len[i] : hn;
                aa[i] = SS_MAXNAN(one / SS_MAXNAN(hn, one), am[i]);
            }
            if (blur) {
                const T_ *restrict dxr = disp + (b * 4 + k) * 2 * HW + p0, *restrict dyr = dxr + HW;
                for (int i = 0; i < n; ++i) {
                    const T_ mx = dxr[i] / half, my = dyr[i] / half;
                    T_ fx = mx - FLOOR_(mx), fy = my - FLOOR_(my);
                    fx = fx - fx == zero ? fx : zero; /* 0 where not finite */
                    fy = fy - fy == zero ? fy : zero;
                    const T_ wb = (fx * (one - fx) + fy * (one - fy)) / two;
                    const T_ bb = wb / (wb + tau_b);
                    aa[i] = SS_MAXNAN(aa[i], bb);
                }
            }
            for (int i = 0; i < n; ++i) {
                const T_ a = v[i] ? aa[i] : one;
                sm[i] = FABS_(a) < half;
                co[i] = sm[i] ? a : a - one;
            }
            for (int64_t c = 0; c < C; ++c) {
                const T_ *restrict sc = s0 + c * HW, *restrict hc = h0 + c * fstride, *restrict qc = h0 + (C + c) * fstride;
                T_ *restrict ec = e0 + c * pstride, *restrict eq = e0 + (C + c) * pstride;
                for (int i = 0; i < n; ++i) {
                    const T_ s = sc[i], s2 = s * s;
                    const T_ hm = v[i] ? hc[i] : s, hm2 = v[i] ? qc[i] : s2;
                    const T_ nm = FMA_(co[i], s - hm, sm[i] ? hm : s), nq = FMA_(co[i], s2 - hm2, sm[i] ? hm2 : s2);
                    ec[i] = kp[i] ? hc[i] : nm;
                    eq[i] = kp[i] ? qc[i] : nq;
                }
            }
            const T_* restrict idr = ids + b * HW + p0;
            T_* restrict eid = e0 + (2 * C + 1) * pstride;
            for (int i = 0; i < n; ++i) eid[i] = idr[i];
        }
    }
}

/* AmortizedSupersampler._allowed_codes at rows [r0, r1): per pixel p, own = its id code where its motion
   is finite, else no_id; the others = the distinct codes (not no_id) of its 3x3 neighbours inside the
   image with a code other than p's and a motion within tol of p's in both components (|m_q - m_p| <= tol,
   false where not finite), count[p] = how many (uint8). D = 0: out (B, 1, H, W) gets own; D > 0: out
   (B, 1 + D, H, W) gets own, the others in descending order, then no_id, and count must hold a D = 0
   call's counts of the same ids and motion (the pixels with none are not scanned again). ids (B, H, W),
   motion (B, 2, H, W). */
#ifndef SS_ALLOWED_CH
#define SS_ALLOWED_CH 64 /* pixels per chunk of ss_allowed's rows */
#endif
void SUF(ss_allowed)(int64_t B, int64_t H, int64_t W, const T_* restrict ids, const T_* restrict motion,
                     double tol_d, double no_id_d, int64_t D, T_* restrict out, uint8_t* restrict count, int64_t r0,
                     int64_t r1) {
    const int64_t HW = H * W;
    const T_ tol = (T_)tol_d, no_id = (T_)no_id_d;
    (void)B;
    for (int64_t r = r0; r < r1; ++r) {
        const int64_t b = r / H, y = r % H;
        const T_ *restrict id = ids + b * HW, *restrict mx = motion + b * 2 * HW, *restrict my = mx + HW;
        uint8_t* restrict cr = count + b * HW + y * W;
        T_* restrict o = out + b * (1 + D) * HW + y * W;
        for (int64_t x0 = 0; x0 < W; x0 += SS_ALLOWED_CH) {
            const int n = (int)(W - x0 < SS_ALLOWED_CH ? W - x0 : SS_ALLOWED_CH);
            /* walk: a neighbour's code is neither the pixel's nor no_id (the walk below skips such neighbours,
               so elsewhere it finds no other code); made branch-free for the image's inner pixels, 1 at its
               border, where the walk itself checks the bounds */
            int32_t walk[SS_ALLOWED_CH];
            for (int i = 0; i < n; ++i) walk[i] = 1;
            if (y > 0 && y + 1 < H) { /* the columns 1 .. W - 2: every neighbour inside the image */
                const T_ *restrict rc = id + y * W + x0, *restrict ru = rc - W, *restrict rd = rc + W;
                const int i0 = x0 == 0, i1 = x0 + n == W ? n - 1 : n;
                for (int i = i0; i < i1; ++i) {
                    const T_ ip = rc[i];
                    int w = 0;
                    for (int dx = -1; dx <= 1; ++dx) {
                        const T_ u = ru[i + dx], d = rd[i + dx];
                        w |= !((u == ip) | (u == no_id));
                        w |= !((d == ip) | (d == no_id));
                    }
                    const T_ lf = rc[i - 1], rt = rc[i + 1];
                    w |= !((lf == ip) | (lf == no_id));
                    w |= !((rt == ip) | (rt == no_id));
                    walk[i] = w;
                }
            }
            for (int i = 0; i < n; ++i) {
                const int64_t x = x0 + i, p = y * W + x;
                const T_ ip = id[p], px = mx[p], py = my[p];
                o[x] = (FABS_(px - px) <= tol && FABS_(py - py) <= tol) ? ip : no_id;
                if ((D > 0 && cr[x] == 0) || !walk[i]) { /* no other code here (the first call found none) */
                    cr[x] = 0;
                    for (int64_t j = 0; j < D; ++j) o[(1 + j) * HW + x] = no_id;
                    continue;
                }
                T_ got[8];
                int m = 0;
                for (int64_t ny = y - 1; ny <= y + 1; ++ny) {
                    if (ny < 0 || ny >= H) continue;
                    for (int64_t nx = x - 1; nx <= x + 1; ++nx) {
                        if (nx < 0 || nx >= W) continue;
                        const int64_t q = ny * W + nx;
                        const T_ iq = id[q];
                        if (iq == ip || iq == no_id) continue;
                        if (!(FABS_(mx[q] - px) <= tol) || !(FABS_(my[q] - py) <= tol)) continue;
                        int j = 0; /* insert iq into got[0..m), descending, once */
                        while (j < m && got[j] > iq) ++j;
                        if (j < m && got[j] == iq) continue;
                        for (int t = m; t > j; --t) got[t] = got[t - 1];
                        got[j] = iq;
                        ++m;
                    }
                }
                cr[x] = (uint8_t)m;
                for (int64_t j = 0; j < D; ++j) o[(1 + j) * HW + x] = j < m ? got[j] : no_id;
            }
        }
    }
}

/* The output of AmortizedSupersampler.update at rows [r0, r1) of the B H rows: the mean of the four sub-pixel
   values, as the torch lines
     total = torch.where(vj, rj, mean).sum(1);  total += mean;  total *= 0.25
   compute it: out[b, c] = ((((0 + s_0) + s_1) + s_2) + m) * 0.25, s_j = vj[b, j] ? rj[c, b, j] : m (a torch sum
   starts from +0), with rj (C, B, 3, H, W) the reconstruction of the three other buffers and vj (B, 3, H, W)
   uint8 its hits, m the entries of the updated buffer k (the first C fields of planes, each (B, 4, H + 2,
   W + 2)); out (B, C, H, W). */
void SUF(ss_output)(int64_t B, int64_t C, int64_t H, int64_t W, const T_* restrict rj, const uint8_t* restrict vj,
                    const T_* restrict planes, int64_t k, T_* restrict out, int64_t r0, int64_t r1) {
    const int64_t HW = H * W, PW = W + 2, PHW = (H + 2) * (W + 2);
    const T_ zero = 0, quarter = (T_)0.25;
    for (int64_t r = r0; r < r1; ++r) {
        const int64_t b = r / H, y = r % H;
        const uint8_t *restrict v0 = vj + b * 3 * HW + y * W, *restrict v1 = v0 + HW, *restrict v2 = v1 + HW;
        for (int64_t c = 0; c < C; ++c) {
            const T_* restrict m = planes + ((c * B + b) * 4 + k) * PHW + (y + 1) * PW + 1;
            const T_* restrict q0 = rj + ((c * B + b) * 3) * HW + y * W;
            const T_ *restrict q1 = q0 + HW, *restrict q2 = q1 + HW;
            T_* restrict o = out + (b * C + c) * HW + y * W;
            for (int64_t x = 0; x < W; ++x) {
                const T_ mx = m[x];
                T_ s = zero + (v0[x] ? q0[x] : mx);
                s = s + (v1[x] ? q1[x] : mx);
                s = s + (v2[x] ? q2[x] : mx);
                o[x] = (s + mx) * quarter;
            }
        }
    }
}

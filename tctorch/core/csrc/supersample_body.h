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
   out[c, b, t, y, x] = (num_c / max(wsum, min_w)) * (wsum >= min_w),  valid[b, t, y, x] = wsum >= min_w. */

#ifndef SS_CHUNK
#define SS_CHUNK 64 /* pixels per chunk of a row: the chunk's index and weight arrays stay in L1 */
#endif

/* The reconstruction of targets tgt (T, 2) from the K <= 4 buffers buf (K) (offsets off (K, 2)) over the
   rows [r0, r1) of the B H image rows: fields (NC fields, each a (B, 4, H + 2, W + 2) plane, fstride
   elements apart) and codes (one such plane); centres (2, H, W) the pixel centres; disp (B, 4, 2, H, W);
   reach, free_ (B, 4, H, W) uint8 (free_ NULL: none); allowed (B, D, H, W); out (NC, B, T, H, W); valid
   (B, T, H, W) uint8. A chunk of a row is done buffer by buffer and field by field (short loops over
   the chunk's pixels): a field's loop reads K neighbourhoods of entries, not all fields' at once. */
void SUF(ss_reconstruct)(int64_t B, int64_t H, int64_t W, int64_t T, int64_t K, int64_t NC, int64_t D,
                         const T_* restrict fields, int64_t fstride, const T_* restrict codes,
                         const T_* restrict centres, const T_* restrict disp, const uint8_t* restrict reach,
                         const uint8_t* restrict free_, const T_* restrict allowed, const T_* restrict tgt,
                         const T_* restrict off, const int64_t* restrict buf, double min_w_d, double unwritten_d,
                         T_* restrict out, uint8_t* restrict valid, int64_t r0, int64_t r1) {
    const int64_t HW = H * W, pw = W + 2, planestep = (H + 2) * pw;
    const int64_t ostride = B * T * HW; /* between the output's fields */
    const T_ min_w = (T_)min_w_d, unwritten = (T_)unwritten_d;
    const T_ half = (T_)0.5, one = (T_)1, lox = (T_)-1, hix = (T_)W, hiy = (T_)H;
    int64_t e[4][SS_CHUNK];
    T_ wk[4][SS_CHUNK], div[SS_CHUNK], hitf[SS_CHUNK];
    for (int64_t r = r0; r < r1; ++r) {
        const int64_t b = r / H, y = r % H;
        const int64_t plane0 = b * 4 * planestep + pw + 1; /* + buffer * planestep + cell_y * pw + cell_x */
        for (int64_t x0 = 0; x0 < W; x0 += SS_CHUNK) {
            const int n = (int)(W - x0 < SS_CHUNK ? W - x0 : SS_CHUNK);
            const int64_t p0 = y * W + x0;
            const T_ *restrict cxs = centres + p0, *restrict cys = centres + HW + p0;
            for (int64_t t = 0; t < T; ++t) {
                const T_ tx = tgt[2 * t], ty = tgt[2 * t + 1];
                for (int64_t k = 0; k < K; ++k) {
                    const int64_t bk = buf[k];
                    const T_ ox = off[2 * k], oy = off[2 * k + 1];
                    const T_ *restrict dx = disp + (b * 4 + bk) * 2 * HW + p0, *restrict dy = dx + HW;
                    const uint8_t* restrict rk = reach + (b * 4 + bk) * HW + p0;
                    const uint8_t* restrict fk = free_ ? free_ + (b * 4 + bk) * HW + p0 : NULL;
                    const int64_t base = plane0 + bk * planestep;
                    int64_t* restrict ek = e[k];
                    T_* restrict wkk = wk[k];
                    for (int i = 0; i < n; ++i) {
                        const T_ zx = ((cxs[i] + tx) + dx[i]) - ox;
                        const T_ zy = ((cys[i] + ty) + dy[i]) - oy;
                        T_ fx = FLOOR_(zx), fy = FLOOR_(zy);
                        const T_ ux = one - FABS_((zx - fx) - half) / half;
                        const T_ uy = one - FABS_((zy - fy) - half) / half;
                        /* clamped to the border (NaN too: nothing is read there) */
                        fx = fx >= lox ? (fx <= hix ? fx : hix) : lox;
                        fy = fy >= lox ? (fy <= hiy ? fy : hiy) : lox;
                        ek[i] = base + (int64_t)fy * pw + (int64_t)fx;
                        wkk[i] = ux * uy;
                    }
                    for (int i = 0; i < n; ++i) {
                        const T_ code = codes[ek[i]];
                        int ok = 0;
                        for (int64_t m = 0; m < D; ++m) ok |= code == allowed[(b * D + m) * HW + p0 + i];
                        if (fk) ok |= fk[i] & (code != unwritten);
                        ok &= rk[i];
                        wkk[i] = wkk[i] * (T_)ok;
                    }
                }
                const int64_t o = (b * T + t) * HW + p0;
                for (int i = 0; i < n; ++i) {
                    T_ s = wk[0][i];
                    for (int64_t k = 1; k < K; ++k) s = s + wk[k][i];
                    const int hit = s >= min_w;
                    div[i] = hit ? s : (s == s ? min_w : s); /* clamp_min (NaN stays NaN) */
                    hitf[i] = (T_)hit;
                    valid[o + i] = (uint8_t)hit;
                }
                for (int64_t c = 0; c < NC; ++c) {
                    const T_* restrict f = fields + c * fstride;
                    T_* restrict oc = out + c * ostride + o;
                    for (int i = 0; i < n; ++i) {
                        T_ num = f[e[0][i]] * wk[0][i];
                        for (int64_t k = 1; k < K; ++k) num = num + f[e[k][i]] * wk[k][i];
                        oc[i] = (num / div[i]) * hitf[i];
                    }
                }
            }
        }
    }
}

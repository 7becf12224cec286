/* The frame pipeline's per-pixel decision (tctorch/pipeline.py, FramePipeline._shade_mask) and the
   identity fetch of a static frame (tctorch/core/reproject.py, fetch), one pass over the pixels each
   instead of ~15 tensor passes; included by reproject.h once per float type (its macros). The torch
   code is the reference: this follows it operation by operation in the same float type and order (no
   FMA contraction), so the decisions are the same.

   masked_copy: out[b, s, p] = valid[b, p] ? hist[b, s, p] : 0 for S planes of HW pixels (the identity
   fetch: a miss reads nothing, whatever the history holds there); zero_misses the same in place.

   converged_decide, per pixel p of batch b, the cache's fetched state (B, 2C + 2, HW) = mean (C),
   second moment (C), length, weight_sq, as tctorch.core.accumulate.Accumulation:
     var_c = (1 - wsq > VARIANCE_DENOM_MIN) ? max(m2_c - mean_c * mean_c, 0) / (1 - wsq) : 0;
     test "error"  (kind 0): var_c * wsq < bound2          (the standard error below the bound, squared);
     test "change" (kind 1): var_c + var_c * wsq < bound2  (what one more sample would move the mean);
     with motion (B, 2, HW) (a moving frame's blur test, tctorch.core.accumulate.resampling_error of
       the fetched mean): v = frac(motion) (0 where not finite), w = v (1 - v), per channel
       e_c = 0.5 |w_x ((r - 2 c) + l) + w_y ((d - 2 c) + u)| of the mean's neighbours (replicated at the
       border), and every channel passes e_c * blur_factor < bound as well;
     converged = valid && length >= cap_min && every channel passes;
     code = !hit ? 0 : !valid ? 1 : !converged ? 2 : phase[p] == target ? 3 (refreshed) : 4 (kept);
     mask = code in {1, 2, 3} (the pixels to shade). NaN anywhere in a pixel's test: not converged. */

void SUF(masked_copy)(int64_t S, int64_t HW, const T_* restrict hist, const uint8_t* restrict valid,
                      T_* restrict out, int64_t r0, int64_t r1) {
    const int64_t rows = (HW + 4095) / 4096; /* the "rows" _run splits: blocks of 4096 pixels per batch element */
    for (int64_t br = r0; br < r1; ++br) {
        const int64_t b = br / rows, p0 = (br % rows) * 4096;
        const int64_t p1 = p0 + 4096 < HW ? p0 + 4096 : HW;
        const uint8_t* restrict v = valid + b * HW;
        for (int64_t s = 0; s < S; ++s) {
            const T_* restrict h = hist + (b * S + s) * HW;
            T_* restrict o = out + (b * S + s) * HW;
            for (int64_t p = p0; p < p1; ++p) o[p] = v[p] ? h[p] : (T_)0;
        }
    }
}

/* zero_misses: buf[b, s, p] = 0 where !valid[b, p], in place (the identity fetch without a copy: at a
   miss the history is dead this frame, whatever it holds); runs of 64 valid pixels are left unread
   (a static frame's hits are most of the image). A run with a miss is rewritten whole with a select
   (a hit's value stored back bit for bit), which vectorizes where a conditional store does not. */
void SUF(zero_misses)(int64_t S, int64_t HW, T_* restrict buf, const uint8_t* restrict valid, int64_t r0,
                      int64_t r1) {
    const int64_t rows = (HW + 4095) / 4096; /* blocks of 4096 pixels per batch element, as masked_copy */
    for (int64_t br = r0; br < r1; ++br) {
        const int64_t b = br / rows, p0 = (br % rows) * 4096;
        const int64_t p1 = p0 + 4096 < HW ? p0 + 4096 : HW;
        const uint8_t* restrict v = valid + b * HW;
        for (int64_t q0 = p0; q0 < p1; q0 += 64) {
            const int64_t q1 = q0 + 64 < p1 ? q0 + 64 : p1;
            int all = 1;
            for (int64_t p = q0; p < q1; ++p) all &= v[p] != 0;
            if (all) continue;
            for (int64_t s = 0; s < S; ++s) {
                T_* restrict o = buf + (b * S + s) * HW;
                for (int64_t p = q0; p < q1; ++p) o[p] = v[p] ? o[p] : (T_)0;
            }
        }
    }
}

/* moving_mask (tctorch/core/frame.py, Frame.moving_objects): per pixel p of batch b,
   moving = (depth finite and > 0) && !(|motion_x - cam_x| <= tol && |motion_y - cam_y| <= tol)
   (a NaN difference fails the comparison: moving, as torch's amax propagates it). motion and cam
   (B, 2, HW), depth (B, HW), out (B, HW) uint8; rows: blocks of 4096 pixels per batch element. */
void SUF(moving_mask)(int64_t HW, const T_* restrict motion, const T_* restrict cam, const T_* restrict depth,
                      double tol_d, uint8_t* restrict out, int64_t r0, int64_t r1) {
    const T_ tol = (T_)tol_d, zero = (T_)0;
    const int64_t rows = (HW + 4095) / 4096;
    for (int64_t br = r0; br < r1; ++br) {
        const int64_t b = br / rows, p0 = (br % rows) * 4096;
        const int64_t p1 = p0 + 4096 < HW ? p0 + 4096 : HW;
        const T_* restrict mx = motion + b * 2 * HW; const T_* restrict my = mx + HW;
        const T_* restrict cx = cam + b * 2 * HW; const T_* restrict cy = cx + HW;
        const T_* restrict z = depth + b * HW;
        uint8_t* restrict o = out + b * HW;
        for (int64_t p = p0; p < p1; ++p) {
            const T_ d = z[p];
            const int hit = (d - d == zero) & (d > zero);  /* finite and in front */
            const int still = (FABS_(mx[p] - cx[p]) <= tol) & (FABS_(my[p] - cy[p]) <= tol);
            o[p] = (uint8_t)(hit & !still);
        }
    }
}

#define DECIDE_RUN_ 256 /* pixels decided together: the tests run channel by channel over them, branch-free */

void SUF(converged_decide)(int64_t C, int64_t H, int64_t W, int kind, const T_* restrict state,
                           const uint8_t* restrict valid, const uint8_t* restrict hit, const T_* restrict motion, const int64_t* restrict phase, int64_t target, double cap_min_d,
                           double bound2_d, double denom_min_d, double blur_factor_d, double bound_d,
                           uint8_t* restrict mask, uint8_t* restrict code, int64_t* restrict counts, int64_t r0,
                           int64_t r1) {
    /* code may be NULL (not written); counts, if not NULL, (B * blocks, 5) int64: per block of 4096 pixels
       the pixels of each code, the block's own row (no two blocks share one). The tests of a run of pixels
       are evaluated at every pixel of it (a pixel's verdict is the AND of the same comparisons in the same
       order and type; the values computed at a miss or background pixel are discarded), so that the loops
       vectorize; the blur test (a moving frame) stays per pixel, on the pixels still converged. */
    const T_ cap_min = (T_)cap_min_d, bound2 = (T_)bound2_d, denom_min = (T_)denom_min_d, one = (T_)1, zero = (T_)0;
    const T_ blur_factor = (T_)blur_factor_d, bound = (T_)bound_d, two = (T_)2, half = (T_)0.5;
    const int64_t HW = H * W, S = 2 * C + 2, rows = (HW + 4095) / 4096;
    for (int64_t br = r0; br < r1; ++br) {
        const int64_t b = br / rows, p0 = (br % rows) * 4096;
        const int64_t p1 = p0 + 4096 < HW ? p0 + 4096 : HW;
        const T_* restrict st = state + b * S * HW;
        const T_* restrict len = st + 2 * C * HW;
        const T_* restrict wsqp = st + (2 * C + 1) * HW;
        const uint8_t* restrict hb = hit + b * HW;
        const uint8_t* restrict vb = valid + b * HW;
        uint8_t* restrict mb = mask + b * HW;
        int64_t n[5] = {0, 0, 0, 0, 0};
        for (int64_t q0 = p0; q0 < p1; q0 += DECIDE_RUN_) {
            const int m = (int)(p1 - q0 < DECIDE_RUN_ ? p1 - q0 : DECIDE_RUN_);
            uint8_t conv[DECIDE_RUN_];
            for (int t = 0; t < m; ++t) conv[t] = (uint8_t)(len[q0 + t] >= cap_min);
            for (int64_t k = 0; k < C; ++k) {
                const T_* restrict mean_k = st + k * HW + q0;
                const T_* restrict m2_k = st + (C + k) * HW + q0;
                const T_* restrict wq = wsqp + q0;
                if (kind == 0) {
                    for (int t = 0; t < m; ++t) {
                        const T_ wsq = wq[t], denom = one - wsq, mean = mean_k[t];
                        T_ raw = m2_k[t] - mean * mean;
                        raw = raw < zero ? zero : raw; /* clamp_min: NaN stays NaN */
                        const T_ var = denom > denom_min ? raw / denom : zero;
                        conv[t] &= (uint8_t)(var * wsq < bound2);
                    }
                } else {
                    for (int t = 0; t < m; ++t) {
                        const T_ wsq = wq[t], denom = one - wsq, mean = mean_k[t];
                        T_ raw = m2_k[t] - mean * mean;
                        raw = raw < zero ? zero : raw;
                        const T_ var = denom > denom_min ? raw / denom : zero;
                        conv[t] &= (uint8_t)(var + var * wsq < bound2);
                    }
                }
            }
            if (motion) {
                for (int t = 0; t < m; ++t) {
                    const int64_t p = q0 + t;
                    if (!(conv[t] && hb[p] && vb[p])) continue;
                    const int64_t y = p / W, x = p - y * W;
                    T_ v0 = motion[b * 2 * HW + p], v1 = motion[(b * 2 + 1) * HW + p];
                    v0 = v0 - FLOOR_(v0);
                    v1 = v1 - FLOOR_(v1);
                    v0 = (v0 - v0 == 0) ? v0 : zero; /* not finite: no blur */
                    v1 = (v1 - v1 == 0) ? v1 : zero;
                    const T_ w0 = v0 * (one - v0), w1 = v1 * (one - v1);
                    const int64_t xl = x > 0 ? p - 1 : p, xr = x < W - 1 ? p + 1 : p;
                    const int64_t yu = y > 0 ? p - W : p, yd = y < H - 1 ? p + W : p;
                    int ok = 1;
                    for (int64_t k = 0; k < C && ok; ++k) {
                        const T_* restrict mm = st + k * HW;
                        const T_ cc = two * mm[p];
                        const T_ d2x = (mm[xr] - cc) + mm[xl], d2y = (mm[yd] - cc) + mm[yu];
                        const T_ e = half * FABS_(w0 * d2x + w1 * d2y);
                        ok = e * blur_factor < bound;
                    }
                    conv[t] = (uint8_t)ok;
                }
            }
            int32_t c0 = 0, c1 = 0, c2 = 0, c3 = 0;
            for (int t = 0; t < m; ++t) {
                const int64_t p = q0 + t;
                const int h = hb[p] != 0, v = h & (vb[p] != 0), cv = v & (conv[t] != 0);
                const int rf = cv & (phase[p] == target);
                /* 0 background, 1 miss, 2 hit not converged, 3 converged and refreshed, 4 kept */
                const uint8_t c = (uint8_t)(!h ? 0 : !v ? 1 : !cv ? 2 : rf ? 3 : 4);
                if (code) code[b * HW + p] = c;
                mb[p] = (uint8_t)(h & ((cv ^ 1) | rf));
                c0 += h ^ 1; c1 += h & (v ^ 1); c2 += v & (cv ^ 1); c3 += rf;
            }
            n[0] += c0; n[1] += c1; n[2] += c2; n[3] += c3; n[4] += m - c0 - c1 - c2 - c3;
        }
        if (counts) for (int k = 0; k < 5; ++k) counts[br * 5 + k] = n[k];
    }
}
#undef DECIDE_RUN_

/* blend_sparse: ReprojectionCache's in-place blend of a static frame (blend_step of reproject_body.h with
   out == fetched and shaded given: the history left where it lies), at the cost of the pixels that change.
   buf (B, S, HW) = [mean C | m2 C if moments | length | weight_sq], sample (B, C, HW), valid and shaded
   (B, HW) uint8, alpha_out (B, HW). A pixel that hits and is not shaded keeps its history and gets alpha 0;
   every other pixel gets blend_step's arithmetic, the same operations in the same order (SUF(ema_weights),
   SUF(lerp)), hence the same bits. Per run of 64 pixels: all kept, only valid and shaded are read; a few
   changing (a refresh pattern's), those alone are blended; most changing (misses, background), the run is
   blended branch-free, a kept pixel's history stored back unchanged. rows: blocks of 4096 pixels per batch
   element. */
#define SPARSE_RUN_ 64
void SUF(blend_sparse)(int64_t HW, int64_t C, int moments, T_* restrict buf, const T_* restrict sample,
                       const uint8_t* restrict valid, const uint8_t* restrict shaded, double alpha_d, int use_length,
                       double max_len_d, T_* restrict alpha_out, int64_t r0, int64_t r1) {
    const int64_t S = C * (moments ? 2 : 1) + 2, rows = (HW + 4095) / 4096, planes = C * (moments ? 2 : 1);
    const T_ alpha = (T_)alpha_d, max_len = (T_)max_len_d;
    for (int64_t br = r0; br < r1; ++br) {
        const int64_t b = br / rows, p0 = (br % rows) * 4096;
        const int64_t p1 = p0 + 4096 < HW ? p0 + 4096 : HW;
        T_* restrict st = buf + b * S * HW;
        T_* restrict len = st + (S - 2) * HW;
        T_* restrict wsq = st + (S - 1) * HW;
        const T_* restrict smp = sample + b * C * HW;
        const uint8_t* restrict v = valid + b * HW;
        const uint8_t* restrict sh = shaded + b * HW;
        T_* restrict ao = alpha_out + b * HW;
        for (int64_t q0 = p0; q0 < p1; q0 += SPARSE_RUN_) {
            const int n = (int)(p1 - q0 < SPARSE_RUN_ ? p1 - q0 : SPARSE_RUN_);
            int32_t hv[SPARSE_RUN_], kp[SPARSE_RUN_];
            int kept = 0;
            for (int t = 0; t < n; ++t) {
                hv[t] = v[q0 + t] != 0;
                kp[t] = hv[t] & (sh[q0 + t] == 0);
                kept += kp[t];
            }
            if (kept == n) {
                for (int t = 0; t < n; ++t) ao[q0 + t] = 0;
                continue;
            }
            if (2 * kept < n) {  /* blend_step's loops over the run */
                T_ al[SPARSE_RUN_];
                for (int t = 0; t < n; ++t) {
                    const int64_t p = q0 + t;
                    al[t] = SUF(blend_weights)(hv[t], kp[t], len[p], wsq[p], alpha, use_length, max_len, &len[p],
                                               &wsq[p], &ao[p]);
                }
                for (int64_t ch = 0; ch < planes; ++ch) {
                    const int sq = ch >= C;
                    const T_* restrict sm = smp + (sq ? ch - C : ch) * HW + q0;
                    T_* restrict oc = st + ch * HW + q0;
                    for (int t = 0; t < n; ++t) {
                        const T_ s = sq ? sm[t] * sm[t] : sm[t];
                        const T_ e = SUF(lerp)(hv[t] ? oc[t] : 0, s, al[t]);
                        oc[t] = kp[t] ? oc[t] : e;
                    }
                }
                continue;
            }
            for (int t = 0; t < n; ++t) {
                const int64_t p = q0 + t;
                if (kp[t]) {
                    ao[p] = 0;
                    continue;
                }
                T_ L = len[p], w = wsq[p];
                const T_ A = SUF(ema_weights)(hv[t], &L, &w, alpha, use_length, max_len);
                len[p] = L;
                wsq[p] = w;
                ao[p] = A;
                for (int64_t ch = 0; ch < planes; ++ch) {
                    const int sq = ch >= C;
                    const T_ s0 = smp[(sq ? ch - C : ch) * HW + p];
                    const T_ s = sq ? s0 * s0 : s0;
                    T_* restrict o = st + ch * HW + p;
                    *o = SUF(lerp)(hv[t] ? *o : 0, s, A);
                }
            }
        }
    }
}
#undef SPARSE_RUN_

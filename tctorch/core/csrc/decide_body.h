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
   (a static frame's hits are most of the image). */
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
                for (int64_t p = q0; p < q1; ++p) if (!v[p]) o[p] = (T_)0;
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

void SUF(converged_decide)(int64_t C, int64_t H, int64_t W, int kind, const T_* restrict state,
                           const uint8_t* restrict valid, const uint8_t* restrict hit, const T_* restrict motion, const int64_t* restrict phase, int64_t target, double cap_min_d,
                           double bound2_d, double denom_min_d, double blur_factor_d, double bound_d,
                           uint8_t* restrict mask, uint8_t* restrict code, int64_t r0, int64_t r1) {
    const T_ cap_min = (T_)cap_min_d, bound2 = (T_)bound2_d, denom_min = (T_)denom_min_d, one = (T_)1, zero = (T_)0;
    const T_ blur_factor = (T_)blur_factor_d, bound = (T_)bound_d, two = (T_)2, half = (T_)0.5;
    const int64_t HW = H * W, S = 2 * C + 2, rows = (HW + 4095) / 4096;
    for (int64_t br = r0; br < r1; ++br) {
        const int64_t b = br / rows, p0 = (br % rows) * 4096;
        const int64_t p1 = p0 + 4096 < HW ? p0 + 4096 : HW;
        const T_* restrict st = state + b * S * HW;
        const int64_t o = b * HW;
        for (int64_t p = p0; p < p1; ++p) {
            uint8_t c;
            if (!hit[o + p]) {
                c = 0;
            } else if (!valid[o + p]) {
                c = 1;
            } else {
                const T_ length = st[2 * C * HW + p], wsq = st[(2 * C + 1) * HW + p];
                const T_ denom = one - wsq;
                const int ok = denom > denom_min;
                int conv = length >= cap_min;
                for (int64_t k = 0; k < C && conv; ++k) {
                    const T_ mean = st[k * HW + p], m2 = st[(C + k) * HW + p];
                    T_ raw = m2 - mean * mean;
                    if (raw < zero) raw = zero; /* clamp_min: NaN stays NaN */
                    const T_ var = ok ? raw / denom : zero;
                    const T_ t = kind == 0 ? var * wsq : var + var * wsq;
                    conv = t < bound2;
                }
                if (conv && motion) {
                    const int64_t y = p / W, x = p - y * W;
                    T_ v0 = motion[b * 2 * HW + p], v1 = motion[(b * 2 + 1) * HW + p];
                    v0 = v0 - FLOOR_(v0);
                    v1 = v1 - FLOOR_(v1);
                    v0 = (v0 - v0 == 0) ? v0 : zero; /* not finite: no blur */
                    v1 = (v1 - v1 == 0) ? v1 : zero;
                    const T_ w0 = v0 * (one - v0), w1 = v1 * (one - v1);
                    const int64_t xl = x > 0 ? p - 1 : p, xr = x < W - 1 ? p + 1 : p;
                    const int64_t yu = y > 0 ? p - W : p, yd = y < H - 1 ? p + W : p;
                    for (int64_t k = 0; k < C && conv; ++k) {
                        const T_* restrict m = st + k * HW;
                        const T_ cc = two * m[p];
                        const T_ d2x = (m[xr] - cc) + m[xl], d2y = (m[yd] - cc) + m[yu];
                        const T_ e = half * FABS_(w0 * d2x + w1 * d2y);
                        conv = e * blur_factor < bound;
                    }
                }
                c = !conv ? 2 : (phase[p] == target ? 3 : 4);
            }
            code[o + p] = c;
            mask[o + p] = (uint8_t)(c >= 1 && c <= 3);
        }
    }
}

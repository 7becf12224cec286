/* The frame pipeline's per-pixel decision (tctorch/pipeline.py, FramePipeline._shade_mask) and the
   identity fetch of a static frame (tctorch/core/reproject.py, fetch), one pass over the pixels each
   instead of ~15 tensor passes; included by reproject.h once per float type (its macros). The torch
   code is the reference: this follows it operation by operation in the same float type and order (no
   FMA contraction), so the decisions are the same.

   masked_copy: out[b, s, p] = valid[b, p] ? hist[b, s, p] : 0 for S planes of HW pixels (the identity
   fetch: a miss reads nothing, whatever the history holds there).

   converged_decide, per pixel p of batch b, the cache's fetched state (B, 2C + 2, HW) = mean (C),
   second moment (C), length, weight_sq, as tctorch.core.accumulate.Accumulation:
     var_c = (1 - wsq > VARIANCE_DENOM_MIN) ? max(m2_c - mean_c * mean_c, 0) / (1 - wsq) : 0;
     test "error"  (kind 0): var_c * wsq < bound2          (the standard error below the bound, squared);
     test "change" (kind 1): var_c + var_c * wsq < bound2  (what one more sample would move the mean);
     converged = valid && length >= cap_min && every channel passes && (extra == NULL || extra[p]);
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

void SUF(converged_decide)(int64_t C, int64_t HW, int kind, const T_* restrict state, const uint8_t* restrict valid,
                           const uint8_t* restrict hit, const uint8_t* restrict extra,
                           const int64_t* restrict phase, int64_t target, double cap_min_d, double bound2_d,
                           double denom_min_d, uint8_t* restrict mask, uint8_t* restrict code, int64_t r0,
                           int64_t r1) {
    const T_ cap_min = (T_)cap_min_d, bound2 = (T_)bound2_d, denom_min = (T_)denom_min_d, one = (T_)1, zero = (T_)0;
    const int64_t S = 2 * C + 2, rows = (HW + 4095) / 4096;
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
                int conv = length >= cap_min && (extra == NULL || extra[o + p]);
                for (int64_t k = 0; k < C && conv; ++k) {
                    const T_ mean = st[k * HW + p], m2 = st[(C + k) * HW + p];
                    T_ raw = m2 - mean * mean;
                    if (raw < zero) raw = zero; /* clamp_min: NaN stays NaN */
                    const T_ var = ok ? raw / denom : zero;
                    const T_ t = kind == 0 ? var * wsq : var + var * wsq;
                    conv = t < bound2;
                }
                c = !conv ? 2 : (phase[p] == target ? 3 : 4);
            }
            code[o + p] = c;
            mask[o + p] = (uint8_t)(c >= 1 && c <= 3);
        }
    }
}

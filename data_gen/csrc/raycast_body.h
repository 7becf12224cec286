/* The kernel of raycast.h, included once per layer type (see there for the macros). */

/* One ray of a G-buffer chunk, any kind (static, moving, miss), operation by operation as
   _shade_np in data_gen/raycast.py. OUT_ is the type of the float layers (float or double); all
   geometry is float32. */
#define ORIGIN_ \
    const float og32_0 = a->org32[0], og32_1 = a->org32[1], og32_2 = a->org32[2]; \
    const double og64_0 = a->org64[0], og64_1 = a->org64[1], og64_2 = a->org64[2]; \
    (void)og32_0; (void)og32_1; (void)og32_2; (void)og64_0; (void)og64_1; (void)og64_2;
static void SUF(ray)(const Args* restrict a, int64_t i) {
    const int64_t m = a->m, S = a->stride;
    ORIGIN_
    const float* bs = a->base;
    OUT_ *depth = a->depth, *dist = a->distance, *pos = a->position, *nrm = a->normal, *gn = a->gnormal;
    OUT_ *alb = a->albedo, *bary = a->bary, *oc = a->oc, *pd = a->prev_depth;
    OUT_* mo[2] = {a->motion[0], a->motion[1]};
    int32_t *oid = a->object_id, *pid = a->primitive_id;
    const int need_q = depth || mo[0] || mo[1] || pd || (dist && a->ortho);
    const int32_t pr = a->prim[i];
    if (a->hit) a->hit[i] = pr >= 0;
    if (pr < 0) {  /* background */
        const OUT_ inf = (OUT_)INFINITY;
        if (depth) depth[i] = inf;
        if (dist) dist[i] = inf;
        if (pd) pd[i] = inf;
        if (oid) oid[i] = -1;
        if (pid) pid[i] = -1;
        for (int c = 0; c < 3; ++c) {
            if (pos) pos[c * S + i] = 0;
            if (nrm) nrm[c * S + i] = 0;
            if (gn) gn[c * S + i] = 0;
            if (alb) alb[c * S + i] = 0;
            if (oc) oc[c * S + i] = 0;
        }
        for (int c = 0; c < 2; ++c) {
            if (bary) bary[c * S + i] = 0;
            if (mo[0]) mo[0][c * S + i] = 0;
            if (mo[1]) mo[1][c * S + i] = 0;
        }
        return;
    }
    const int k = a->owner ? a->owner[i] : -1;
    const float* M = k >= 0 ? a->mov + (int64_t)k * MOV : 0;
    const float* R = a->rec + ((int64_t)pr + (k >= 0 ? a->tri_offset[k] : 0)) * REC;
    const float ti = a->t[i], u = a->u[i], v = a->v[i];
    const float d0 = a->dp[i], d1 = a->dp[m + i], d2 = a->dp[2 * m + i];
    const float e0 = d0 * ti, e1 = d1 * ti, e2 = d2 * ti;
    float b0, b1, b2;
    if (a->base_planar) { b0 = bs[i]; b1 = bs[m + i]; b2 = bs[2 * m + i]; } else { b0 = bs[0]; b1 = bs[1]; b2 = bs[2]; }
    float p0 = 0, p1 = 0, p2 = 0;  /* base + e: moving points */
    if (M) { p0 = e0 + b0; p1 = e1 + b1; p2 = e2 + b2; }
    if (pos || oc) {
        OUT_ q0 = POS_(e0, b0, 0), q1 = POS_(e1, b1, 1), q2 = POS_(e2, b2, 2);
        if (pos) { pos[i] = q0; pos[S + i] = q1; pos[2 * S + i] = q2; }
        if (oc) {
            if (M) {
                const float* A = M + 9;
                const double* cc = a->centre + 3 * k;
                float r0 = ((A[0] * p0 + A[1] * p1) + A[2] * p2) + M[18];
                float r1 = ((A[3] * p0 + A[4] * p1) + A[5] * p2) + M[19];
                float r2 = ((A[6] * p0 + A[7] * p1) + A[8] * p2) + M[20];
                q0 = (OUT_)((double)r0 + cc[0]); q1 = (OUT_)((double)r1 + cc[1]); q2 = (OUT_)((double)r2 + cc[2]);
            }
            oc[i] = q0; oc[S + i] = q1; oc[2 * S + i] = q2;
        }
    }
    if (nrm || gn) {
        float n0 = R[0] + R[3] * u, n1 = R[1] + R[4] * u, n2 = R[2] + R[5] * u;
        n0 = n0 + R[6] * v; n1 = n1 + R[7] * v; n2 = n2 + R[8] * v;
        float g0 = R[9], g1 = R[10], g2 = R[11];
        if (M) {
            float x0 = ((M[0] * n0 + M[1] * n1) + M[2] * n2);
            float x1 = ((M[3] * n0 + M[4] * n1) + M[5] * n2);
            float x2 = ((M[6] * n0 + M[7] * n1) + M[8] * n2);
            n0 = x0; n1 = x1; n2 = x2;
            x0 = ((M[0] * g0 + M[1] * g1) + M[2] * g2);
            x1 = ((M[3] * g0 + M[4] * g1) + M[5] * g2);
            x2 = ((M[6] * g0 + M[7] * g1) + M[8] * g2);
            g0 = x0; g1 = x1; g2 = x2;
        }
        const float dn = (g0 * e0 + g1 * e1) + g2 * e2;
        const float sg = dn > 0 ? -1.0f : 1.0f;
        const float s0 = g0 * sg, s1 = g1 * sg, s2 = g2 * sg;
        if (gn) { gn[i] = (OUT_)s0; gn[S + i] = (OUT_)s1; gn[2 * S + i] = (OUT_)s2; }
        if (nrm) {
            const float l = sqrtf((n0 * n0 + n1 * n1) + n2 * n2);
            if (l <= a->tiny_normal) {
                nrm[i] = (OUT_)s0; nrm[S + i] = (OUT_)s1; nrm[2 * S + i] = (OUT_)s2;
            } else {
                const float w = sg / l;
                nrm[i] = (OUT_)(n0 * w); nrm[S + i] = (OUT_)(n1 * w); nrm[2 * S + i] = (OUT_)(n2 * w);
            }
        }
    }
    float z = 0, qx = 0, qy = 0;
    if (need_q) {
        const float* P = a->pm;
        const float k0 = ((P[0] * b0 + P[1] * b1) + P[2] * b2) + a->pc[0];
        const float k1 = ((P[3] * b0 + P[4] * b1) + P[5] * b2) + a->pc[1];
        const float k2 = ((P[6] * b0 + P[7] * b1) + P[8] * b2) + a->pc[2];
        const float h0 = ((P[0] * e0 + P[1] * e1) + P[2] * e2) + k0;
        const float h1 = ((P[3] * e0 + P[4] * e1) + P[5] * e2) + k1;
        z = ((P[6] * e0 + P[7] * e1) + P[8] * e2) + k2;
        if (a->ortho) { qx = h0; qy = h1; } else { qx = h0 / z; qy = h1 / z; }
        if (depth) depth[i] = (OUT_)z;
    }
    if (dist) {
        if (a->ortho) dist[i] = (OUT_)z;
        else dist[i] = (OUT_)(sqrtf((d0 * d0 + d1 * d1) + d2 * d2) * ti);
    }
    for (int j = 0; j < 2; ++j) {
        OUT_* mj = mo[j];
        const int want_pd = j == 0 && pd;
        if (!mj && !want_pd) continue;
        if (a->skip[j]) {
            if (mj) { mj[i] = 0; mj[S + i] = 0; }
            if (want_pd) pd[i] = (OUT_)z;
            continue;
        }
        const float* Q = a->m2[j];
        const float* c2 = a->c2[j];
        float h0, h1, h2;
        if (M) {
            const float* A = M + 21 + 12 * j;
            const float* B = A + 9;
            const float x0 = ((A[0] * p0 + A[1] * p1) + A[2] * p2) + B[0];
            const float x1 = ((A[3] * p0 + A[4] * p1) + A[5] * p2) + B[1];
            const float x2 = ((A[6] * p0 + A[7] * p1) + A[8] * p2) + B[2];
            h0 = ((Q[0] * x0 + Q[1] * x1) + Q[2] * x2) + c2[0];
            h1 = ((Q[3] * x0 + Q[4] * x1) + Q[5] * x2) + c2[1];
            h2 = ((Q[6] * x0 + Q[7] * x1) + Q[8] * x2) + c2[2];
        } else {
            const float k0 = ((Q[0] * b0 + Q[1] * b1) + Q[2] * b2) + c2[0];
            const float k1 = ((Q[3] * b0 + Q[4] * b1) + Q[5] * b2) + c2[1];
            const float k2 = ((Q[6] * b0 + Q[7] * b1) + Q[8] * b2) + c2[2];
            h0 = ((Q[0] * e0 + Q[1] * e1) + Q[2] * e2) + k0;
            h1 = ((Q[3] * e0 + Q[4] * e1) + Q[5] * e2) + k1;
            h2 = ((Q[6] * e0 + Q[7] * e1) + Q[8] * e2) + k2;
        }
        float mx, my, z2 = h2;
        if (a->ortho2[j]) {
            mx = h0 - qx; my = h1 - qy;
        } else {
            mx = h0 / z2 - qx; my = h1 / z2 - qy;
            if (!(z2 > a->prev_depth_min)) { mx = 0; my = 0; z2 = INFINITY; }
        }
        if (mj) { mj[i] = (OUT_)mx; mj[S + i] = (OUT_)my; }
        if (want_pd) pd[i] = (OUT_)z2;
    }
    const int32_t obj = ((const int32_t*)R)[12];
    if (oid) oid[i] = obj;
    if (pid) pid[i] = ((const int32_t*)R)[13];
    if (alb) { const float* al = a->albedo_tab + 3 * (int64_t)obj;
        alb[i] = (OUT_)al[0]; alb[S + i] = (OUT_)al[1]; alb[2 * S + i] = (OUT_)al[2]; }
    if (bary) { bary[i] = (OUT_)u; bary[S + i] = (OUT_)v; }
}

/* Rays i0 .. i0+n-1 (n <= CH) that are all static hits or misses: the operations of SUF(ray)
   stage by stage in short branch-free loops that the compiler vectorizes (misses are computed
   on triangle 0 and replaced by the background when stored). */
/* k[r] = ((M[r0] b0 + M[r1] b1) + M[r2] b2) + c[r]: per ray, or once for a shared origin */
#define AFFINE_(M, c, k0, k1, k2) do { \
    if (a->base_planar) { for (int t = 0; t < n; ++t) { \
        k0[t] = ((M[0] * b0[t] + M[1] * b1[t]) + M[2] * b2[t]) + c[0]; \
        k1[t] = ((M[3] * b0[t] + M[4] * b1[t]) + M[5] * b2[t]) + c[1]; \
        k2[t] = ((M[6] * b0[t] + M[7] * b1[t]) + M[8] * b2[t]) + c[2]; } \
    } else { \
        const float x0 = ((M[0] * b0[0] + M[1] * b1[0]) + M[2] * b2[0]) + c[0]; \
        const float x1 = ((M[3] * b0[0] + M[4] * b1[0]) + M[5] * b2[0]) + c[1]; \
        const float x2 = ((M[6] * b0[0] + M[7] * b1[0]) + M[8] * b2[0]) + c[2]; \
        for (int t = 0; t < n; ++t) { k0[t] = x0; k1[t] = x1; k2[t] = x2; } } } while (0)
/* n values from an aligned block buffer to an output plane: streaming (cache-bypassing) stores
   when the plane is aligned and the block full (outputs are written once, not read back) */
static inline void SUF(put)(OUT_* restrict dst, const OUT_* restrict buf, int n) {
#if TC_ISA >= TC_ISA_AVX2
    if (n == CH && ((uintptr_t)dst & 31) == 0) {
        for (int t = 0; t < CH; t += 32 / (int)sizeof(OUT_)) STREAM_(dst + t, buf + t);
        return;
    }
#endif
    for (int t = 0; t < n; ++t) dst[t] = buf[t];
}
#define STORE_(dst, expr, bg) do { OUT_* d_ = (dst); if (d_) { OUT_ sb_[CH] __attribute__((aligned(64))); \
    for (int t = 0; t < n; ++t) sb_[t] = hit[t] ? (OUT_)(expr) : (bg); \
    SUF(put)(d_, sb_, n); } } while (0)
static void SUF(block)(const Args* restrict a, int64_t i0, int n) {
    const int64_t m = a->m, S = a->stride;
    ORIGIN_
    const OUT_ inf = (OUT_)INFINITY;
    float r[14][CH];
    int32_t hit[CH], idx[CH];
    const int32_t* prim = a->prim + i0;
    const int64_t ahead = m - i0 - n < PREFETCH ? m - i0 - n : PREFETCH;  /* rays of the next block */
    for (int t = 0; t < ahead; ++t) { const int32_t pq = prim[n + t];
        __builtin_prefetch(a->rec + (int64_t)(pq > 0 ? pq : 0) * REC); }
    for (int t = 0; t < n; ++t) { hit[t] = prim[t] >= 0; idx[t] = (prim[t] > 0 ? prim[t] : 0) * REC; }
    const float* rec = a->rec;
    for (int c = 0; c < 14; ++c)  /* gather: one 64-byte record per ray, transposed to planes */
        for (int t = 0; t < n; ++t) r[c][t] = rec[idx[t] + c];
    const float *ti = a->t + i0, *u = a->u + i0, *v = a->v + i0;
    const float *d0 = a->dp + i0, *d1 = a->dp + m + i0, *d2 = a->dp + 2 * m + i0;
    float e0[CH], e1[CH], e2[CH], b0[CH], b1[CH], b2[CH];
    for (int t = 0; t < n; ++t) { e0[t] = d0[t] * ti[t]; e1[t] = d1[t] * ti[t]; e2[t] = d2[t] * ti[t]; }
    if (a->base_planar) {
        for (int t = 0; t < n; ++t) { b0[t] = a->base[i0 + t]; b1[t] = a->base[m + i0 + t]; b2[t] = a->base[2 * m + i0 + t]; }
    } else {
        const float x = a->base[0], y = a->base[1], w = a->base[2];
        for (int t = 0; t < n; ++t) { b0[t] = x; b1[t] = y; b2[t] = w; }
    }
    if (a->hit) { uint8_t hb[CH] __attribute__((aligned(64)));
        for (int t = 0; t < n; ++t) hb[t] = (uint8_t)hit[t];
        put_u8(a->hit + i0, hb, n); }
    OUT_* pos = a->position ? (OUT_*)a->position + i0 : 0;
    OUT_* oc = a->oc ? (OUT_*)a->oc + i0 : 0;
    STORE_(pos, POS_(e0[t], b0[t], 0), 0);
    STORE_(pos ? pos + S : 0, POS_(e1[t], b1[t], 1), 0);
    STORE_(pos ? pos + 2 * S : 0, POS_(e2[t], b2[t], 2), 0);
    STORE_(oc, POS_(e0[t], b0[t], 0), 0);
    STORE_(oc ? oc + S : 0, POS_(e1[t], b1[t], 1), 0);
    STORE_(oc ? oc + 2 * S : 0, POS_(e2[t], b2[t], 2), 0);
    OUT_* nrm = a->normal ? (OUT_*)a->normal + i0 : 0;
    OUT_* gn = a->gnormal ? (OUT_*)a->gnormal + i0 : 0;
    if (nrm || gn) {
        const float tiny = a->tiny_normal;
        float s0[CH], s1[CH], s2[CH], x0[CH], x1[CH], x2[CH];
        for (int t = 0; t < n; ++t) {
            float n0 = r[0][t] + r[3][t] * u[t], n1 = r[1][t] + r[4][t] * u[t], n2 = r[2][t] + r[5][t] * u[t];
            n0 = n0 + r[6][t] * v[t]; n1 = n1 + r[7][t] * v[t]; n2 = n2 + r[8][t] * v[t];
            const float g0 = r[9][t], g1 = r[10][t], g2 = r[11][t];
            const float dn = (g0 * e0[t] + g1 * e1[t]) + g2 * e2[t];
            const float sg = dn > 0 ? -1.0f : 1.0f;
            s0[t] = g0 * sg; s1[t] = g1 * sg; s2[t] = g2 * sg;
            const float l = sqrtf((n0 * n0 + n1 * n1) + n2 * n2);
            const float w = sg / l;
            const int flat = l <= tiny;
            x0[t] = flat ? s0[t] : n0 * w; x1[t] = flat ? s1[t] : n1 * w; x2[t] = flat ? s2[t] : n2 * w;
        }
        STORE_(gn, s0[t], 0);
        STORE_(gn ? gn + S : 0, s1[t], 0);
        STORE_(gn ? gn + 2 * S : 0, s2[t], 0);
        STORE_(nrm, x0[t], 0);
        STORE_(nrm ? nrm + S : 0, x1[t], 0);
        STORE_(nrm ? nrm + 2 * S : 0, x2[t], 0);
    }
    OUT_* depth = a->depth ? (OUT_*)a->depth + i0 : 0;
    OUT_* dist = a->distance ? (OUT_*)a->distance + i0 : 0;
    OUT_* pd = a->prev_depth ? (OUT_*)a->prev_depth + i0 : 0;
    OUT_* mo[2] = {a->motion[0] ? (OUT_*)a->motion[0] + i0 : 0, a->motion[1] ? (OUT_*)a->motion[1] + i0 : 0};
    const int need_q = depth || mo[0] || mo[1] || pd || (dist && a->ortho);
    float z[CH], qx[CH], qy[CH];
    if (need_q) {
        float P[9], pc[3];
        for (int c = 0; c < 9; ++c) P[c] = a->pm[c];
        for (int c = 0; c < 3; ++c) pc[c] = a->pc[c];
        const int ortho = a->ortho;
        float k0[CH], k1[CH], k2[CH];
        AFFINE_(P, pc, k0, k1, k2);
        for (int t = 0; t < n; ++t) {
            const float h0 = ((P[0] * e0[t] + P[1] * e1[t]) + P[2] * e2[t]) + k0[t];
            const float h1 = ((P[3] * e0[t] + P[4] * e1[t]) + P[5] * e2[t]) + k1[t];
            const float zt = ((P[6] * e0[t] + P[7] * e1[t]) + P[8] * e2[t]) + k2[t];
            z[t] = zt;
            qx[t] = ortho ? h0 : h0 / zt;
            qy[t] = ortho ? h1 : h1 / zt;
        }
        STORE_(depth, z[t], inf);
    }
    if (dist) {
        if (a->ortho) STORE_(dist, z[t], inf);
        else STORE_(dist, sqrtf((d0[t] * d0[t] + d1[t] * d1[t]) + d2[t] * d2[t]) * ti[t], inf);
    }
    for (int j = 0; j < 2; ++j) {
        OUT_* mj = mo[j];
        OUT_* pj = j == 0 ? pd : 0;
        if (!mj && !pj) continue;
        if (a->skip[j]) {
            STORE_(mj, 0, 0);
            STORE_(mj ? mj + S : 0, 0, 0);
            STORE_(pj, z[t], inf);
            continue;
        }
        float Q[9], c2[3];
        for (int c = 0; c < 9; ++c) Q[c] = a->m2[j][c];
        for (int c = 0; c < 3; ++c) c2[c] = a->c2[j][c];
        const int o2 = a->ortho2[j];
        const float pdmin = a->prev_depth_min;
        float mx[CH], my[CH], z2[CH], k0[CH], k1[CH], k2[CH];
        AFFINE_(Q, c2, k0, k1, k2);
        for (int t = 0; t < n; ++t) {
            const float h0 = ((Q[0] * e0[t] + Q[1] * e1[t]) + Q[2] * e2[t]) + k0[t];
            const float h1 = ((Q[3] * e0[t] + Q[4] * e1[t]) + Q[5] * e2[t]) + k1[t];
            const float h2 = ((Q[6] * e0[t] + Q[7] * e1[t]) + Q[8] * e2[t]) + k2[t];
            const float x = o2 ? h0 - qx[t] : h0 / h2 - qx[t];
            const float y = o2 ? h1 - qy[t] : h1 / h2 - qy[t];
            const int behind = !o2 & !(h2 > pdmin);
            mx[t] = behind ? 0.0f : x; my[t] = behind ? 0.0f : y; z2[t] = behind ? INFINITY : h2;
        }
        STORE_(mj, mx[t], 0);
        STORE_(mj ? mj + S : 0, my[t], 0);
        STORE_(pj, z2[t], inf);
    }
    const int32_t* ri = (const int32_t*)r[12];
    const int32_t* rl = (const int32_t*)r[13];
    int32_t ib[CH] __attribute__((aligned(64)));
    if (a->object_id) { for (int t = 0; t < n; ++t) ib[t] = hit[t] ? ri[t] : -1; put_i32(a->object_id + i0, ib, n); }
    if (a->primitive_id) { for (int t = 0; t < n; ++t) ib[t] = hit[t] ? rl[t] : -1; put_i32(a->primitive_id + i0, ib, n); }
    OUT_* alb = a->albedo ? (OUT_*)a->albedo + i0 : 0;
    if (alb) {
        float al[3][CH];
        for (int t = 0; t < n; ++t) {
            const float* src = a->albedo_tab + 3 * (int64_t)(hit[t] ? ri[t] : 0);
            al[0][t] = src[0]; al[1][t] = src[1]; al[2][t] = src[2];
        }
        STORE_(alb, al[0][t], 0);
        STORE_(alb + S, al[1][t], 0);
        STORE_(alb + 2 * S, al[2][t], 0);
    }
    OUT_* bary = a->bary ? (OUT_*)a->bary + i0 : 0;
    STORE_(bary, u[t], 0);
    STORE_(bary ? bary + S : 0, v[t], 0);
}
#undef STORE_
#undef AFFINE_
#undef ORIGIN_

void SUF(gbuffer)(const Args* restrict a) {
    for (int64_t i0 = 0; i0 < a->m; i0 += CH) {
        const int n = (int)(a->m - i0 < CH ? a->m - i0 : CH);
        int moving = 0;
        if (a->owner) for (int t = 0; t < n; ++t) moving |= a->owner[i0 + t] >= 0;
        if (!moving) { SUF(block)(a, i0, n); continue; }
        for (int t = 0; t < n; ++t) SUF(ray)(a, i0 + t);  /* a block with moving hits: ray by ray */
    }
#if TC_ISA >= TC_ISA_AVX2
    _mm_sfence();  /* the streaming stores are visible before the caller reads the layers */
#endif
}

void SUF(gbuffer_rays)(const Args* restrict a) {  /* the ray-by-ray path alone (tests) */
    for (int64_t i = 0; i < a->m; ++i) SUF(ray)(a, i);
}

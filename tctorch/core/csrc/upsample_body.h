/* The joint bilateral upsampling kernel of reproject.h, included once per float type (see there for
   the macros); the torch reference is tctorch/techniques/upsample.py (joint_bilateral_upsample).

   Each full-resolution pixel (I, J) reads its k x k nearest low-resolution samples: along y the
   first is (I + pad_y) / f + start_y, the pixel's phase my = (I + pad_y) % f and its distance to
   tap ty is dist_y[my k + ty] low-resolution pixels (the same for x). The log weight of a tap is
   -(dist_y^2) / (2 sigma^2) - (dist_x^2) / (2 sigma^2) (each term in T_: the torch path rounds their
   sum once), plus (n_q . n_p) / sigma_normal (a_n) and -((z_q / z_p - 1)^2) / (2 sigma_depth^2)
   (c_d), clamped to [-log_range, 0], less the pixel's best tap of its own class (whose weight is
   then exactly 1) and clamped to [log_floor, 0]; taps of another class (object id, hit /
   background, outside the image) weigh 0. A pixel with no tap of its class takes the spatial
   weights of the taps inside the image. Finite samples only (a band that meets another reports
   it, and the Python side uses the torch path).

   No gathers: the k low-resolution rows a full-resolution row reads are first expanded to the
   full-resolution width (entry u holds low-resolution column u / f + start_x of the padded
   position u = J + pad_x), so tap tx of pixel J is entry J + pad_x + f tx, a contiguous load;
   an expanded row serves the f full-resolution rows that read it. The rest runs in chunks of
   CH pixels, stage by stage, in short loops the compiler vectorizes (the float32 exp is EXPV_,
   a polynomial that vectorizes). */

typedef struct {
    int64_t h, w, H, W, C, f, k;
    int64_t pad_y, start_y, pad_x, start_x;
    const T_* low;                    /* (C, h, w) */
    const uint8_t* lhit;              /* (h, w) low-resolution guides: hit, depth, normal (3), object id */
    const T_ *lz, *ln; const int32_t* lid;
    const uint8_t* hhit;              /* (H, W) full-resolution guides: hit, depth, normal (3), object id */
    const T_ *hz, *hn; const int32_t* hid;
    const double *dist_y, *dist_x;    /* (f, k) each: signed distance from block pixel m to tap t */
    double sigma;                     /* sigma_spatial, low-resolution pixels */
    T_ a_n, c_d, log_floor, log_range;
    T_* out;                          /* (C, H, W) */
} SUF(JbuArgs);

#ifndef JBU_TAPS_MAX
#define JBU_TAPS_MAX 8 /* k at most (tctorch.core.kernels.JBU_TAPS_MAX) */
#define JBU_OUTSIDE (-2) /* the class of the padding beyond the image: matches no pixel */
#endif

/* the expanded low-resolution row qy (see above): planes z, n0, n1, n2, class, then the C values,
   each of length L; the guides as the torch path makes them (_guides: a depth that is not finite
   and positive is 0, a normal component that is not finite is 0, the class is the object id (or
   0) at hits, -1 at background, JBU_OUTSIDE beyond the image). Returns 1 when a value of the row
   is not finite, else 0. */
static int SUF(jbu_expand)(const SUF(JbuArgs)* restrict a, int64_t qy, int64_t L, T_* restrict ex) {
    const int64_t h = a->h, w = a->w, f = a->f, hw = h * w;
    const int rin = qy >= 0 && qy < h;
    const int np = 5 + (int)a->C;
    int bad = 0;
    for (int plane = 0; plane < np; plane++) {
        T_* restrict e = ex + plane * L;
        const int on = plane == 0 ? a->lz != 0 : (plane <= 3 ? a->ln != 0 : 1);
        const T_ fill = plane == 4 ? (T_)JBU_OUTSIDE : 0;
        if (!rin || !on) {
            for (int64_t u = 0; u < L; u++) e[u] = fill;
            continue;
        }
        const int64_t base = qy * w;
        for (int64_t u0 = 0, col = a->start_x; u0 < L; u0 += f, col++) {
            T_ v = fill;
            if (col >= 0 && col < w) {
                const int64_t q = base + col;
                if (plane == 0) {
                    v = a->lz[q];
                    v = (FABS_(v) <= MAXV_ && v > 0) ? v : 0;
                } else if (plane <= 3) {
                    v = a->ln[(plane - 1) * hw + q];
                    v = FABS_(v) <= MAXV_ ? v : 0;
                } else if (plane == 4) {
                    v = a->lhit[q] ? (a->lid ? (T_)(a->lid[q] > 0 ? a->lid[q] : 0) : 0) : (T_)-1;
                } else {
                    v = a->low[(plane - 5) * hw + q];
                    bad |= !(FABS_(v) <= MAXV_);
                }
            }
            int64_t u1 = u0 + f < L ? u0 + f : L;
            for (int64_t u = u0; u < u1; u++) e[u] = v;
        }
    }
    return bad;
}

/* full-resolution rows [r0, r1); returns 0, 1 when a sample it read is not finite (the rows are
   then incomplete: the caller uses the torch path, which keeps such samples where they are) or
   -1 when its buffers could not be allocated */
int SUF(jbu)(const SUF(JbuArgs)* restrict a, int64_t r0, int64_t r1) {
    const int64_t H = a->H, W = a->W, C = a->C, f = a->f, k = a->k;
    const int64_t HW = H * W;
    const T_ a_n = a->a_n, c_d = a->c_d, lfloor = a->log_floor, lrange = a->log_range;
    const T_ ninf = -(T_)INFINITY, outside = JBU_OUTSIDE;
    const double s2 = 2 * a->sigma * a->sigma;
    const int64_t L = W + a->pad_x + f * k, np = 5 + C;
    /* k + 1 expanded rows (a ring keyed by the low-resolution row) and the x spatial terms */
    T_* buf = (T_*)malloc(sizeof(T_) * (size_t)((k + 1) * np * L + k * W));
    if (!buf) return -1;
    int64_t ring_row[JBU_TAPS_MAX + 1];
    for (int64_t i = 0; i <= k; i++) ring_row[i] = INT64_MIN;
    T_* lsx = buf + (k + 1) * np * L;
    for (int64_t tx = 0; tx < k; tx++)
        for (int64_t J = 0, m = a->pad_x % f; J < W; J++) {
            double d = a->dist_x[m * k + tx];
            lsx[tx * W + J] = (T_)(-(d * d) / s2);
            if (++m == f) m = 0;
        }
    T_ lw[JBU_TAPS_MAX * JBU_TAPS_MAX][CH];
    T_ cp[CH], izp[CH], n0[CH], n1[CH], n2[CH], best[CH], den[CH], acc[CH];
    const T_* rows[JBU_TAPS_MAX];
    for (int64_t I = r0; I < r1; I++) {
        const int64_t uy = I + a->pad_y, my = uy % f, qy0 = uy / f + a->start_y;
        T_ lsy[JBU_TAPS_MAX];
        for (int64_t ty = 0; ty < k; ty++) {
            double d = a->dist_y[my * k + ty];
            lsy[ty] = (T_)(-(d * d) / s2);
            const int64_t qy = qy0 + ty;
            int64_t slot = ((qy % (k + 1)) + (k + 1)) % (k + 1);
            T_* ex = buf + slot * np * L;
            if (ring_row[slot] != qy) {
                if (SUF(jbu_expand)(a, qy, L, ex)) { free(buf); return 1; }
                ring_row[slot] = qy;
            }
            rows[ty] = ex + a->pad_x;  /* entry J + f tx of rows[ty] is tap (ty, tx) of pixel J */
        }
        const int64_t p0 = I * W;
        for (int64_t J0 = 0; J0 < W; J0 += CH) {
            const int n = (int)(W - J0 < CH ? W - J0 : CH);
            /* the pixels' guides, as the torch path makes them (_high_planes) */
            const uint8_t* restrict hit = a->hhit + p0 + J0;
            if (a->hid) {
                const int32_t* restrict id = a->hid + p0 + J0;
                for (int j = 0; j < n; j++) cp[j] = hit[j] ? (T_)(id[j] > 0 ? id[j] : 0) : (T_)-1;
            } else {
                for (int j = 0; j < n; j++) cp[j] = hit[j] ? (T_)0 : (T_)-1;
            }
            if (a->hz) {
                const T_* restrict z = a->hz + p0 + J0;
                for (int j = 0; j < n; j++) {
                    T_ v = (T_)1 / z[j];
                    izp[j] = (v == v && v <= MAXV_ && v >= 0) ? v : 0;
                }
            }
            if (a->hn) {
                const T_* restrict x0 = a->hn + p0 + J0;
                const T_* restrict x1 = x0 + HW;
                const T_* restrict x2 = x1 + HW;
                for (int j = 0; j < n; j++) {
                    n0[j] = FABS_(x0[j]) <= MAXV_ ? x0[j] : 0;
                    n1[j] = FABS_(x1[j]) <= MAXV_ ? x1[j] : 0;
                    n2[j] = FABS_(x2[j]) <= MAXV_ ? x2[j] : 0;
                }
            }
            for (int j = 0; j < n; j++) best[j] = ninf;
            for (int64_t ty = 0; ty < k; ty++) {
                for (int64_t tx = 0; tx < k; tx++) {
                    const int64_t o = J0 + f * tx;
                    const T_* restrict ez = rows[ty] + o;
                    const T_* restrict e0 = ez + L;
                    const T_* restrict e1 = e0 + L;
                    const T_* restrict e2 = e1 + L;
                    const T_* restrict ec = e2 + L;
                    const T_* restrict sx = lsx + tx * W + J0;
                    const T_ sy = lsy[ty];
                    T_* restrict l = lw[ty * k + tx];
                    for (int j = 0; j < n; j++) l[j] = sy + sx[j];
                    if (a->ln)
                        for (int j = 0; j < n; j++) {
                            T_ v = l[j] + a_n * e0[j] * n0[j];
                            v = v + a_n * e1[j] * n1[j];
                            l[j] = v + a_n * e2[j] * n2[j];
                        }
                    if (a->lz)
                        for (int j = 0; j < n; j++) {
                            T_ r = ez[j] * izp[j] - 1;
                            l[j] = l[j] + c_d * r * r;
                        }
                    for (int j = 0; j < n; j++) {
                        T_ v = l[j] < -lrange ? -lrange : l[j];
                        v = ec[j] == cp[j] ? v : ninf;
                        l[j] = v;
                        best[j] = v > best[j] ? v : best[j];
                    }
                }
            }
            const int64_t K = k * k;
            int lonely = 0;
            for (int j = 0; j < n; j++) { den[j] = 0; lonely |= !(best[j] > ninf); }
            for (int64_t t = 0; t < K; t++) {
                T_* restrict l = lw[t];
                for (int j = 0; j < n; j++) {
                    T_ b = best[j] > ninf ? best[j] : 0;
                    T_ e = l[j] - b;
                    e = e < lfloor ? lfloor : (e > 0 ? 0 : e);
                    T_ x = EXPV_(e);
                    x = l[j] > ninf ? x : 0;
                    l[j] = x;
                    den[j] += x;
                }
            }
            if (lonely)
                for (int j = 0; j < n; j++) {
                    if (best[j] > ninf) continue;
                    /* no sample of the pixel's class: the spatial weights of the samples inside */
                    den[j] = 0;
                    for (int64_t ty = 0; ty < k; ty++)
                        for (int64_t tx = 0; tx < k; tx++) {
                            T_ cq = rows[ty][4 * L + J0 + f * tx + j];
                            T_ x = cq != outside ? EXP_(lsy[ty] + lsx[tx * W + J0 + j]) : 0;
                            lw[ty * k + tx][j] = x;
                            den[j] += x;
                        }
                }
            for (int64_t c = 0; c < C; c++) {
                T_* restrict o = a->out + c * HW + p0 + J0;
                for (int j = 0; j < n; j++) acc[j] = 0;
                for (int64_t ty = 0; ty < k; ty++)
                    for (int64_t tx = 0; tx < k; tx++) {
                        const T_* restrict l = lw[ty * k + tx];
                        const T_* restrict v = rows[ty] + (5 + c) * L + J0 + f * tx;
                        for (int j = 0; j < n; j++) acc[j] += l[j] * v[j];
                    }
                for (int j = 0; j < n; j++) o[j] = acc[j] / den[j];
            }
        }
    }
    free(buf);
    return 0;
}

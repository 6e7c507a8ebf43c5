/* The NCC search of raymvs_cli/models/photo_search.py (ncc_profile_dense) as one C loop.

   For every reference pixel to score and every depth offset t: each pixel q of its window,
   lifted to its own depth d(q) + t span(q), is projected into each source (q = rays d + b,
   homogeneous, with grid_sample's coordinates folded in); the source's grey level there is
   read bilinearly (zeros outside); the window sums of that level, its square and its product
   with the reference give the NCC of each source; the score is the mean of the `top` best.

   The same arithmetic as the eager PyTorch loop (to float rounding: no fused multiply-adds,
   the window sums added in the same order), but a band of rows at a time with its warps,
   sums and scores in the CPU's cache, in one pass per band and offset instead of a pass over
   memory per tensor operation. Threads take bands in turn. Returns 0, -1 on bad arguments,
   -2 when memory runs out. */
#include <stdint.h>

#include "grid_sample.h"
#include "parallel.h"

typedef struct {
    const float *ref, *src, *rays, *b, *depth, *span, *inv_count, *mean_r, *std_r, *offsets;
    const uint8_t *valid;
    float *scores;
    int S, H, W, r, top, n, band_rows, nbands;
    float min_var;
    int next; /* the next band to take (shared by the threads) */
    int failed;
} ncc_job_t;

/* One row of a band warped into a source at depth offset t: the source's grey level there
   (grid_sample.h), its square, its product with the reference; seen: whether the point
   projects inside the source, in front of it. */
static void warp_row(const ncc_job_t *j, const float *img, const float *rx, const float *ry,
                     const float *rz, float bx, float by, float bz, size_t row, int w, float t,
                     float *o0, float *o1, float *o2, uint8_t *seen) {
    const int H = j->H, W = j->W;
    const float *depth = j->depth + row, *span = j->span + row, *ref = j->ref + row;
    for (int x = 0; x < w; x++) {
        const float d = depth[x], sp = span[x];
        const float qx = (rx[x] * d + bx) + (rx[x] * sp) * t;
        const float qy = (ry[x] * d + by) + (ry[x] * sp) * t;
        const float qz = (rz[x] * d + bz) + (rz[x] * sp) * t;
        const float zc = qz > 1e-6f ? qz : 1e-6f;
        const float gx = qx / zc - 1.0f, gy = qy / zc - 1.0f;
        const float val = grid_sample(img, H, W, gx, gy);
        o0[x] = val;
        o1[x] = val * val;
        o2[x] = val * ref[x];
        seen[x] = (gx >= -1.0f) & (gx <= 1.0f) & (gy >= -1.0f) & (gy <= 1.0f) & (qz > 0.0f);
    }
}

static void *ncc_worker(void *arg) {
    ncc_job_t *j = (ncc_job_t *)arg;
    const int S = j->S, H = j->H, W = j->W, r = j->r, k = 2 * r + 1, R = j->band_rows;
    const size_t pmax = (size_t)(R + 4 * r) * (W + 2 * r);  /* a padded band's pixels */
    const size_t smax = (size_t)(R + 4 * r) * W;             /* its horizontal sums */
    float *pad = malloc(sizeof(float) * S * 3 * pmax);       /* warped, squared, times ref */
    float *hs = malloc(sizeof(float) * S * 3 * smax);
    float *st = malloc(sizeof(float) * 3 * W);               /* one row's window means */
    float *ncc = malloc(sizeof(float) * S * W);              /* one row's scores per source */
    uint8_t *seen = malloc((size_t)S * R * W), *seenrow = malloc((size_t)W);
    if (!pad || !hs || !st || !ncc || !seen || !seenrow) {
        j->failed = 1;
        free(pad), free(hs), free(st), free(ncc), free(seen), free(seenrow);
        return 0;
    }
    for (;;) {
        const int band = take_piece(&j->next);
        if (band >= j->nbands) break;
        const int y0 = band * R, y1 = y0 + R < H ? y0 + R : H;
        int x0 = W, x1 = -1;  /* the columns of the band's pixels to score */
        for (int y = y0; y < y1; y++)
            for (int x = 0; x < W; x++)
                if (j->valid[(size_t)y * W + x]) {
                    if (x < x0) x0 = x;
                    if (x > x1) x1 = x;
                }
        if (x1 < 0) continue;
        x1 += 1;
        /* the band with the windows' halo, cropped to the image; zero-padded by r around */
        const int ya = y0 - r < 0 ? 0 : y0 - r, yb = y1 + r > H ? H : y1 + r;
        const int xa = x0 - r < 0 ? 0 : x0 - r, xb = x1 + r > W ? W : x1 + r;
        const int h = yb - ya, w = xb - xa, hi = y1 - y0, wi = x1 - x0;
        const int ph = h + 2 * r, pw = w + 2 * r, iy = y0 - ya, ix = x0 - xa;
        const size_t pplane = (size_t)ph * pw, hplane = (size_t)ph * wi;
        memset(pad, 0, sizeof(float) * S * 3 * pplane);
        for (int kk = 0; kk < j->n; kk++) {
            const float t = j->offsets[kk];
            for (int s = 0; s < S; s++) {
                const size_t HW = (size_t)H * W;
                const float *rx = j->rays + (size_t)s * 3 * HW, *ry = rx + HW, *rz = ry + HW;
                const float bx = j->b[3 * s], by = j->b[3 * s + 1], bz = j->b[3 * s + 2];
                const float *img = padded_image(j->src, s, H, W);
                float *p0 = pad + (size_t)s * 3 * pplane, *p1 = p0 + pplane, *p2 = p1 + pplane;
                for (int y = 0; y < h; y++) {
                    const size_t row = (size_t)(ya + y) * W + xa;
                    float *o0 = p0 + (size_t)(y + r) * pw + r, *o1 = p1 + (o0 - p0);
                    float *o2 = p2 + (o0 - p0);
                    warp_row(j, img, rx + row, ry + row, rz + row, bx, by, bz, row, w, t, o0, o1,
                             o2, seenrow);
                    const int yi = y - iy;
                    if (yi >= 0 && yi < hi)
                        memcpy(seen + ((size_t)s * hi + yi) * wi, seenrow + ix, wi);
                }
            }
            /* horizontal window sums of every padded row over the inner columns */
            for (int c = 0; c < S * 3; c++) {
                for (int y = 0; y < ph; y++) {
                    const float *pr = pad + (size_t)c * pplane + (size_t)y * pw + ix;
                    float *orow = hs + (size_t)c * hplane + (size_t)y * wi;
                    for (int x = 0; x < wi; x++) orow[x] = pr[x] + pr[x + 1];
                    for (int q = 2; q < k; q++)
                        for (int x = 0; x < wi; x++) orow[x] += pr[x + q];
                }
            }
            /* per inner row: vertical sums, the NCC of each source, the mean of the best */
            for (int y = 0; y < hi; y++) {
                const size_t irow = (size_t)(y0 + y) * W + x0;
                const float *inv = j->inv_count + irow, *mr = j->mean_r + irow;
                const float *sr = j->std_r + irow;
                for (int s = 0; s < S; s++) {
                    for (int c = 0; c < 3; c++) {
                        const float *col = hs + (size_t)(s * 3 + c) * hplane + (size_t)(iy + y) * wi;
                        float *o = st + (size_t)c * wi;
                        for (int x = 0; x < wi; x++) o[x] = col[x] + col[wi + x];
                        for (int q = 2; q < k; q++)
                            for (int x = 0; x < wi; x++) o[x] += col[(size_t)q * wi + x];
                        for (int x = 0; x < wi; x++) o[x] *= inv[x];
                    }
                    const uint8_t *sn = seen + ((size_t)s * hi + y) * wi;
                    float *ns = ncc + (size_t)s * wi;
                    for (int x = 0; x < wi; x++) {
                        const float mw = st[x];
                        float var = st[wi + x] - mw * mw;
                        var = var > 0.0f ? var : 0.0f;
                        float den = sr[x] * sqrtf(var);
                        den = den > 1e-6f ? den : 1e-6f;
                        const float v = (st[2 * wi + x] - mw * mr[x]) / den;
                        ns[x] = (sn[x] & (var > j->min_var)) ? v : -1.0f;
                    }
                }
                float *out = j->scores + (size_t)kk * H * W + irow;
                if (j->top >= S) {
                    for (int x = 0; x < wi; x++) out[x] = ncc[x];
                    for (int s = 1; s < S; s++)
                        for (int x = 0; x < wi; x++) out[x] += ncc[(size_t)s * wi + x];
                    for (int x = 0; x < wi; x++) out[x] /= (float)S;
                } else if (j->top == 2) {  /* running max and second max */
                    float *second = st;  /* the window means are used up */
                    const float *a = ncc, *b2 = ncc + wi;
                    for (int x = 0; x < wi; x++) {
                        out[x] = a[x] > b2[x] ? a[x] : b2[x];
                        second[x] = a[x] > b2[x] ? b2[x] : a[x];
                    }
                    for (int s = 2; s < S; s++) {
                        const float *v = ncc + (size_t)s * wi;
                        for (int x = 0; x < wi; x++) {
                            const float lo = out[x] < v[x] ? out[x] : v[x];
                            second[x] = second[x] > lo ? second[x] : lo;
                            out[x] = out[x] > v[x] ? out[x] : v[x];
                        }
                    }
                    for (int x = 0; x < wi; x++) out[x] = (out[x] + second[x]) * 0.5f;
                } else {  /* the mean of the top best: insertion sort of each pixel's scores */
                    for (int x = 0; x < wi; x++) {
                        float v[64];
                        for (int s = 0; s < S; s++) {
                            float e = ncc[(size_t)s * wi + x];
                            int c = s - 1;
                            while (c >= 0 && v[c] < e) v[c + 1] = v[c], c--;
                            v[c + 1] = e;
                        }
                        float acc = 0.0f;
                        for (int s = 0; s < j->top; s++) acc += v[s];
                        out[x] = acc / (float)j->top;
                    }
                }
            }
        }
    }
    free(pad), free(hs), free(st), free(ncc), free(seen), free(seenrow);
    return 0;
}

int raymvs_ncc_profile(const float *ref, const float *src, const float *rays, const float *b,
                const float *depth, const float *span, const uint8_t *valid,
                const float *inv_count, const float *mean_r, const float *std_r,
                const float *offsets, int n, float *scores, int S, int H, int W, int radius,
                int top, float min_var, int band_rows, int threads) {
    if (S < 1 || S > 64 || band_rows < 1 || radius < 1 || top < 1) return -1;
    float *padded = pad_images(src, S, H, W);
    if (!padded) return -2;
    ncc_job_t j = {ref, padded, rays, b, depth, span, inv_count, mean_r, std_r, offsets, valid,
                   scores, S, H, W, radius, top, n, band_rows, (H + band_rows - 1) / band_rows,
                   min_var, 0, 0};
    run_workers(ncc_worker, &j, threads);
    free(padded);
    return j.failed ? -2 : 0;
}

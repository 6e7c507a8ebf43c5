/* The variance cost volume of raymvs_cli/models/cost_volume.py (CostVolume) as one C loop.

   For every depth plane d and reference pixel p = (x, y): each source's features at the
   homography warp of p, A p d + b (homogeneous source pixels), read bilinearly (zeros outside;
   a source counts where the point is in front of it and inside its image, within half a pixel
   of the border, as geometry.homography_warp and in_image), and the variance of the
   reference's and the counted sources' features, clamped at 0.

   Features are channels-last, (h, w, C) per view: the C channels of a bilinear corner are one
   contiguous read. The volume is written channels-last, (D, h, w, C), the layout the 3D U-Net's
   convolutions take on the CPU. Threads take planes in turn. Returns 0, or -1 on bad
   arguments. */
#include <math.h>
#include <stddef.h>

#include "parallel.h"

#define MAX_CHANNELS 256

typedef struct {
    const float *ref, *src, *A, *b, *planes;
    float *out;
    int S, C, D, h, w, hs, ws;
    int next; /* the next plane to take (shared by the threads) */
} volume_job_t;

static void *volume_worker(void *arg) {
    volume_job_t *j = (volume_job_t *)arg;
    const int C = j->C, h = j->h, w = j->w, hs = j->hs, ws = j->ws, S = j->S;
    const float umax = ws - 0.5f, vmax = hs - 0.5f;
    float sum[MAX_CHANNELS], sq[MAX_CHANNELS];
    for (;;) {
        const int d = take_piece(&j->next);
        if (d >= j->D) break;
        const float depth = j->planes[d];
        for (int y = 0; y < h; y++) {
            for (int x = 0; x < w; x++) {
                const float *r = j->ref + ((size_t)y * w + x) * C;
                for (int c = 0; c < C; c++) sum[c] = r[c], sq[c] = r[c] * r[c];
                float count = 1.0f;
                for (int s = 0; s < S; s++) {
                    const float *A = j->A + 9 * s, *b = j->b + 3 * s;
                    const float px = (A[0] * x + A[1] * y + A[2]) * depth + b[0];
                    const float py = (A[3] * x + A[4] * y + A[5]) * depth + b[1];
                    const float pz = (A[6] * x + A[7] * y + A[8]) * depth + b[2];
                    if (!(pz > 1e-6f)) continue;
                    const float u = px / pz, v = py / pz;
                    if (!(u >= -0.5f && u <= umax && v >= -0.5f && v <= vmax)) continue;
                    count += 1.0f;
                    const float fu = floorf(u), fv = floorf(v);
                    const int x0 = (int)fu, y0 = (int)fv, x1 = x0 + 1, y1 = y0 + 1;
                    const float ex = u - fu, ey = v - fv, cx = 1.0f - ex, cy = 1.0f - ey;
                    /* corners outside the image weigh nothing; their index is clamped */
                    const float w00 = (x0 >= 0 && y0 >= 0) ? cx * cy : 0.0f;
                    const float w01 = (x1 < ws && y0 >= 0) ? ex * cy : 0.0f;
                    const float w10 = (x0 >= 0 && y1 < hs) ? cx * ey : 0.0f;
                    const float w11 = (x1 < ws && y1 < hs) ? ex * ey : 0.0f;
                    const int cx0 = x0 < 0 ? 0 : x0, cy0 = y0 < 0 ? 0 : y0;
                    const int cx1 = x1 >= ws ? ws - 1 : x1, cy1 = y1 >= hs ? hs - 1 : y1;
                    const float *img = j->src + (size_t)s * hs * ws * C;
                    const float *p00 = img + ((size_t)cy0 * ws + cx0) * C;
                    const float *p01 = img + ((size_t)cy0 * ws + cx1) * C;
                    const float *p10 = img + ((size_t)cy1 * ws + cx0) * C;
                    const float *p11 = img + ((size_t)cy1 * ws + cx1) * C;
                    for (int c = 0; c < C; c++) {
                        const float f = w00 * p00[c] + w01 * p01[c] + w10 * p10[c] + w11 * p11[c];
                        sum[c] += f, sq[c] += f * f;
                    }
                }
                float *o = j->out + (((size_t)d * h + y) * w + x) * C;
                for (int c = 0; c < C; c++) {
                    const float mean = sum[c] / count, var = sq[c] / count - mean * mean;
                    o[c] = var > 0.0f ? var : 0.0f;
                }
            }
        }
    }
    return 0;
}

int raymvs_cost_volume(const float *ref, const float *src, const float *A, const float *b,
                       const float *planes, float *out, int S, int C, int D, int h, int w,
                       int hs, int ws, int threads) {
    if (C < 1 || C > MAX_CHANNELS || S < 0 || D < 1 || h < 1 || w < 1) return -1;
    volume_job_t j = {ref, src, A, b, planes, out, S, C, D, h, w, hs, ws, 0};
    run_workers(volume_worker, &j, threads);
    return 0;
}

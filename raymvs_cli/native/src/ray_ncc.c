/* The NCC of the ray samples of raymvs_cli/models/ray_ncc.py (ray_ncc) as one C loop.

   For every ray r (a reference window of P pixels around it, given as pixel coordinates, with
   its grey levels already centred on their mean), every sample depth d_k on it and every
   source s: the window lifted to d_k (fronto-parallel) is projected into the source
   (q = A p d + b, homogeneous, grid_sample's coordinates folded into A and b); the source's grey
   levels there, read bilinearly (zeros outside); their NCC with the reference window, clamped
   to [-1, 1]; -1 where a corner of the window falls behind or outside the source, or either
   window is flat. The sample's score is the mean of the `top` best sources.

   The same arithmetic as the PyTorch code (to float rounding: no fused multiply-adds, the
   window's sums added in the same order), one ray at a time in the CPU's cache. Threads take
   blocks of rays in turn. Returns 0, -1 on bad arguments, -2 when memory runs out. */

#include "grid_sample.h"
#include "parallel.h"

#define MAX_SOURCES 64
#define MAX_WINDOW 1024
#define RAYS_PER_BLOCK 64

typedef struct {
    const float *src, *A, *b, *pix, *depths, *ref, *ref_std;
    float *out;
    int S, H, W, K, R, P, top;
    int corners[4];
    float min_std;
    int next; /* the next block of rays to take (shared by the threads) */
} ray_job_t;

static void *ray_worker(void *arg) {
    ray_job_t *j = (ray_job_t *)arg;
    const int S = j->S, H = j->H, W = j->W, K = j->K, R = j->R, P = j->P;
    float rays[3 * MAX_WINDOW], vals[MAX_WINDOW], gx[MAX_WINDOW], gy[MAX_WINDOW];
    float scores[MAX_SOURCES];
    const float inv_p = 1.0f / (float)P;
    for (;;) {
        const int block = take_piece(&j->next);
        const int r0 = block * RAYS_PER_BLOCK;
        if (r0 >= R) break;
        const int r1 = r0 + RAYS_PER_BLOCK < R ? r0 + RAYS_PER_BLOCK : R;
        for (int r = r0; r < r1; r++) {
            const float *pix = j->pix + (size_t)r * P * 2, *ref = j->ref + (size_t)r * P;
            const float ref_std = j->ref_std[r];
            for (int k = 0; k < K; k++) {
                const float d = j->depths[(size_t)k * R + r];
                for (int s = 0; s < S; s++) {
                    const float *A = j->A + 9 * s, *b = j->b + 3 * s;
                    const float *img = padded_image(j->src, s, H, W);
                    /* projections per unit depth (the same at every sample: recomputed, as
                       cheap as a read) and at d */
                    for (int p = 0; p < P; p++) {
                        const float u = pix[2 * p], v = pix[2 * p + 1];
                        rays[3 * p] = A[0] * u + A[1] * v + A[2];
                        rays[3 * p + 1] = A[3] * u + A[4] * v + A[5];
                        rays[3 * p + 2] = A[6] * u + A[7] * v + A[8];
                    }
                    int inside = 1;
                    for (int p = 0; p < P; p++) {
                        const float qx = rays[3 * p] * d + b[0], qy = rays[3 * p + 1] * d + b[1];
                        const float qz = rays[3 * p + 2] * d + b[2];
                        const float zc = qz > 1e-6f ? qz : 1e-6f;
                        gx[p] = qx / zc, gy[p] = qy / zc;
                        vals[p] = qz;
                    }
                    for (int c = 0; c < 4; c++) {
                        const int p = j->corners[c];
                        inside &= vals[p] > 1e-6f && fabsf(gx[p]) <= 1.0f && fabsf(gy[p]) <= 1.0f;
                    }
                    for (int p = 0; p < P; p++) vals[p] = grid_sample(img, H, W, gx[p], gy[p]);
                    float sum = 0.0f, sq = 0.0f, cov = 0.0f;
                    for (int p = 0; p < P; p++) sum += vals[p];
                    for (int p = 0; p < P; p++) sq += vals[p] * vals[p];
                    for (int p = 0; p < P; p++) cov += vals[p] * ref[p];
                    const float mean = sum * inv_p;
                    float var = sq * inv_p - mean * mean;
                    var = var > 0.0f ? var : 0.0f;
                    const float src_std = sqrtf(var);
                    float den = src_std * ref_std;
                    den = den > 1e-6f ? den : 1e-6f;
                    float ncc = (cov * inv_p) / den;
                    ncc = ncc < -1.0f ? -1.0f : (ncc > 1.0f ? 1.0f : ncc);
                    const int ok = inside && src_std > 0.5f * j->min_std && ref_std > j->min_std;
                    scores[s] = ok ? ncc : -1.0f;
                }
                /* the mean of the top best sources (all of them when top >= S) */
                const int top = j->top < S ? j->top : S;
                for (int a = 1; a < S && top < S; a++) {  /* descending insertion sort */
                    const float v = scores[a];
                    int c = a - 1;
                    while (c >= 0 && scores[c] < v) scores[c + 1] = scores[c], c--;
                    scores[c + 1] = v;
                }
                float acc = 0.0f;
                for (int s = 0; s < top; s++) acc += scores[s];
                j->out[(size_t)k * R + r] = acc / (float)top;
            }
        }
    }
    return 0;
}

int raymvs_ray_ncc(const float *src, const float *A, const float *b, const float *pix,
                   const float *depths, const float *ref, const float *ref_std, float *out,
                   int S, int H, int W, int K, int R, int P, int c0, int c1, int c2, int c3,
                   int top, float min_std, int threads) {
    if (S < 1 || S > MAX_SOURCES || P < 1 || P > MAX_WINDOW || top < 1 || H < 1 || W < 1)
        return -1;
    float *padded = pad_images(src, S, H, W);
    if (!padded) return -2;
    ray_job_t j = {padded, A, b, pix, depths, ref, ref_std, out, S, H, W, K, R, P, top,
                   {c0, c1, c2, c3}, min_std, 0};
    run_workers(ray_worker, &j, threads);
    free(padded);
    return 0;
}

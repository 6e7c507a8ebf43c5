/* Bilinear reads of grey images as torch.nn.functional.grid_sample computes them
   (align_corners=True, zeros outside), shared by the NCC kernels.

   The image is copied once into a buffer zero-padded by 2 pixels on every side
   (pad_images); a coordinate is clamped to [-1.5, size + 0.5] pixels, where all four corners
   of any point outside lie in the zero border. So the four corners are read without a branch,
   and a row of reads vectorises. */
#ifndef RAYMVS_GRID_SAMPLE_H
#define RAYMVS_GRID_SAMPLE_H

#include <math.h>
#include <stdlib.h>
#include <string.h>

#define PAD 2

/* (n, H, W) images -> a new (n, H + 2 PAD, W + 2 PAD) zero-padded copy (free() it), or 0 */
static float *pad_images(const float *images, int n, int H, int W) {
    const size_t plane = (size_t)(H + 2 * PAD) * (W + 2 * PAD);
    float *padded = calloc((size_t)n * plane, sizeof(float));
    if (!padded) return 0;
    for (int i = 0; i < n; i++)
        for (int y = 0; y < H; y++)
            memcpy(padded + i * plane + (size_t)(y + PAD) * (W + 2 * PAD) + PAD,
                   images + ((size_t)i * H + y) * W, sizeof(float) * W);
    return padded;
}

/* the first image pixel of image i of pad_images' buffer */
static inline const float *padded_image(const float *padded, int i, int H, int W) {
    return padded + (size_t)i * (H + 2 * PAD) * (W + 2 * PAD) + PAD * (W + 2 * PAD) + PAD;
}

/* the bilinear value at grid coordinates (gx, gy) (-1 and 1: the centres of the first and
   last pixels) of an image of padded_image */
static inline float grid_sample(const float *img, int H, int W, float gx, float gy) {
    const int pw = W + 2 * PAD;
    float ix = (gx + 1.0f) * (0.5f * (W - 1)), iy = (gy + 1.0f) * (0.5f * (H - 1));
    ix = ix < -1.5f ? -1.5f : (ix > W + 0.5f ? W + 0.5f : ix);
    iy = iy < -1.5f ? -1.5f : (iy > H + 0.5f ? H + 0.5f : iy);
    const float fx = floorf(ix), fy = floorf(iy);
    const int i00 = ((int)fy) * pw + (int)fx;
    const float ex = ix - fx, ey = iy - fy, cx = fx + 1.0f - ix, cy = fy + 1.0f - iy;
    return cx * cy * img[i00] + ex * cy * img[i00 + 1] + cx * ey * img[i00 + pw] +
           ex * ey * img[i00 + pw + 1];
}

#endif

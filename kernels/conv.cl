/* 3x3 convolution, stride 1, zero padding 1, with bias and optional LeakyReLU fused
 * (docs/MODEL.md §2). Input and output in the blocked layout BLK [C/16][H+2][W+2][16] whose
 * zero border supplies the padding, so the inner loop has no bounds checks.
 *
 * The input is the channel concatenation cat(a, b) of two BLK tensors of the same size
 * (cat puts the upsampled tensor first: a = up2(...), b = the skip), read in place.
 *
 * Why it looks like this (docs/ENGINE.md, PoCL): PoCL does not vectorise the channel loop by
 * itself, so each work-item keeps NB x XT float16 accumulators = 16 NB output channels
 * x XT pixels along x; every input value is broadcast into 3 NB weight vectors per row,
 * and every weight vector is reused across XT pixels. No fma()/mad()/vloadN/vstoreN/
 * select() (out-of-line calls on this PoCL); a*b+c is fused by the compiler.
 *
 * Compile-time constants (-D):
 *   CIN_A, CIN_B  channels of a and of b (CIN_B = 0: one input)
 *   A_LANES       channels per block of a (default 16; 2: the network input, BLK_LANES)
 *   NB            16-channel output blocks per work-item
 *   XT            pixels per work-item along x
 *   LRELU         1: LeakyReLU after the bias
 *   POOL          1: also write the 2x2 average pooling of the output (docs/MODEL.md §2: the
 *                 encoder's pool follows e0.1, e1.1, e2.1) to `pooled` (BLK at H/2 x
 *                 W/2): work-item (tx, y, g) then computes rows 2y and 2y + 1 and sums
 *                 each 2x2 window in torch's avg_pool2d order (row by row, then x 1/4).
 *                 Needs XT and W even.
 *   STORE_FULL    0: with POOL, do not write the full-resolution output (e0 is read by
 *                 nothing but its pool)
 * Weights are reordered by the wrapper to [Cout/(16 NB)][CIN_A + CIN_B][3][3][16 NB]
 * (zero rows pad Cout to a multiple of 16 NB, so padded output channels stay 0), the
 * bias to [Cout padded].
 *
 * Work-item (tx, y, g) (POOL 0): pixels x = tx XT .. tx XT + XT - 1 of row y, output blocks
 * g NB .. g NB + NB - 1. When W is not a multiple of XT the last tile reads past the row
 * (into the next row or the buffer's slack, see ops.BLK_SLACK_PIXELS) and stores only
 * x < W. Work-items past the last tile or row (the grid is rounded up to the local size)
 * return at once.
 */

#define CIN (CIN_A + CIN_B)

/* Accumulate one input channel: src points at BLK(ci, y - 1, x0 - 1) of a layout with
 * `lanes` channels a block, wv at its 9 x NB weight vectors. */
#define ACCUMULATE_CHANNEL(src, wv, lanes)                                        \
    {                                                                             \
        _Pragma("unroll")                                                         \
        for (int ky = 0; ky < 3; ++ky) {                                          \
            __global const float *v = (src) + ky * wp * (lanes);                  \
            _Pragma("unroll")                                                     \
            for (int kx = 0; kx < 3; ++kx) {                                      \
                _Pragma("unroll")                                                 \
                for (int nb = 0; nb < NB; ++nb) {                                 \
                    const float16 wk = (wv)[(ky * 3 + kx) * NB + nb];             \
                    _Pragma("unroll")                                             \
                    for (int i = 0; i < XT; ++i)                                  \
                        acc[nb][i] = v[(i + kx) * (lanes)] * wk + acc[nb][i];     \
                }                                                                 \
            }                                                                     \
        }                                                                         \
    }

/* A_LANES: channels per block of input a (16, or 2 for the network input: BLK_LANES) */
#ifndef A_LANES
#define A_LANES 16
#endif

#ifndef POOL
#define POOL 0
#endif
#ifndef STORE_FULL
#define STORE_FULL 1
#endif

__kernel void conv3x3(__global const float *restrict a,      /* BLK, CIN_A channels */
                      __global const float *restrict b,      /* BLK, CIN_B channels (unused if 0) */
                      __global const float16 *restrict weight,
                      __global const float16 *restrict bias,
                      __global float16 *restrict out,        /* BLK, Cout channels */
                      __global float16 *restrict pooled,     /* BLK at H/2 x W/2 (POOL) */
                      const int H, const int W)
{
    const int x0 = get_global_id(0) * XT;
    const int g = get_global_id(2);
    /* the grid is rounded up to the fixed local size (ops.conv3x3: one compiled
     * work-group function at every image size) */
    if (x0 >= W || get_global_id(1) >= (POOL ? H / 2 : H))
        return;
    const int wp = W + 2;
    const int plane = (H + 2) * wp * 16;          /* floats per channel block */
#if POOL
    float16 pool[NB][XT / 2];
#endif

    for (int r = 0; r <= POOL; ++r) {
    const int y = POOL ? 2 * get_global_id(1) + r : get_global_id(1);
    float16 acc[NB][XT];
    _Pragma("unroll")
    for (int nb = 0; nb < NB; ++nb) {
        const float16 b0 = bias[g * NB + nb];
        _Pragma("unroll")
        for (int i = 0; i < XT; ++i)
            acc[nb][i] = b0;
    }

    __global const float16 *wg = weight + g * CIN * 9 * NB;
    /* padded row y (= image row y - 1), padded column x0 (= image column x0 - 1) */
    const int window = (y * wp + x0) * 16;
    for (int ci = 0; ci < CIN_A; ++ci) {
        __global const float *src = a + (ci / A_LANES) * (plane / 16 * A_LANES)
                                    + window / 16 * A_LANES + ci % A_LANES;
        __global const float16 *wv = wg + ci * 9 * NB;
        ACCUMULATE_CHANNEL(src, wv, A_LANES)
    }
#if CIN_B > 0
    for (int ci = 0; ci < CIN_B; ++ci) {
        __global const float *src = b + (ci >> 4) * plane + window + (ci & 15);
        __global const float16 *wv = wg + (CIN_A + ci) * 9 * NB;
        ACCUMULATE_CHANNEL(src, wv, 16)
    }
#endif

    const int row = (y + 1) * wp + x0 + 1;        /* BLK(., y, x0) / 16 within a block */
    _Pragma("unroll")
    for (int nb = 0; nb < NB; ++nb) {
        __global float16 *dst = out + (g * NB + nb) * (plane / 16) + row;
        _Pragma("unroll")
        for (int i = 0; i < XT; ++i) {
            float16 v = acc[nb][i];
#if LRELU
            v = v > 0.0f ? v : LRELU_SLOPE * v;
#endif
            acc[nb][i] = v;
            if (STORE_FULL && x0 + i < W)
                dst[i] = v;
        }
#if POOL
        _Pragma("unroll")
        for (int i = 0; i < XT / 2; ++i)
            pool[nb][i] = r == 0 ? acc[nb][2 * i] + acc[nb][2 * i + 1]
                                 : (pool[nb][i] + acc[nb][2 * i]) + acc[nb][2 * i + 1];
#endif
    }
    }

#if POOL
    const int ph = H / 2, pw = W / 2;
    const int prow = (get_global_id(1) + 1) * (pw + 2) + x0 / 2 + 1;
    _Pragma("unroll")
    for (int nb = 0; nb < NB; ++nb) {
        __global float16 *dst = pooled + (g * NB + nb) * (ph + 2) * (pw + 2) + prow;
        _Pragma("unroll")
        for (int i = 0; i < XT / 2; ++i)
            if (x0 + 2 * i < W)
                dst[i] = pool[nb][i] * 0.25f;
    }
#endif
}

/* 3x3 convolution, stride 1, zero padding 1, with bias and optional LeakyReLU fused
 * (MODEL.md §2). Input and output in the blocked layout BLK [C/16][H+2][W+2][16] whose
 * zero border supplies the padding, so the inner loop has no bounds checks.
 *
 * The input is the channel concatenation cat(a, b) of two BLK tensors of the same size
 * (cat puts the upsampled tensor first: a = up2(...), b = the skip), read in place.
 *
 * Why it looks like this (docs/POCL.md): PoCL does not vectorise the channel loop by
 * itself, so each work-item keeps NB x XT float16 accumulators = 16 NB output channels
 * x XT pixels along x; every input value is broadcast into 3 NB weight vectors per row,
 * and every weight vector is reused across XT pixels. No fma()/mad()/vloadN/vstoreN/
 * select() (out-of-line calls on this PoCL); a*b+c is fused by the compiler.
 *
 * Compile-time constants (-D):
 *   CIN_A, CIN_B  channels of a and of b (CIN_B = 0: one input)
 *   NB            16-channel output blocks per work-item
 *   XT            pixels per work-item along x
 *   LRELU         1: LeakyReLU after the bias
 * Weights are reordered by the wrapper to [Cout/(16 NB)][CIN_A + CIN_B][3][3][16 NB]
 * (zero rows pad Cout to a multiple of 16 NB, so padded output channels stay 0), the
 * bias to [Cout padded].
 *
 * Work-item (tx, y, g): pixels x = tx XT .. tx XT + XT - 1 of row y, output blocks
 * g NB .. g NB + NB - 1. When W is not a multiple of XT the last tile reads past the row
 * (into the next row or the buffer's slack, see ops.BLK_SLACK_PIXELS) and stores only
 * x < W.
 */

#define CIN (CIN_A + CIN_B)

/* Accumulate one input channel: src points at BLK(ci, y - 1, x0 - 1), wv at its
 * 9 x NB weight vectors. */
#define ACCUMULATE_CHANNEL(src, wv)                                               \
    {                                                                             \
        _Pragma("unroll")                                                         \
        for (int ky = 0; ky < 3; ++ky) {                                          \
            __global const float *v = (src) + ky * wp * 16;                       \
            _Pragma("unroll")                                                     \
            for (int kx = 0; kx < 3; ++kx) {                                      \
                _Pragma("unroll")                                                 \
                for (int nb = 0; nb < NB; ++nb) {                                 \
                    const float16 wk = (wv)[(ky * 3 + kx) * NB + nb];             \
                    _Pragma("unroll")                                             \
                    for (int i = 0; i < XT; ++i)                                  \
                        acc[nb][i] = v[(i + kx) * 16] * wk + acc[nb][i];          \
                }                                                                 \
            }                                                                     \
        }                                                                         \
    }

__kernel void conv3x3(__global const float *restrict a,      /* BLK, CIN_A channels */
                      __global const float *restrict b,      /* BLK, CIN_B channels (unused if 0) */
                      __global const float16 *restrict weight,
                      __global const float16 *restrict bias,
                      __global float16 *restrict out,        /* BLK, Cout channels */
                      const int H, const int W)
{
    const int x0 = get_global_id(0) * XT;
    const int y = get_global_id(1);
    const int g = get_global_id(2);
    const int wp = W + 2;
    const int plane = (H + 2) * wp * 16;          /* floats per channel block */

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
        __global const float *src = a + (ci >> 4) * plane + window + (ci & 15);
        __global const float16 *wv = wg + ci * 9 * NB;
        ACCUMULATE_CHANNEL(src, wv)
    }
#if CIN_B > 0
    for (int ci = 0; ci < CIN_B; ++ci) {
        __global const float *src = b + (ci >> 4) * plane + window + (ci & 15);
        __global const float16 *wv = wg + (CIN_A + ci) * 9 * NB;
        ACCUMULATE_CHANNEL(src, wv)
    }
#endif

    const int row = (y + 1) * wp + x0 + 1;        /* BLK(., y, x0) / 16 within a block */
    _Pragma("unroll")
    for (int nb = 0; nb < NB; ++nb) {
        __global float16 *dst = out + (g * NB + nb) * (plane / 16) + row;
        _Pragma("unroll")
        for (int i = 0; i < XT; ++i) {
            float16 r = acc[nb][i];
#if LRELU
            r = r > 0.0f ? r : LRELU_SLOPE * r;
#endif
            if (x0 + i < W)
                dst[i] = r;
        }
    }
}

/* 3x3 convolution, stride 1, zero padding 1, + bias (+ LeakyReLU, + the fused 2x2 average
 * pool) by Winograd's minimal filtering F(2x2, 3x3): the same operation as conv.cl's
 * conv3x3, on the same BLK layout [C/16][H+2][W+2][16] (inputs, outputs, pool), so a layer
 * can run either kernel and layers chain unchanged. Each 2x2 output tile costs 16
 * multiply-adds per (input, output) channel pair instead of 36.
 *
 *   Y = A^T [ sum over ci of U(co, ci) . V(ci) ] A,   V = B^T d B,   U = G g G^T
 *
 * with d the 4x4 input window of the tile, g the 3x3 filter and
 *   B^T = [1 0 -1 0; 0 1 1 0; 0 -1 1 0; 0 1 0 -1],  A^T = [1 1 1 0; 0 1 -1 -1],
 *   G = [1 0 0; 1/2 1/2 1/2; 1/2 -1/2 1/2; 0 0 1].
 * U is computed once at upload (ops.winograd_weights, in float64) and laid out as
 * [Cout/(16 NB)][16 positions][CIN_A + CIN_B][16 NB]; the bias is added after A^T . A.
 *
 * Work-item (tx, ty, g): output tiles tx TX .. tx TX + TX - 1 of tile row ty (output rows
 * 2 ty, 2 ty + 1), output blocks g NB .. g NB + NB - 1. Per 16-channel input block it
 * transforms its TX input windows (vectorised over the block's 16 channels, into private
 * `v`), then for each of the 16 positions runs the same register tile as conv.cl
 * (NB x TX float16 accumulators, one broadcast input value times NB weight vectors)
 * over the block's channels, accumulating into private `m` (16 x TX x NB float16: 16 KB
 * at TX 8, NB 2, L1-resident). The output transform, bias, activation and pool follow.
 * Needs H and W even; a last tile run past W/2 tiles reads past the row (slack, as in
 * conv.cl) and stores nothing there.
 *
 * Compile-time constants (-D): CIN_A, CIN_B, NB, TX, LRELU, POOL, STORE_FULL (as conv.cl).
 */

#ifndef POOL
#define POOL 0
#endif
#ifndef STORE_FULL
#define STORE_FULL 1
#endif
#define CIN (CIN_A + CIN_B)

/* a*b + c through a by-value float16 function: clang then marks the kernel as using
 * 512-bit vectors (min-legal-vector-width), and the float16 accumulators live in 512-bit
 * registers instead of being split into two 256-bit halves (which doubled the register
 * count of the tile and spilled it). */
inline float16 madd16(const float16 a, const float16 b, const float16 c) { return a * b + c; }

/* One 16-channel input block at `src` (BLK(block, 2 ty - 1, 2 tx0 - 1)) with `n` channels,
 * whose weights start at channel `c0`. */
#define ACCUMULATE_BLOCK(src, n, c0)                                                   \
    {                                                                                  \
        _Pragma("unroll")                                                              \
        for (int t = 0; t < TX; ++t) {                                                 \
            __global const float16 *p = (__global const float16 *)(src) + 2 * t;      \
            float16 d[4][4];                                                           \
            _Pragma("unroll")                                                          \
            for (int r = 0; r < 4; ++r) {                                              \
                _Pragma("unroll")                                                      \
                for (int c = 0; c < 4; ++c)                                            \
                    d[r][c] = p[r * wp + c];                                           \
            }                                                                          \
            float16 e[4][4];            /* B^T d */                                    \
            _Pragma("unroll")                                                          \
            for (int c = 0; c < 4; ++c) {                                              \
                e[0][c] = d[0][c] - d[2][c];                                           \
                e[1][c] = d[1][c] + d[2][c];                                           \
                e[2][c] = d[2][c] - d[1][c];                                           \
                e[3][c] = d[1][c] - d[3][c];                                           \
            }                                                                          \
            _Pragma("unroll")                                                          \
            for (int r = 0; r < 4; ++r) {  /* (B^T d) B */                             \
                v[(r * 4 + 0) * TX + t] = e[r][0] - e[r][2];                           \
                v[(r * 4 + 1) * TX + t] = e[r][1] + e[r][2];                           \
                v[(r * 4 + 2) * TX + t] = e[r][2] - e[r][1];                           \
                v[(r * 4 + 3) * TX + t] = e[r][1] - e[r][3];                           \
            }                                                                          \
        }                                                                              \
        const float *vs = (const float *)v;                                            \
        for (int k = 0; k < 16; ++k) {                                                 \
            float16 acc[TX][NB];                                                       \
            _Pragma("unroll")                                                          \
            for (int t = 0; t < TX; ++t) {                                             \
                _Pragma("unroll")                                                      \
                for (int nb = 0; nb < NB; ++nb)                                        \
                    acc[t][nb] = m[(k * TX + t) * NB + nb];                            \
            }                                                                          \
            __global const float16 *wk = wg + (k * CIN + (c0)) * NB;                   \
            _Pragma("unroll")                                                          \
            for (int ci = 0; ci < (n); ++ci) {                                         \
                _Pragma("unroll")                                                      \
                for (int nb = 0; nb < NB; ++nb) {                                      \
                    const float16 u = wk[ci * NB + nb];                                \
                    _Pragma("unroll")                                                  \
                    for (int t = 0; t < TX; ++t)                                       \
                        acc[t][nb] = madd16(vs[(k * TX + t) * 16 + ci], u, acc[t][nb]); \
                }                                                                      \
            }                                                                          \
            _Pragma("unroll")                                                          \
            for (int t = 0; t < TX; ++t) {                                             \
                _Pragma("unroll")                                                      \
                for (int nb = 0; nb < NB; ++nb)                                        \
                    m[(k * TX + t) * NB + nb] = acc[t][nb];                            \
            }                                                                          \
        }                                                                              \
    }

__kernel void conv3x3_winograd(__global const float *restrict a,   /* BLK, CIN_A channels */
                               __global const float *restrict b,   /* BLK, CIN_B channels */
                               __global const float16 *restrict weight,
                               __global const float16 *restrict bias,
                               __global float16 *restrict out,     /* BLK, Cout channels */
                               __global float16 *restrict pooled,  /* BLK at H/2 x W/2 */
                               const int H, const int W)
{
    const int tx0 = get_global_id(0) * TX;
    const int ty = get_global_id(1);
    const int g = get_global_id(2);
    const int wp = W + 2;
    const int plane = (H + 2) * wp * 16;          /* floats per channel block */

    float16 m[16 * TX * NB];                      /* [position][tile][block] */
    float16 v[16 * TX];                           /* [position][tile], 16 input channels */
    for (int k = 0; k < 16 * TX * NB; ++k)
        m[k] = 0.0f;

    __global const float16 *wg = weight + g * 16 * CIN * NB;
    /* padded row 2 ty (= image row 2 ty - 1), padded column 2 tx0 (= image column - 1) */
    const int window = (2 * ty * wp + 2 * tx0) * 16;
    /* whole blocks, then the last partial one: constant channel counts (unrolled) */
    for (int cb = 0; cb < CIN_A / 16; ++cb)
        ACCUMULATE_BLOCK(a + cb * plane + window, 16, 16 * cb)
#if CIN_A % 16
    ACCUMULATE_BLOCK(a + (CIN_A / 16) * plane + window, CIN_A % 16, CIN_A / 16 * 16)
#endif
#if CIN_B > 0
    for (int cb = 0; cb < CIN_B / 16; ++cb)
        ACCUMULATE_BLOCK(b + cb * plane + window, 16, CIN_A + 16 * cb)
#if CIN_B % 16
    ACCUMULATE_BLOCK(b + (CIN_B / 16) * plane + window, CIN_B % 16, CIN_A + CIN_B / 16 * 16)
#endif
#endif

    const int y = 2 * ty;
    _Pragma("unroll")
    for (int nb = 0; nb < NB; ++nb) {
        const float16 b0 = bias[g * NB + nb];
        __global float16 *dst = out + (g * NB + nb) * (plane / 16);
#if POOL
        const int ph = H / 2, pw = W / 2;
        __global float16 *pdst = pooled + (g * NB + nb) * (ph + 2) * (pw + 2)
                                 + (ty + 1) * (pw + 2) + tx0 + 1;
#endif
        _Pragma("unroll")
        for (int t = 0; t < TX; ++t) {
            const int x = 2 * (tx0 + t);
            float16 f[2][4];             /* A^T M */
            _Pragma("unroll")
            for (int c = 0; c < 4; ++c) {
                const float16 m0 = m[((0 * 4 + c) * TX + t) * NB + nb];
                const float16 m1 = m[((1 * 4 + c) * TX + t) * NB + nb];
                const float16 m2 = m[((2 * 4 + c) * TX + t) * NB + nb];
                const float16 m3 = m[((3 * 4 + c) * TX + t) * NB + nb];
                f[0][c] = (m0 + m1) + m2;
                f[1][c] = (m1 - m2) - m3;
            }
            float16 o[2][2];             /* (A^T M) A + bias */
            _Pragma("unroll")
            for (int r = 0; r < 2; ++r) {
                o[r][0] = ((f[r][0] + f[r][1]) + f[r][2]) + b0;
                o[r][1] = ((f[r][1] - f[r][2]) - f[r][3]) + b0;
#if LRELU
                o[r][0] = o[r][0] > 0.0f ? o[r][0] : LRELU_SLOPE * o[r][0];
                o[r][1] = o[r][1] > 0.0f ? o[r][1] : LRELU_SLOPE * o[r][1];
#endif
            }
            if (x < W) {
                if (STORE_FULL) {
                    _Pragma("unroll")
                    for (int r = 0; r < 2; ++r) {
                        const int row = (y + r + 1) * wp + x + 1;
                        dst[row] = o[r][0];
                        dst[row + 1] = o[r][1];
                    }
                }
#if POOL
                /* torch's avg_pool2d order, as conv.cl: row by row, then x 1/4 */
                pdst[t] = (((o[0][0] + o[0][1]) + o[1][0]) + o[1][1]) * 0.25f;
#endif
            }
        }
    }
}

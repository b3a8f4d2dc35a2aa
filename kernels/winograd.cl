/* 3x3 convolution, stride 1, zero padding 1, + bias (+ LeakyReLU, + the fused 2x2 average
 * pool) by Winograd's minimal filtering F(WM x WM, 3x3), WM = 2 or 4: the same operation as
 * conv.cl's conv3x3, on the same BLK layout [C/16][H+2][W+2][16] (inputs, outputs, pool), so
 * a layer can run either kernel and layers chain unchanged. Each WM x WM output tile costs
 * P^2 (P = WM + 2) multiply-adds per (input, output) channel pair instead of 9 WM^2: 16
 * for 4 outputs (F(2x2)), 36 for 16 (F(4x4)).
 *
 *   Y = A^T [ sum over ci of U(co, ci) . V(ci) ] A,   V = B^T d B,   U = G g G^T
 *
 * with d the P x P input window of the tile and g the 3x3 filter (Lavin and Gray's
 * matrices; F(2x2): B^T = [1 0 -1 0; 0 1 1 0; 0 -1 1 0; 0 1 0 -1], A^T = [1 1 1 0;
 * 0 1 -1 -1]; F(4x4): B_T4 / A_T4 below, and ops.WINOGRAD_G for G). U is computed once at
 * upload (ops.winograd_weights, in float64) and laid out as
 * [Cout/(16 NB)][P^2 positions][CIN_A + CIN_B][16 NB]; the bias is added after A^T . A.
 *
 * Work-item (tx, ty, g): output tiles tx TX .. tx TX + TX - 1 of tile row ty (output rows
 * WM ty .. WM ty + WM - 1), output blocks g NB .. g NB + NB - 1. Per 16-channel input block
 * it transforms its TX input windows (vectorised over the block's 16 channels, into
 * private `v`), then for each of the P^2 positions runs the same register tile as conv.cl
 * (NB x TX float16 accumulators, one broadcast input value times NB weight vectors) over
 * the block's channels, accumulating into private `m` (P^2 x TX x NB float16, L1-resident:
 * 10 KB for F(2x2) at TX 5, NB 2). The output transform, bias, activation and pool follow.
 * Any size: a tile that runs past the image (H or W not a multiple of WM, or the last
 * run of TX tiles) reads the zero border instead of what lies beyond it (its window's
 * rows and columns clamped to the border) and stores only inside the image; work-items
 * past the last run or tile row (the grid is rounded up to the local size) return at
 * once.
 *
 * Compile-time constants (-D, all given by ops.conv3x3): WM, CIN_A, CIN_B, NB, TX, LRELU,
 * POOL, STORE_FULL (as conv.cl), PACK (below).
 */

#define CIN (CIN_A + CIN_B)
#define P (WM + 2)                  /* input window side */
#define NPOS (P * P)

/* The packed last output block (PACK = 2, 4 or 8; 1: none). Where the last of the NB
 * blocks holds at most L = 16 / PACK used channels (heads.0's 22 = 16 + 6, ref_graph's 18
 * = 16 + 2), its vector takes PACK input channels at once instead of one: lane j PACK + i
 * sums input channel ci + i's products into output channel j, with the PACK input values
 * repeated L times (one broadcast load) against the weights of ops.winograd_weights's
 * packed layout (row (c0 + ci) / PACK of the block's column). UNPACK adds each group of
 * PACK lanes into output channel j before the output transform (a linear map, so the
 * order is free); the unused lanes stay 0. 1 / PACK of the block's multiply-adds.
 * Needs the layer's blocks in one group and CIN_A a multiple of PACK where there is a b
 * (a packed row never spans the two inputs; ops.conv3x3 checks it). */
#ifndef PACK
#define PACK 1
#endif
/* the PACK floats at p (a multiple of PACK floats into `v`, so aligned), by dereference:
 * vloadn is an out-of-line call on the pip PoCL */
#if PACK == 2
#define PACKED_INPUT(p) ((float16)(*(const float2 *)(p), *(const float2 *)(p),            \
                                   *(const float2 *)(p), *(const float2 *)(p),            \
                                   *(const float2 *)(p), *(const float2 *)(p),            \
                                   *(const float2 *)(p), *(const float2 *)(p)))
inline float16 UNPACK(const float16 x) { return (float16)(x.even + x.odd, (float8)(0.0f)); }
#elif PACK == 4
#define PACKED_INPUT(p) ((float16)(*(const float4 *)(p), *(const float4 *)(p),            \
                                   *(const float4 *)(p), *(const float4 *)(p)))
inline float16 UNPACK(const float16 x)
{
    const float8 s = x.even + x.odd;
    return (float16)(s.even + s.odd, (float4)(0.0f), (float8)(0.0f));
}
#elif PACK == 8
#define PACKED_INPUT(p) ((float16)(*(const float8 *)(p), *(const float8 *)(p)))
inline float16 UNPACK(const float16 x)
{
    const float8 s = x.even + x.odd;
    const float4 q = s.even + s.odd;
    return (float16)(q.even + q.odd, (float2)(0.0f), (float4)(0.0f), (float8)(0.0f));
}
#elif PACK == 1
#define PACKED_INPUT(p) ((float16)(*(p)))
#define UNPACK(x) (x)
#else
#error "PACK must be 1, 2, 4 or 8"
#endif

/* a*b + c through a by-value float16 function: clang then marks the kernel as using
 * 512-bit vectors (min-legal-vector-width), and the float16 accumulators live in 512-bit
 * registers instead of being split into two 256-bit halves (which doubled the register
 * count of the tile and spilled it: 0.67x the time with it on 128->64 at 80x60). */
inline float16 madd16(const float16 a, const float16 b, const float16 c) { return a * b + c; }

/* y[i * sy] = (B^T x)[i] for the P values x[j * sx] */
#if WM == 2
#define INPUT_TRANSFORM(x, sx, y, sy)                                                   \
    {                                                                                   \
        y[0] = x[0] - x[2 * sx];                                                        \
        y[sy] = x[sx] + x[2 * sx];                                                      \
        y[2 * sy] = x[2 * sx] - x[sx];                                                  \
        y[3 * sy] = x[sx] - x[3 * sx];                                                  \
    }
#else
#define INPUT_TRANSFORM(x, sx, y, sy)                                                   \
    {                                                                                   \
        const float16 x0 = x[0], x1 = x[sx], x2 = x[2 * sx], x3 = x[3 * sx];            \
        const float16 x4 = x[4 * sx], x5 = x[5 * sx];                                   \
        y[0] = (4.0f * x0 - 5.0f * x2) + x4;                                            \
        y[sy] = (x3 + x4) - 4.0f * (x1 + x2);                                           \
        y[2 * sy] = (x4 - x3) + 4.0f * (x1 - x2);                                       \
        y[3 * sy] = (x4 - x2) + 2.0f * (x3 - x1);                                       \
        y[4 * sy] = (x4 - x2) + 2.0f * (x1 - x3);                                       \
        y[5 * sy] = (4.0f * x1 - 5.0f * x3) + x5;                                       \
    }
#endif

/* y[i * sy] = (A^T x)[i] for the P values x[j * sx] */
#if WM == 2
#define OUTPUT_TRANSFORM(x, sx, y, sy)                                                  \
    {                                                                                   \
        y[0] = (x[0] + x[sx]) + x[2 * sx];                                              \
        y[sy] = (x[sx] - x[2 * sx]) - x[3 * sx];                                        \
    }
#else
#define OUTPUT_TRANSFORM(x, sx, y, sy)                                                  \
    {                                                                                   \
        const float16 x0 = x[0], x1 = x[sx], x2 = x[2 * sx], x3 = x[3 * sx];            \
        const float16 x4 = x[4 * sx], x5 = x[5 * sx];                                   \
        const float16 s12 = x1 + x2, d12 = x1 - x2, s34 = x3 + x4, d34 = x3 - x4;       \
        y[0] = (x0 + s12) + s34;                                                        \
        y[sy] = d12 + 2.0f * d34;                                                       \
        y[2 * sy] = s12 + 4.0f * s34;                                                   \
        y[3 * sy] = (d12 + 8.0f * d34) + x5;                                            \
    }
#endif

/* One 16-channel input block at `src` (BLK(block, WM ty - 1, WM tx0 - 1)) with `n`
 * channels, whose weights start at channel `c0`. Each block's products are summed on
 * their own and then added to m: the sums over the input channels are F(4x4)'s main
 * error (one running sum over 96 channels: 1.0e-5 of max|y|; by blocks: 3.8e-6). */
#define ACCUMULATE_BLOCK(src, n, c0)                                                   \
    {                                                                                  \
        _Pragma("unroll")                                                              \
        for (int t = 0; t < TX; ++t) {                                                 \
            __global const float16 *p = (__global const float16 *)(src) + WM * t;     \
            float16 d[P * P], e[P * P];                                                \
            _Pragma("unroll")                                                          \
            for (int r = 0; r < P; ++r) {                                              \
                _Pragma("unroll")                                                      \
                for (int c = 0; c < P; ++c)                                            \
                    d[r * P + c] = p[min(r, rlast) * wp + min(WM * t + c, clast) - WM * t]; \
            }                                                                          \
            _Pragma("unroll")                                                          \
            for (int c = 0; c < P; ++c)        /* B^T d, column by column */           \
                INPUT_TRANSFORM((d + c), P, (e + c), P)                                \
            _Pragma("unroll")                                                          \
            for (int r = 0; r < P; ++r) {      /* (B^T d) B, row by row */             \
                float16 f[P];                                                          \
                INPUT_TRANSFORM((e + r * P), 1, f, 1)                                  \
                _Pragma("unroll")                                                      \
                for (int c = 0; c < P; ++c)                                            \
                    v[(r * P + c) * TX + t] = f[c];                                    \
            }                                                                          \
        }                                                                              \
        const float *vs = (const float *)v;                                            \
        for (int k = 0; k < NPOS; ++k) {                                               \
            float16 acc[TX][NB];                                                       \
            _Pragma("unroll")                                                          \
            for (int t = 0; t < TX; ++t) {                                             \
                _Pragma("unroll")                                                      \
                for (int nb = 0; nb < NB; ++nb)                                        \
                    acc[t][nb] = 0.0f;                                                 \
            }                                                                          \
            __global const float16 *wk = wg + (k * CIN + (c0)) * NB;                   \
            _Pragma("unroll")                                                          \
            for (int ci = 0; ci < (n); ++ci) {                                         \
                _Pragma("unroll")                                                      \
                for (int nb = 0; nb < NB - (PACK > 1); ++nb) {                         \
                    const float16 u = wk[ci * NB + nb];                                \
                    _Pragma("unroll")                                                  \
                    for (int t = 0; t < TX; ++t)                                       \
                        acc[t][nb] = madd16(vs[(k * TX + t) * 16 + ci], u, acc[t][nb]); \
                }                                                                      \
                if (PACK > 1 && ci % PACK == 0) {  /* the packed last block */         \
                    const float16 u = wg[(k * CIN + ((c0) + ci) / PACK) * NB + NB - 1]; \
                    _Pragma("unroll")                                                  \
                    for (int t = 0; t < TX; ++t)                                       \
                        acc[t][NB - 1] = madd16(PACKED_INPUT(vs + (k * TX + t) * 16 + ci), \
                                                u, acc[t][NB - 1]);                    \
                }                                                                      \
            }                                                                          \
            _Pragma("unroll")                                                          \
            for (int t = 0; t < TX; ++t) {                                             \
                _Pragma("unroll")                                                      \
                for (int nb = 0; nb < NB; ++nb)                                        \
                    m[(k * TX + t) * NB + nb] += acc[t][nb];                           \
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
    /* the grid is rounded up to the fixed local size (as conv.cl) */
    if (WM * tx0 >= W || WM * ty >= H)
        return;
    const int wp = W + 2;
    const int plane = (H + 2) * wp * 16;          /* floats per channel block */
    /* the last padded row and column (the zero border) as offsets in the window: a tile
     * that runs past the image reads zeros there instead (partial tiles) */
    const int rlast = H + 1 - WM * ty, clast = W + 1 - WM * tx0;

    float16 m[NPOS * TX * NB];                    /* [position][tile][block] */
    float16 v[NPOS * TX];                         /* [position][tile], 16 input channels */
    for (int k = 0; k < NPOS * TX * NB; ++k)
        m[k] = 0.0f;

    __global const float16 *wg = weight + g * NPOS * CIN * NB;
    /* padded row WM ty (= image row WM ty - 1), padded column WM tx0 (= image column - 1) */
    const int window = (WM * ty * wp + WM * tx0) * 16;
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

    const int y = WM * ty;
    _Pragma("unroll")
    for (int nb = 0; nb < NB; ++nb) {
        const float16 b0 = bias[g * NB + nb];
        __global float16 *dst = out + (g * NB + nb) * (plane / 16);
#if POOL
        const int ph = H / 2, pw = W / 2;
        __global float16 *pdst = pooled + (g * NB + nb) * (ph + 2) * (pw + 2);
#endif
        _Pragma("unroll")
        for (int t = 0; t < TX; ++t) {
            const int x = WM * (tx0 + t);
            float16 mt[NPOS], f[WM * P], o[WM * WM];
            _Pragma("unroll")
            for (int k = 0; k < NPOS; ++k)
                mt[k] = PACK > 1 && nb == NB - 1 ? UNPACK(m[(k * TX + t) * NB + nb])
                                                 : m[(k * TX + t) * NB + nb];
            _Pragma("unroll")
            for (int c = 0; c < P; ++c)          /* A^T M, column by column */
                OUTPUT_TRANSFORM((mt + c), P, (f + c), P)
            _Pragma("unroll")
            for (int r = 0; r < WM; ++r) {       /* (A^T M) A + bias, row by row */
                OUTPUT_TRANSFORM((f + r * P), 1, (o + r * WM), 1)
                _Pragma("unroll")
                for (int c = 0; c < WM; ++c) {
                    float16 val = o[r * WM + c] + b0;
#if LRELU
                    val = val > 0.0f ? val : LRELU_SLOPE * val;
#endif
                    o[r * WM + c] = val;
                }
            }
            if (STORE_FULL) {
                _Pragma("unroll")
                for (int r = 0; r < WM; ++r) {
                    const int row = (y + r + 1) * wp + x + 1;
                    _Pragma("unroll")
                    for (int c = 0; c < WM; ++c)
                        if (y + r < H && x + c < W)
                            dst[row + c] = o[r * WM + c];
                }
            }
#if POOL
            /* torch's avg_pool2d order, as conv.cl: row by row, then x 1/4 */
            _Pragma("unroll")
            for (int pr = 0; pr < WM / 2; ++pr) {
                _Pragma("unroll")
                for (int pc = 0; pc < WM / 2; ++pc) {
                    const float16 *q = o + 2 * pr * WM + 2 * pc;
                    if (y + 2 * pr < H && x + 2 * pc < W)
                        pdst[(y / 2 + pr + 1) * (pw + 2) + x / 2 + pc + 1] =
                            (((q[0] + q[1]) + q[WM]) + q[WM + 1]) * 0.25f;
                }
            }
#endif
        }
    }
}

/* Resampling and padding (docs/MODEL.md §1-§2): bilinear upsampling with
 * align_corners=True (up2 of BLK tensors; the separable table form below for PL outputs,
 * up8 = up2 three times included), edge-replication padding to the network size and the
 * crop back.
 *
 * One work-item per output pixel (and channel block / channel), or per XR / VW outputs
 * along x; x is dimension 0. Sizes are kernel arguments, and the global size may exceed
 * them (it is rounded up to a local size that does not depend on the image size:
 * giga_tof_cl.ops.size_free_grid): work-items outside the output return at once.
 * BLK tensors are handled a 16-channel block at a time as float16.
 */

/* Source coordinate of output index o for align_corners=True, as torch computes it:
 * scale = (in - 1) / (out - 1) in float (0 when out == 1), src = scale * o. */
inline float ac_scale(int n_in, int n_out)
{
    return n_out > 1 ? (float)(n_in - 1) / (float)(n_out - 1) : 0.0f;
}

/* ---------------------------------------------------------------------------------
 * bilinear, align_corners=True, BLK (C, h, w) -> BLK (C, H, W). Work-item (X, Y, block).
 * vec_type_hint(float16): the work-item is a vector already. Intel's CPU runtime otherwise
 * vectorises across work-items too, and the kernel runs 8-10x slower there (docs/ENGINE.md);
 * PoCL ignores the hint. */
__kernel __attribute__((vec_type_hint(float16))) void upsample_blk(__global const float16 *restrict in, __global float16 *restrict out,
                           const int h, const int w, const int H, const int W)
{
    const int X = get_global_id(0), Y = get_global_id(1), cb = get_global_id(2);
    if (X >= W || Y >= H)
        return;
    const float sy = ac_scale(h, H) * (float)Y, sx = ac_scale(w, W) * (float)X;
    const int y0 = (int)sy, x0 = (int)sx;
    const int y1 = y0 + (y0 < h - 1 ? 1 : 0), x1 = x0 + (x0 < w - 1 ? 1 : 0);
    const float ly = sy - (float)y0, lx = sx - (float)x0;
    __global const float16 *src = in + cb * (h + 2) * (w + 2);
    const int r0 = (y0 + 1) * (w + 2) + 1, r1 = (y1 + 1) * (w + 2) + 1;
    const float16 top = (1.0f - lx) * src[r0 + x0] + lx * src[r0 + x1];
    const float16 bot = (1.0f - lx) * src[r1 + x0] + lx * src[r1 + x1];
    out[(cb * (H + 2) + Y + 1) * (W + 2) + X + 1] = (1.0f - ly) * top + ly * bot;
}

/* docs/MODEL.md §1 padding: PL (C, h, w) -> BLK (C, H, W), H >= h and W >= w the network size
 * (giga_tof_cl.padding), extended at the bottom and right by edge replication; blocks of
 * LANES (-D, default 16) channels (BLK_LANES).
 * Work-item (x / PAD_XT, y) writes all C channels of PAD_XT pixels: they share cache lines
 * in BLK (one work-item per channel wrote each line C times, far apart: 5x slower for
 * C = 2). The network input (C = 2 in one 2-lane block) away from the replicated edge is
 * two row vectors interleaved into one float16 store. */
#ifndef LANES
#define LANES 16
#endif
/* CHECK (-D, 0 or 1): the frame's value check rides along (Engine.denoise_iq): a work-item
 * that reads a value v with !(|v| <= limit) (NaN, +-Inf, beyond the engine's range) sets
 * *bad = 1 (atomically: work-items race only on a refused frame), which the host cleared
 * before the frame. Every input pixel is read by some work-item. Each row vector is
 * compared once, as lanes. */
#ifndef CHECK
#define CHECK 0
#endif
#if CHECK
#define CHECK_ARGS , __global int *restrict bad, const float limit
#else
#define CHECK_ARGS
#endif
#define PAD_XT 8
typedef float8 float8_u __attribute__((aligned(4)));
typedef float16 float16_u __attribute__((aligned(4)));
__kernel void pad_edge_pl_to_blk(__global const float *restrict in, __global float *restrict out,
                                 const int C, const int h, const int w, const int H,
                                 const int W CHECK_ARGS)
{
    const int x0 = get_global_id(0) * PAD_XT, y = get_global_id(1);
    if (x0 >= W || y >= H)
        return;
    const int sy = y < h ? y : h - 1;
#if LANES == 2
    if (C == 2 && x0 + PAD_XT <= w && x0 + PAD_XT <= W) {
        float16 v;
        v.even = *(__global const float8_u *)(in + PL(0, sy, x0, h, w));
        v.odd = *(__global const float8_u *)(in + PL(1, sy, x0, h, w));
        *(__global float16_u *)(out + BLK_LANES(0, y, x0, H, W, 2)) = v;
#if CHECK
        /* a NaN compares false */
        if (!all((v <= limit) & (v >= -limit)))
            atomic_or(bad, 1);
#endif
        return;
    }
#endif
    const int x1 = x0 + PAD_XT < W ? x0 + PAD_XT : W;
    for (int x = x0; x < x1; ++x) {
        const int sx = x < w ? x : w - 1;
        for (int c = 0; c < C; ++c) {
            const float v = in[PL(c, sy, sx, h, w)];
            out[BLK_LANES(c, y, x, H, W, LANES)] = v;
#if CHECK
            if (!(v <= limit && v >= -limit))
                atomic_or(bad, 1);
#endif
        }
    }
}

/* The same padding for planar tensors: PL (C, h, w) -> PL (C, H, W). */
__kernel void pad_edge_pl(__global const float *restrict in, __global float *restrict out,
                          const int h, const int w, const int H, const int W)
{
    const int x = get_global_id(0), y = get_global_id(1), c = get_global_id(2);
    if (x >= W || y >= H)
        return;
    const int sy = y < h ? y : h - 1, sx = x < w ? x : w - 1;
    out[PL(c, y, x, H, W)] = in[PL(c, sy, sx, h, w)];
}

/* The crop back: PL (C, H, W) -> PL (C, h, w), the top-left h x w. Work-item (x, y, c). */
__kernel void crop_pl(__global const float *restrict in, __global float *restrict out,
                      const int H, const int W, const int h, const int w)
{
    const int x = get_global_id(0), y = get_global_id(1), c = get_global_id(2);
    if (x >= w || y >= h)
        return;
    out[PL(c, y, x, h, w)] = in[PL(c, y, x, H, W)];
}

/* ---------------------------------------------------------------------------------
 * Separable resampling by tables: bilinear align_corners=True is a tensor product of two
 * 1-D interpolations, x first then y as torch evaluates it, and up8 (up2 three times) is
 * the tensor product of the composed 1-D steps (3 taps each). The tables (built once by
 * giga_tof_cl.ops.ResampleTable) give, per output index o, INTERP_TAPS source indices
 * and weights: v(o) = sum_t weight[o][t] in(index[o][t]).
 *
 * resample_x_*: (C, h, w) -> rows (C, h, W), one work-item per XR outputs along x (of a
 * channel, or of a 16-channel block); the rows tensor is small (h = H/2 or H/8). resample_y: rows (C, h, W) -> PL (C, H, W),
 * VW output pixels along x per work-item (rows are contiguous: vector loads). Consumers
 * that read an up8 tensor once (kernels/glr.cl, UP_ROWS) apply the y step themselves. */
#ifndef INTERP_TAPS
#define INTERP_TAPS 2
#endif
/* XR (-D, 8 or 1): consecutive outputs a work-item of resample_x_pl / resample_x_blk */
#ifndef XR
#define XR 1
#endif
/* v = sum_t weight[X][t] row[index[X][t]] (row's element type: a float or a 16-channel
 * float16), in the table's tap order */
#define TABLE_STEP(v, row, X)                                                         \
    {                                                                                 \
        v = weight[(X) * INTERP_TAPS] * row[index[(X) * INTERP_TAPS]];                \
        _Pragma("unroll")                                                             \
        for (int t = 1; t < INTERP_TAPS; ++t)                                         \
            v += weight[(X) * INTERP_TAPS + t] * row[index[(X) * INTERP_TAPS + t]];   \
    }

/* Channels c >= split come from in2 into out2 (channel c - split): two tensors of one
 * size in one launch (up8 of giga-tof's conf and mapped graph). */
__kernel void resample_x_pl(__global const float *restrict in,      /* PL (split, h, w) */
                            __global float *restrict out,           /* PL (split, h, W) */
                            __global const float *restrict in2,     /* PL (C - split, h, w) */
                            __global float *restrict out2,          /* PL (C - split, h, W) */
                            const int split,
                            __global const int *restrict index,     /* [W][INTERP_TAPS] */
                            __global const float *restrict weight,  /* [W][INTERP_TAPS] */
                            const int h, const int w, const int W)
{
    const int X0 = get_global_id(0) * XR, y = get_global_id(1);
    int c = get_global_id(2);
    if (X0 >= W || y >= h)       /* W is a multiple of XR */
        return;
    if (c >= split) {
        in = in2;
        out = out2;
        c -= split;
    }
    __global const float *row = in + PL(c, y, 0, h, w);
    float v[XR];
    _Pragma("unroll")
    for (int j = 0; j < XR; ++j)
        TABLE_STEP(v[j], row, X0 + j);
    __global float *dst = out + PL(c, y, X0, h, W);
#if XR == 8
    *(__global float8 *)dst = (float8)(v[0], v[1], v[2], v[3], v[4], v[5], v[6], v[7]);
#else
    _Pragma("unroll")
    for (int j = 0; j < XR; ++j)
        dst[j] = v[j];
#endif
}

/* The same from a BLK tensor (the decoder's last conv output), no layout change first:
 * work-item (X / XR, y, block) interpolates a block's 16 channels as float16 (they are
 * contiguous in BLK) at XR (-D, 8 or 1) consecutive outputs, then stores each real
 * channel's XR outputs as one contiguous run. Why runs: the 16 planes are h W floats
 * apart, a multiple of 4 KiB at 512x424, so 16 single-float stores per output hit one
 * cache set (11 ms instead of 2.8 ms for one more row of padding). */
__kernel void resample_x_blk(__global const float16 *restrict in,   /* BLK (C, h, w) */
                             __global float *restrict out,          /* PL (C, h, W) */
                             __global const int *restrict index,
                             __global const float *restrict weight,
                             const int C, const int h, const int w, const int W)
{
    const int X0 = get_global_id(0) * XR, y = get_global_id(1), cb = get_global_id(2);
    if (X0 >= W || y >= h)       /* W is a multiple of XR */
        return;
    __global const float16 *row = in + (cb * (h + 2) + y + 1) * (w + 2) + 1;
    float16 v[XR];
    _Pragma("unroll")
    for (int j = 0; j < XR; ++j)
        TABLE_STEP(v[j], row, X0 + j);
    const float *f = (const float *)v;          /* f[16 j + lane] */
    const int n = C - 16 * cb < 16 ? C - 16 * cb : 16;
    for (int i = 0; i < n; ++i) {
        __global float *dst = out + PL(16 * cb + i, y, X0, h, W);
#if XR == 8
        *(__global float8 *)dst = (float8)(f[i], f[16 + i], f[32 + i], f[48 + i],
                                           f[64 + i], f[80 + i], f[96 + i], f[112 + i]);
#elif XR == 1
        dst[0] = f[i];
#else
#error "XR must be 8 or 1"
#endif
    }
}

#if VW == 8
typedef float8 floatv;
#elif VW == 1
typedef float floatv;
#endif
#ifdef VW
/* Output channel c < split reads rows channel first + step c, the others first2 +
 * step2 (c - split) (mu and the GLR's bias in one launch: G[20], G[21], then the guide's
 * bias channels 9 and 19: first2 9, step2 10). SIGMOID (-D) 1: the logistic of the
 * channels c < split (mu = sigmoid(up2(mh)), docs/MODEL.md §2), as glr.cl's sigmoid_v. */
#ifndef SIGMOID
#define SIGMOID 0
#endif
/* vec_type_hint: the work-item is the vector (Intel's CPU runtime; docs/ENGINE.md) */
__kernel __attribute__((vec_type_hint(floatv))) void resample_y(__global const float *restrict rows,       /* PL (., h, W) */
                         __global float *restrict out,              /* PL (C, H, W) */
                         __global const int *restrict index,        /* [H][INTERP_TAPS] */
                         __global const float *restrict weight,     /* [H][INTERP_TAPS] */
                         const int first, const int step, const int split,
                         const int first2, const int step2,
                         const int h, const int H, const int W)
{
    const int X = get_global_id(0) * VW, Y = get_global_id(1), c = get_global_id(2);
    if (X >= W || Y >= H)        /* W is a multiple of VW */
        return;
    const int source = c < split ? first + step * c : first2 + step2 * (c - split);
    __global const float *src = rows + source * h * W + X;
    __global const int *in_rows = index + Y * INTERP_TAPS;
    __global const float *in_weights = weight + Y * INTERP_TAPS;
    floatv s = in_weights[0] * *(__global const floatv *)(src + in_rows[0] * W);
    _Pragma("unroll")
    for (int t = 1; t < INTERP_TAPS; ++t)
        s += in_weights[t] * *(__global const floatv *)(src + in_rows[t] * W);
#if SIGMOID
    if (c < split)
        s = 1.0f / (1.0f + EXP(-s));
#endif
    *(__global floatv *)(out + PL(c, Y, X, H, W)) = s;
}
#endif

/* Graph construction and the unrolled GLR at full resolution (docs/MODEL.md §3, §4.4, §5).
 *
 * All tensors planar PL [C][H][W]; per-pixel 3x3 stencils as [2][9][H][W] (component,
 * tap). Taps are row-major, tap d = 3(dy+1) + (dx+1); a tap reads zero outside the image.
 * Sizes are kernel arguments. The per-pixel kernels run on grids rounded up to one local
 * size at every image size (ops.size_free_grid: PoCL compiles a kernel once per local
 * size) and return at once in the work-items outside the image (OUTSIDE); the banded ones
 * (glr_fused, paper_glr_fused) have one work-item per band.
 *
 * Vectorised along x: each work-item handles VW (-D, 16, 8 or 1) consecutive pixels of
 * one row as a floatv. The network's full-resolution W is a multiple of 8 (the padding
 * rule), so the engine runs VW = 16 on CPU devices where W is a multiple of 16
 * (ops.glr_vector_width), else 8; VW = 1 serves other widths. Why: PoCL did not
 * vectorise these kernels across work-items, and its vector exp() is ~20x faster per
 * pixel than the scalar one (measured on the softmax: 30 ms -> 1.4 ms at 320x240).
 * Work-item (x / VW, y, c), x is dimension 0.
 *
 * glr_iteration is one GLR iteration per launch; glr_fused runs all of them in one
 * launch over row bands with halos (see there). With TEMPORAL = 1 (-D) both take
 * giga-tof-st's fidelity step (docs/MODEL.md §8: temporal_fidelity), whose inputs
 * temporal_inputs makes.
 */

#if VW == 16
typedef float16 floatv;
typedef int16 intv;
#define convert_intv convert_int16
#define convert_floatv convert_float16
#define LANE_X ((floatv)(0.0f, 1.0f, 2.0f, 3.0f, 4.0f, 5.0f, 6.0f, 7.0f, 8.0f, 9.0f, 10.0f,   \
                         11.0f, 12.0f, 13.0f, 14.0f, 15.0f))
#define GATHER(p, i) ((floatv)((p)[(i).s0], (p)[(i).s1], (p)[(i).s2], (p)[(i).s3],           \
                               (p)[(i).s4], (p)[(i).s5], (p)[(i).s6], (p)[(i).s7],           \
                               (p)[(i).s8], (p)[(i).s9], (p)[(i).sa], (p)[(i).sb],           \
                               (p)[(i).sc], (p)[(i).sd], (p)[(i).se], (p)[(i).sf]))
#define FROM_LEFT(l, v) ((floatv)((l), (v).s0123, (v).s4567, (v).s89ab, (v).scde))
#define FROM_RIGHT(v, r) ((floatv)((v).s1234, (v).s5678, (v).s9abc, (v).sdef, (r)))
#elif VW == 8
typedef float8 floatv;
typedef int8 intv;
#define convert_intv convert_int8
#define convert_floatv convert_float8
#define LANE_X ((floatv)(0.0f, 1.0f, 2.0f, 3.0f, 4.0f, 5.0f, 6.0f, 7.0f))
/* p[i] for each lane's index i (lane by lane: no type punning through private arrays) */
#define GATHER(p, i) ((floatv)((p)[(i).s0], (p)[(i).s1], (p)[(i).s2], (p)[(i).s3], \
                               (p)[(i).s4], (p)[(i).s5], (p)[(i).s6], (p)[(i).s7]))
/* the pixel row shifted by one: value at x - 1 (`l` enters at lane 0), at x + 1 (`r` at lane 7) */
#define FROM_LEFT(l, v) ((floatv)((l), (v).s0123, (v).s456))
#define FROM_RIGHT(v, r) ((floatv)((v).s1234, (v).s567, (r)))
#elif VW == 1
typedef float floatv;
typedef int intv;
#define convert_intv convert_int
#define convert_floatv convert_float
#define LANE_X 0.0f
#define GATHER(p, i) ((p)[i])
#define FROM_LEFT(l, v) (l)
#define FROM_RIGHT(v, r) (r)
#else
#error "VW must be 16, 8 or 1"
#endif
/* A work-item of a rounded-up grid whose VW pixels at (x, y) lie outside the image. */
#define OUTSIDE(x, y) ((x) >= W || (y) >= H)
/* VW consecutive floats at p (aligned: every row offset is a multiple of VW). With VW 16
 * through a by-value float16 function: clang then marks each kernel as using 512-bit
 * vectors (min-legal-vector-width, as winograd.cl's madd16); without it PoCL's compiler
 * splits every float16 operation into two 256-bit halves. */
#if VW == 16
inline floatv wide(const floatv v) { return v; }
#define V(p) wide(*(__global const floatv *)(p))
#else
#define V(p) (*(__global const floatv *)(p))
#endif
#define V_OUT(p) (*(__global floatv *)(p))

inline floatv sigmoid_v(floatv x) { return 1.0f / (1.0f + EXP(-x)); }

/* Upsampled inputs read through their x-resampled rows (C, hr, W) (resample.cl
 * resample_x_*) and a y table (index, weight) [H][interp_taps]: the y step of the separable
 * upsampling is done here, so the full-resolution tensor is never written.
 *   UP_ROWS = 1: up8(conf), up8(mapped) of the fusion kernels (docs/MODEL.md §4.4),
 *                YT interpolation taps;
 *   G_ROWS = 1:  the guide G = up2(heads) (its tap logits and Lambda0 logits), GT
 *                interpolation taps.
 * With 0 they read full-resolution PL tensors. */
#ifndef UP_ROWS
#define UP_ROWS 0
#endif
#ifndef G_ROWS
#define G_ROWS 0
#endif
inline floatv up_rows(__global const float *plane, __global const int *index,
                      __global const float *weight, const int interp_taps, int y, int x, int W)
{
    floatv s = weight[y * interp_taps] * V(plane + index[y * interp_taps] * W + x);
    _Pragma("unroll")
    for (int t = 1; t < interp_taps; ++t)
        s += weight[y * interp_taps + t] * V(plane + index[y * interp_taps + t] * W + x);
    return s;
}
#if UP_ROWS
#define UP_IN(t, ch) up_rows((t) + (ch) * hr * W, yindex, yweight, YT, y, x, W)
#else
#define UP_IN(t, ch) V((t) + (ch) * hw + p)
#endif
#if G_ROWS
#define G_IN(t, ch) up_rows((t) + (ch) * ghr * W, gindex, gweight, GT, y, x, W)
#else
#define G_IN(t, ch) V((t) + (ch) * hw + p)
#endif
#define UP_TABLE_ARGS __global const int *restrict yindex, __global const float *restrict yweight, \
                      const int hr
#define G_TABLE_ARGS __global const int *restrict gindex, __global const float *restrict gweight, \
                     const int ghr

/* Softmax over the 9 tap logits l of one component, max-subtracted as torch does. */
inline void tap_softmax(const floatv l[TAPS], floatv k[TAPS])
{
    floatv m = l[0];
    _Pragma("unroll")
    for (int d = 1; d < TAPS; ++d)
        m = l[d] > m ? l[d] : m;
    floatv s = 0.0f;
    _Pragma("unroll")
    for (int d = 0; d < TAPS; ++d) {
        k[d] = EXP(l[d] - m);
        s += k[d];
    }
    _Pragma("unroll")
    for (int d = 0; d < TAPS; ++d)
        k[d] = k[d] / s;
}

/* The 9 tap logits of component c: channels c * group .. c * group + 8 of G. */
#define TAP_LOGITS(l, G, c, group)                                                  \
    floatv l[TAPS];                                                                 \
    _Pragma("unroll")                                                               \
    for (int d = 0; d < TAPS; ++d)                                                  \
        l[d] = G_IN(G, (c) * (group) + d);

/* kernel_c = softmax over taps (glrun §3). Component c's logits are channels
 * c * group .. c * group + 8 (group 10 for the 20-channel guide G). */
__kernel void stencil_softmax(__global const float *restrict logits,
                              __global float *restrict stencil,     /* [2][9][H][W] */
                              const int group, G_TABLE_ARGS, const int H, const int W)
{
    const int x = get_global_id(0) * VW, y = get_global_id(1), c = get_global_id(2);
    if (OUTSIDE(x, y))
        return;
    const int hw = H * W, p = y * W + x;
    TAP_LOGITS(l, logits, c, group)
    floatv k[TAPS];
    tap_softmax(l, k);
    _Pragma("unroll")
    for (int d = 0; d < TAPS; ++d)
        V_OUT(stencil + (c * TAPS + d) * hw + p) = k[d];
}

/* sum_d k[d](p) f(p + off_d) for the VW pixels at (py, px..px+VW-1), f = 0 outside the
 * image; row y of f is at f_rows + (y - row0) W (a whole plane: row0 = 0; a band's row
 * buffer: row0 = its first row). k: tap planes [9][H][W] at the pixel (hw apart). */
inline floatv stencil_sum(__global const float *k, __global const float *f_rows, int row0,
                          int py, int px, int H, int W)
{
    const int hw = H * W;
    floatv s = 0.0f;
    _Pragma("unroll")
    for (int dy = -1; dy <= 1; ++dy) {
        const int qy = py + dy;
        if (qy < 0 || qy >= H)
            continue;
        __global const float *row = f_rows + (qy - row0) * W + px;
        const floatv fc = V(row);
        const float fl = px > 0 ? row[-1] : 0.0f;
        const float fr = px + VW < W ? row[VW] : 0.0f;
        const int d = 3 * (dy + 1);
        s += V(k + d * hw) * FROM_LEFT(fl, fc);
        s += V(k + (d + 1) * hw) * fc;
        s += V(k + (d + 2) * hw) * FROM_RIGHT(fc, fr);
    }
    return s;
}

/* One GLR iteration of glrun / giga-tof (docs/MODEL.md §3), both components:
 *     f(q)   = (mu(q) x(q) + anchor x0(q)) / (mu(q) + anchor)
 *     out(p) = sum_d kernel_d(p) f(p + off_d)          (f = 0 outside the image)
 * and on the last iteration (add_bias) out += bias[bias_group c + bias_offset].
 * f is evaluated once per row of the 3 x (VW + 2) neighbourhood, not once per tap. */
inline float fidelity(__global const float *x, __global const float *x0,
                      __global const float *mu, int q, float anchor)
{
    return (mu[q] * x[q] + anchor * x0[q]) / (mu[q] + anchor);
}

/* giga-tof-st's fidelity step (docs/MODEL.md §8): the temporal target r (temporal_inputs'
 * t = warped previous output - bias) joins the anchor with the weight
 * w = tau exp(-(x - r)^2 / (2 s^2)), recomputed from the x entering each iteration,
 * f = (mu x + anchor x0 + w r) / (mu + anchor + w). two_s2 = 2 s^2 of the component
 * (exp(log_sigma) squared on the host, as torch forms it). */
#ifndef TEMPORAL
#define TEMPORAL 0
#endif
#define TEMPORAL_FIDELITY_BODY                                                      \
    const T d = x - r;                                                              \
    const T wt = tau * EXP(-(d * d) / two_s2);                                      \
    return (m * x + anchor * x0 + wt * r) / (m + anchor + wt);
#define T floatv
inline floatv temporal_fidelity(floatv m, floatv x, floatv x0, floatv r, floatv tau,
                                float anchor, float two_s2) { TEMPORAL_FIDELITY_BODY }
#undef T
#if VW != 1
#define T float
inline float temporal_fidelity_1(float m, float x, float x0, float r, float tau,
                                 float anchor, float two_s2) { TEMPORAL_FIDELITY_BODY }
#undef T
#else
#define temporal_fidelity_1 temporal_fidelity
#endif
/* The temporal planes t (as r), tau [2][H][W] and 2 s^2 of both components: arguments of the GLR
 * kernels either way (null and unused without TEMPORAL). */
#define TEMPORAL_ARGS __global const float *restrict r, __global const float *restrict tau, \
                      const float two_s2_0, const float two_s2_1

__kernel void glr_iteration(__global const float *restrict x,       /* [2][H][W] */
                            __global const float *restrict x0,      /* [2][H][W] */
                            __global const float *restrict mu,      /* [2][H][W] */
                            __global const float *restrict stencil, /* [2][9][H][W] */
                            __global const float *restrict bias,    /* [.][H][W] */
                            __global float *restrict out,           /* [2][H][W] */
                            const float anchor, const int add_bias,
                            const int bias_group, const int bias_offset,
                            TEMPORAL_ARGS, const int H, const int W)
{
    const int px = get_global_id(0) * VW, py = get_global_id(1), c = get_global_id(2);
    if (OUTSIDE(px, py))
        return;
    const int hw = H * W, p = py * W + px;
    __global const float *k = stencil + c * TAPS * hw + p;
    floatv s = 0.0f;
    _Pragma("unroll")
    for (int dy = -1; dy <= 1; ++dy) {
        const int qy = py + dy;
        if (qy < 0 || qy >= H)
            continue;
        const int q = c * hw + qy * W + px;
#if TEMPORAL
        const float two_s2 = c ? two_s2_1 : two_s2_0;
        const floatv fc = temporal_fidelity(V(mu + q), V(x + q), V(x0 + q), V(r + q),
                                            V(tau + q), anchor, two_s2);
        const float fl = px > 0 ? temporal_fidelity_1(mu[q - 1], x[q - 1], x0[q - 1], r[q - 1],
                                                      tau[q - 1], anchor, two_s2) : 0.0f;
        const float fr = px + VW < W ? temporal_fidelity_1(mu[q + VW], x[q + VW], x0[q + VW],
                                                           r[q + VW], tau[q + VW], anchor,
                                                           two_s2) : 0.0f;
#else
        const floatv fc = (V(mu + q) * V(x + q) + anchor * V(x0 + q)) / (V(mu + q) + anchor);
        const float fl = px > 0 ? fidelity(x, x0, mu, q - 1, anchor) : 0.0f;
        const float fr = px + VW < W ? fidelity(x, x0, mu, q + VW, anchor) : 0.0f;
#endif
        const int d = 3 * (dy + 1);
        s += V(k + d * hw) * FROM_LEFT(fl, fc);
        s += V(k + (d + 1) * hw) * fc;
        s += V(k + (d + 2) * hw) * FROM_RIGHT(fc, fr);
    }
    if (add_bias)
        s += V(bias + (c * bias_group + bias_offset) * hw + p);
    V_OUT(out + c * hw + p) = s;
}

/* All n GLR iterations of glr_iteration for component c over one band of BAND (-D) rows,
 * in one work-item (work-item (band, c)): iteration i is evaluated on the band grown by
 * n - i rows on each side (its halo), so a band needs nothing from the others and the
 * image never leaves the cache between iterations. What an iteration passes to the next
 * is its fidelity term f = (mu x + anchor x0) / (mu + anchor) (glr_iteration computes
 * the same f of the same x from the previous launch's output), kept per band in two row
 * buffers of `scratch` (ping-pong; row r holds image row y0 - n + r). f0 is of x = x0.
 * The last iteration adds bias[bias_group c + bias_offset] and writes `out`. Extra work:
 * the halos, (n - 1) / BAND of the rows on average. */
#ifdef BAND
__kernel void glr_fused(__global const float *restrict x0,      /* [2][H][W] */
                        __global const float *restrict mu,      /* [2][H][W] */
                        __global const float *restrict stencil, /* [2][9][H][W] */
                        __global const float *restrict bias,    /* [.][H][W] */
                        __global float *restrict out,           /* [2][H][W] */
                        __global float *restrict scratch,       /* [bands][2][2][BAND + 2n][W] */
                        const float anchor, const int bias_group, const int bias_offset,
                        TEMPORAL_ARGS, const int n, const int H, const int W)
{
    const int band = get_global_id(0), c = get_global_id(1);
    const int hw = H * W, y0 = band * BAND, y1 = min(y0 + BAND, H);
    const int rows = BAND + 2 * n;
#if TEMPORAL
    const float two_s2 = c ? two_s2_1 : two_s2_0;
#endif
    __global float *f[2];
    f[0] = scratch + (band * 2 + c) * 2 * rows * W;
    f[1] = f[0] + rows * W;
    for (int y = max(0, y0 - n); y < min(H, y1 + n); ++y)
        for (int px = 0; px < W; px += VW) {
            const int q = c * hw + y * W + px;
            V_OUT(f[0] + (y - y0 + n) * W + px) =
#if TEMPORAL
                temporal_fidelity(V(mu + q), V(x0 + q), V(x0 + q), V(r + q), V(tau + q),
                                  anchor, two_s2);
#else
                (V(mu + q) * V(x0 + q) + anchor * V(x0 + q)) / (V(mu + q) + anchor);
#endif
        }
    for (int i = 1; i <= n; ++i) {
        __global const float *src = f[(i - 1) & 1];
        __global float *dst = f[i & 1];
        for (int py = max(0, y0 - (n - i)); py < min(H, y1 + (n - i)); ++py)
            for (int px = 0; px < W; px += VW) {
                const int p = py * W + px;
                __global const float *k = stencil + c * TAPS * hw + p;
                const floatv s = stencil_sum(k, src, y0 - n, py, px, H, W);
                const int q = c * hw + p;
                if (i < n)
                    V_OUT(dst + (py - y0 + n) * W + px) =
#if TEMPORAL
                        temporal_fidelity(V(mu + q), s, V(x0 + q), V(r + q), V(tau + q),
                                          anchor, two_s2);
#else
                        (V(mu + q) * s + anchor * V(x0 + q)) / (V(mu + q) + anchor);
#endif
                else
                    V_OUT(out + q) = s + V(bias + (c * bias_group + bias_offset) * hw + p);
            }
    }
}
#endif

/* giga-tof fusion at full resolution (docs/MODEL.md §4.4):
 *     K = softmax(G taps of c) + conf * mapped_c,  kernel_c = K / max(sum_d K, 1e-10). */
__kernel void fuse_release(__global const float *restrict G,        /* [20][H][W] */
                           __global const float *restrict conf,     /* [1][H][W] = up8(conf) */
                           __global const float *restrict mapped,   /* [2][9][H][W] = up8(mapped) */
                           __global float *restrict stencil,        /* [2][9][H][W] */
                           UP_TABLE_ARGS, G_TABLE_ARGS, const int H, const int W)
{
    const int x = get_global_id(0) * VW, y = get_global_id(1), c = get_global_id(2);
    if (OUTSIDE(x, y))
        return;
    const int hw = H * W, p = y * W + x;
    TAP_LOGITS(l, G, c, 10)
    floatv k[TAPS];
    tap_softmax(l, k);
    const floatv cf = UP_IN(conf, 0);
    floatv s = 0.0f;
    _Pragma("unroll")
    for (int d = 0; d < TAPS; ++d) {
        k[d] = k[d] + cf * UP_IN(mapped, c * TAPS + d);
        s += k[d];
    }
    s = s > 1e-10f ? s : 1e-10f;
    _Pragma("unroll")
    for (int d = 0; d < TAPS; ++d)
        V_OUT(stencil + (c * TAPS + d) * hw + p) = k[d] / s;
}

/* giga-tof-st's temporal inputs at full resolution (docs/MODEL.md §8), both components:
 *     tau_c = up8(conf) sigmoid(up2(tg)[c]),  tg = channels tg_first, tg_first + 1 of G,
 *     t_c = r_c - bias_c (planes bias_first, bias_first + 1 of `bias`), the GLR's
 *     temporal target (v carries its frame's bias, the GLR
 *     state gets it only at the end), with
 *     r_c(p) = v_c bilinear at p + F(p), F the region motion M [2][rh][rw]
 *     (kernels/motion.cl) bilinear between region centres `cell` pixels apart, each
 *     coordinate clamped to the centres: u = clamp((px + 0.5) / cell - 0.5, 0, rw - 1),
 *     i0 = floor(u), i1 = min(i0 + 1, rw - 1) (likewise v), the y step first;
 * the sample point clamped into [0, W-1] x [0, H-1] (border replicate; torch grid_sample
 * with align_corners=True and padding "border"): x = clamp(px + Fx), x0 = floor(x),
 * lx = x - x0, x1 = min(x0 + 1, W - 1) (likewise y), and
 *     r = (1 - ly) ((1 - lx) v[y0, x0] + lx v[y0, x1]) + ly ((1 - lx) v[y1, x0] + lx v[y1, x1]).
 * The corners are gathered lane by lane (GATHER: a pixel's neighbours are anywhere); the
 * rest runs on the vector. Work-item (x / VW, y). */
__kernel void temporal_inputs(__global const float *restrict v,        /* [2][H][W] */
                              __global const float *restrict conf,     /* [1][H][W]: up8 of conf */
                              __global const float *restrict motion,   /* [2][rh][rw] */
                              __global const float *restrict G,        /* [.][H][W]: up2 of the heads */
                              __global const float *restrict bias,     /* [2][H][W] */
                              __global float *restrict t,              /* [2][H][W] */
                              __global float *restrict tau,            /* [2][H][W] */
                              const int tg_first, const int bias_first, const int rh, const int rw,
                              const float cell, UP_TABLE_ARGS, G_TABLE_ARGS,
                              const int H, const int W)
{
    const int x = get_global_id(0) * VW, y = get_global_id(1);
    if (OUTSIDE(x, y))
        return;
    const int hw = H * W, p = y * W + x;
    const floatv cf = UP_IN(conf, 0);
    V_OUT(tau + p) = cf * sigmoid_v(G_IN(G, tg_first));
    V_OUT(tau + hw + p) = cf * sigmoid_v(G_IN(G, tg_first + 1));

    floatv flow[2];
    REGION_FLOW(motion, rh, rw, cell, y, (float)x + LANE_X, flow);

    floatv sx = ((float)x + LANE_X) + flow[0], sy = (float)y + flow[1];
    /* written so that a NaN (the motion of a frame refused for its values, which runs
     * before the refusal: Network.checks_values) clamps to 0 too: the gathers stay in the
     * plane */
    sx = sx >= 0.0f ? (sx > (float)(W - 1) ? (float)(W - 1) : sx) : 0.0f;
    sy = sy >= 0.0f ? (sy > (float)(H - 1) ? (float)(H - 1) : sy) : 0.0f;
    /* non-negative after the clamp: truncation is floor */
    const floatv fx0 = convert_floatv(convert_intv(sx)), fy0 = convert_floatv(convert_intv(sy));
    const floatv lx = sx - fx0, ly = sy - fy0;
    /* the next column and row, clamped, chosen in float (Oclgrind gets ?: on int vectors
     * wrong) */
    const floatv fx1 = fx0 < (float)(W - 1) ? fx0 + 1.0f : fx0;
    const floatv fy1 = fy0 < (float)(H - 1) ? fy0 + 1.0f : fy0;
    const intv ix0 = convert_intv(fx0), iy0 = convert_intv(fy0);
    const intv ix1 = convert_intv(fx1), iy1 = convert_intv(fy1);
    const intv i00 = iy0 * W + ix0, i01 = iy0 * W + ix1, i10 = iy1 * W + ix0, i11 = iy1 * W + ix1;
    for (int c = 0; c < 2; ++c) {
        __global const float *vc = v + c * hw;
        const floatv top = (1.0f - lx) * GATHER(vc, i00) + lx * GATHER(vc, i01);
        const floatv bottom = (1.0f - lx) * GATHER(vc, i10) + lx * GATHER(vc, i11);
        V_OUT(t + c * hw + p) = ((1.0f - ly) * top + ly * bottom)
                                - V(bias + (bias_first + c) * hw + p);
    }
}

/* giga-tof-paper fused graph, eq. (6), and the stage-1 Lambda (docs/MODEL.md §5):
 *     Wt_c = up8(conf) up8(mapped_c) + softmax(G taps of c),  Dt_c = sum_d Wt_c[d],
 *     Lambda0_c = lambda_max sigmoid(G[10c + 9]). */
__kernel void fuse_paper(__global const float *restrict G,
                         __global const float *restrict conf,
                         __global const float *restrict mapped,
                         __global float *restrict weights,          /* [2][9][H][W] */
                         __global float *restrict degree,           /* [2][H][W] */
                         __global float *restrict lambda0,          /* [2][H][W] */
                         UP_TABLE_ARGS, G_TABLE_ARGS, const float lambda_max,
                         const int H, const int W)
{
    const int x = get_global_id(0) * VW, y = get_global_id(1), c = get_global_id(2);
    if (OUTSIDE(x, y))
        return;
    const int hw = H * W, p = y * W + x;
    TAP_LOGITS(l, G, c, 10)
    floatv k[TAPS];
    tap_softmax(l, k);
    const floatv cf = UP_IN(conf, 0);
    floatv s = 0.0f;
    _Pragma("unroll")
    for (int d = 0; d < TAPS; ++d) {
        const floatv wt = cf * UP_IN(mapped, c * TAPS + d) + k[d];
        V_OUT(weights + (c * TAPS + d) * hw + p) = wt;
        s += wt;
    }
    V_OUT(degree + c * hw + p) = s;
    V_OUT(lambda0 + c * hw + p) = lambda_max * sigmoid_v(G_IN(G, 10 * c + 9));
}

/* Lambda of a later stage, eq. (15) as docs/MODEL.md §5 writes it, for component c:
 *     L = min(lambda_max, strength (xI^2 + xQ^2) / (o^2 + 1e-3)),  strength = 2 softplus(lam_c),
 * o the other component, read from the current GLR state x = (xI, xQ): within a stage I
 * is updated before Q's Lambda is computed (giga_tof_train.models.glr_paper).
 * Work-item (x / VW, y); writes plane c of `lambda`. */
__kernel void paper_lambda(__global const float *restrict x,        /* [2][H][W] */
                           __global float *restrict lambda,         /* [2][H][W] */
                           const int c, const float strength, const float lambda_max,
                           const int H, const int W)
{
    if (OUTSIDE((int)get_global_id(0) * VW, (int)get_global_id(1)))
        return;
    const int hw = H * W, p = get_global_id(1) * W + get_global_id(0) * VW;
    const floatv a = V(x + p), b = V(x + hw + p);
    const floatv o = c == 0 ? b : a;
    const floatv L = strength * (a * a + b * b) / (o * o + 1e-3f);
    V_OUT(lambda + c * hw + p) = L < lambda_max ? L : lambda_max;
}

/* One inner iteration of the paper's GLR, eq. (14), for component c:
 *     z'(p) = (x_c(p) + L_c(p) sum_d Wt_c[d](p) z_c(p + off_d)) / (1 + L_c(p) Dt_c(p)),
 * x the stage input x^{r-1}. `out` may be `x` itself on the last inner iteration (each
 * work-item reads x only at its own pixels before writing them), never `z`.
 * Work-item (x / VW, y). */
__kernel void paper_glr_iteration(__global const float *x,                 /* [2][H][W] */
                                  __global const float *restrict z,        /* [2][H][W] */
                                  __global const float *restrict weights,  /* [2][9][H][W] */
                                  __global const float *restrict degree,   /* [2][H][W] */
                                  __global const float *restrict lambda,   /* [2][H][W] */
                                  __global float *out,                     /* [2][H][W] */
                                  const int c, const int H, const int W)
{
    const int px = get_global_id(0) * VW, py = get_global_id(1);
    if (OUTSIDE(px, py))
        return;
    const int hw = H * W, p = py * W + px;
    const floatv s = stencil_sum(weights + c * TAPS * hw + p, z + c * hw, 0, py, px, H, W);
    const int i = c * hw + p;
    const floatv L = V(lambda + i);
    V_OUT(out + i) = (V(x + i) + L * s) / (1.0f + L * V(degree + i));
}

/* All n inner iterations of paper_glr_iteration for component c in one launch, over row
 * bands with halos as glr_fused (work-item: one band of BAND rows): z^0 = x_c, then
 * z^i = (x_c + L_c sum_d Wt_c[d] z^{i-1}(p + off_d)) / (1 + L_c Dt_c) on the band grown
 * by n - i rows each side, kept in two row buffers of `scratch`; z^n is written to plane
 * c of `out` ([2][H][W], not x: other bands still read x_c for their halos) and the band
 * copies its rows of the other component's plane from x, so `out` is the whole next state
 * (ops.paper_glr alternates two state buffers: no copy launch). */
#ifdef BAND
__kernel void paper_glr_fused(__global const float *restrict x,        /* [2][H][W] */
                              __global const float *restrict weights,  /* [2][9][H][W] */
                              __global const float *restrict degree,   /* [2][H][W] */
                              __global const float *restrict lambda,   /* [2][H][W] */
                              __global float *restrict out,            /* [2][H][W] */
                              __global float *restrict scratch,        /* [bands][2][BAND + 2n][W] */
                              const int c, const int n, const int H, const int W)
{
    const int band = get_global_id(0);
    const int hw = H * W, y0 = band * BAND, y1 = min(y0 + BAND, H);
    const int rows = BAND + 2 * n;
    const int other = (1 - c) * hw;
    for (int y = y0; y < y1; ++y)
        for (int px = 0; px < W; px += VW)
            V_OUT(out + other + y * W + px) = V(x + other + y * W + px);
    __global float *z[2];
    z[0] = scratch + band * 2 * rows * W;
    z[1] = z[0] + rows * W;
    for (int y = max(0, y0 - n); y < min(H, y1 + n); ++y)
        for (int px = 0; px < W; px += VW)
            V_OUT(z[0] + (y - y0 + n) * W + px) = V(x + c * hw + y * W + px);
    for (int it = 1; it <= n; ++it) {
        __global const float *src = z[(it - 1) & 1];
        __global float *dst = z[it & 1];
        for (int py = max(0, y0 - (n - it)); py < min(H, y1 + (n - it)); ++py)
            for (int px = 0; px < W; px += VW) {
                const int p = py * W + px;
                __global const float *wt = weights + c * TAPS * hw + p;
                const floatv s = stencil_sum(wt, src, y0 - n, py, px, H, W);
                const int i = c * hw + p;
                const floatv L = V(lambda + i);
                const floatv v = (V(x + i) + L * s) / (1.0f + L * V(degree + i));
                if (it < n)
                    V_OUT(dst + (py - y0 + n) * W + px) = v;
                else
                    V_OUT(out + i) = v;
            }
    }
}
#endif

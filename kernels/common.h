/* Shared by every kernel file (prepended by giga_tof_cl.runtime.kernel_source).
 *
 * Conventions of conv.cl, resample.cl, giga.cl and glr.cl:
 * - Exact grids. The wrappers (giga_tof_cl.ops, giga_ops) launch one work-item per unit
 *   of work (a pixel, an XT or VW run of a row, a row band) and pick local sizes that
 *   divide the global size (ops.local_2d), so no kernel compares its global id with the
 *   image size. A row that is not a whole number of runs finishes its tail inside the
 *   last work-item (conv.cl's partial tile, giga.cl load_row / store_row). Why not
 *   rounded-up grids with an early return: every kernel would carry a guard that only
 *   the padding work-items take, and those work-items would only idle.
 * - Loops are unrolled with _Pragma("unroll"), which also works inside macros (where
 *   #pragma cannot stand).
 * - TAPS is the 9 taps of the 3x3 graph stencil (below); a resampling table's taps per
 *   output are INTERP_TAPS (resample.cl), YT and GT (glr.cl).
 */
/* EXP(x): exp of a float or a float2/8/16, the builtin or (OWN_EXP = 1, -D from the wrappers
 * on CPU devices: giga_tof_cl.ops.own_exp_pays, which has the measurements) the one below,
 * written out so that it is inlined and vectorised with the kernel whatever the driver's
 * library does (the pip PoCL calls its exp out of line: 27 calls for a float8 in
 * stencil_softmax, its library being built for another CPU than the kernels). Cephes' expf: x = n ln2 + r (ln2 in two parts), a
 * degree-6 polynomial in r, 2^n as two exponent-field factors (so n = 128 does not
 * overflow); <= 1.01 ulp against 0.97 for the builtin; 0 below ln(FLT_MIN) (what the
 * builtin gives under -cl-denorms-are-zero), inf above ln(FLT_MAX), NaN stays NaN. The
 * rounding of n adds and subtracts 1.5 * 2^23, which holds without -cl-fast-relaxed-math. */
#if OWN_EXP
#define OWN_EXP_BODY(T, IT)                                                           \
    const T n = (x * 1.44269504088896341f + 12582912.0f) - 12582912.0f;               \
    const T r = (x - n * 0.693359375f) - n * -2.12194440e-4f;                         \
    T p = 1.9875691500e-4f;                                                           \
    p = p * r + 1.3981999507e-3f;                                                     \
    p = p * r + 8.3334519073e-3f;                                                     \
    p = p * r + 4.1665795894e-2f;                                                     \
    p = p * r + 1.6666665459e-1f;                                                     \
    p = p * r + 5.0000001201e-1f;                                                     \
    p = p * (r * r) + r + 1.0f;                                                       \
    const IT n1 = convert_##IT(n) >> 1, n2 = convert_##IT(n) - n1;                    \
    const T y = p * as_##T((n1 + 127) << 23) * as_##T((n2 + 127) << 23);              \
    return x < -87.33654f ? (T)0.0f : x > 88.72283f ? (T)INFINITY : y;
__attribute__((overloadable)) inline float own_exp(float x) { OWN_EXP_BODY(float, int) }
__attribute__((overloadable)) inline float2 own_exp(float2 x) { OWN_EXP_BODY(float2, int2) }
__attribute__((overloadable)) inline float8 own_exp(float8 x) { OWN_EXP_BODY(float8, int8) }
__attribute__((overloadable)) inline float16 own_exp(float16 x) { OWN_EXP_BODY(float16, int16) }
#define EXP own_exp
#else
#define EXP exp
#endif

#define LRELU_SLOPE 0.01f
inline float lrelu(float x) { return x > 0.0f ? x : LRELU_SLOPE * x; }

/* Blocked layout for conv activations: [ceil(C/16)][H+2][W+2][16], zero 1-px border. */
#define BLK(c, y, x, H, W) \
    (((((c) >> 4) * ((H) + 2) + ((y) + 1)) * ((W) + 2) + ((x) + 1)) * 16 + ((c) & 15))
/* The same with blocks of `lanes` channels: [ceil(C/lanes)][H+2][W+2][lanes] (the network
 * input's 2 channels in one 2-lane block: the first conv reads 1/8 of the bytes). */
#define BLK_LANES(c, y, x, H, W, lanes) \
    (((((c) / (lanes)) * ((H) + 2) + ((y) + 1)) * ((W) + 2) + ((x) + 1)) * (lanes) + ((c) % (lanes)))
/* Planar layout for everything else: [C][H][W], no padding. */
#define PL(c, y, x, H, W) ((((c) * (H)) + (y)) * (W) + (x))
/* 3x3 graph stencil taps, row-major: tap d = 3(dy+1) + (dx+1), dy, dx in -1..1. */
#define TAPS 9

/* REGION_FLOW(motion, rh, rw, cell, y, px, flow): the region motion [2][rh][rw] at row y
 * and the lanes' columns px (a floatv), bilinear between region centres `cell` pixels
 * apart, each coordinate clamped to the centres (docs/MODEL.md §8 (2)):
 * u = clamp((y + 0.5) / cell - 0.5, 0, rh - 1), j0 = floor(u), j1 = min(j0 + 1, rh - 1),
 * likewise along x per lane, the y step first; writes flow[0] (x) and flow[1] (y).
 * A macro: it expands in the kernel file's floatv / intv / GATHER (glr.cl temporal_inputs,
 * tof.cl temporal_confidence). One row of region centres (scalar), a column pair per lane. */
#define REGION_FLOW(motion, rh, rw, cell, y, px, flow)                                       \
    do {                                                                                      \
        float u_ = ((float)(y) + 0.5f) / (cell) - 0.5f;                                       \
        u_ = u_ < 0.0f ? 0.0f : (u_ > (float)((rh) - 1) ? (float)((rh) - 1) : u_);             \
        const int j0_ = (int)u_, j1_ = j0_ < (rh) - 1 ? j0_ + 1 : j0_;                          \
        const float my_ = u_ - (float)j0_;                                                    \
        floatv ux_ = ((px) + 0.5f) / (cell) - 0.5f;                                           \
        ux_ = ux_ < 0.0f ? 0.0f : (ux_ > (float)((rw) - 1) ? (float)((rw) - 1) : ux_);         \
        const floatv fi0_ = convert_floatv(convert_intv(ux_));                                \
        const floatv mx_ = ux_ - fi0_;                                                        \
        const intv i0_ = convert_intv(fi0_);                                                  \
        const intv i1_ = convert_intv(fi0_ < (float)((rw) - 1) ? fi0_ + 1.0f : fi0_);          \
        for (int c_ = 0; c_ < 2; ++c_) {                                                      \
            __global const float *row0_ = (motion) + (c_ * (rh) + j0_) * (rw);                \
            __global const float *row1_ = (motion) + (c_ * (rh) + j1_) * (rw);                \
            const floatv left_ = GATHER(row0_, i0_) * (1.0f - my_) + GATHER(row1_, i0_) * my_; \
            const floatv right_ = GATHER(row0_, i1_) * (1.0f - my_) + GATHER(row1_, i1_) * my_; \
            (flow)[c_] = left_ * (1.0f - mx_) + right_ * mx_;                                  \
        }                                                                                     \
    } while (0)

/* The sensor-space chain of a frame: network-space conversion (docs/MODEL.md §1) and
 * depth from denoised I/Q (paper §3; the trusted-depth method of giga_tof_cl/depth.py).
 * numpy twins: giga_tof_cl/tof.py and giga_tof_cl/depth.py; wrappers: giga_tof_cl/tof_ops.py.
 *
 * Buffers are float32. With P = H * W pixels a frame plane:
 *   I/Q        (F, 2, P)  I of frequency f at [f][0][p], Q at [f][1][p] (+ VW floats slack)
 *   padded     (PH, PW)   per-pixel planes of the depth stage with a zero border of
 *                         PAD = KDE_RADIUS pixels: PW = ceil(W / VW) VW + 2 PAD,
 *                         PH = H + 2 PAD; pixel (y, x) at (y + PAD) PW + x + PAD.
 *                         The border (and the columns from W to ceil(W / VW) VW) stay 0:
 *                         neighbours outside the image take no part in a stencil.
 *   output     (H, OW)    OW = ceil(W / VW) VW; the host reads the W x H rectangle.
 * Depth-stage kernels are vectorised along x (each work-item VW consecutive pixels of a
 * row as a floatv; VW -D, 8 or 1): PoCL does not vectorise across work-items here, and
 * its vector sqrt/log/exp cost about what one scalar call costs. Work-item (x / VW, y),
 * x is dimension 0. Sizes are kernel arguments; global sizes are rounded up to a local size
 * that does not depend on the image size (giga_tof_cl.ops.size_free_grid: PoCL compiles
 * a kernel once per local size), and work-items outside the image return at once.
 *
 * A pixel whose I or Q is not finite, or whose amplitude is zero at some frequency, is
 * unusable: amplitude 0, depth 0, confidence 0, invalid. No output is ever NaN. */

#define TWO_PI_F 6.283185307179586f

#ifndef VW
#define VW 1
#endif
#if VW == 8
typedef float8 floatv;
typedef int8 intv;
#define LANES ((intv)(0, 1, 2, 3, 4, 5, 6, 7))
#define convert_intv convert_int8
#define convert_floatv convert_float8
#elif VW == 1
typedef float floatv;
typedef int intv;
#define LANES 0
#define convert_intv convert_int
#define convert_floatv convert_float
#else
#error "VW must be 8 or 1"
#endif
typedef floatv floatv_u __attribute__((aligned(4)));  /* unaligned vector access */
#define INLINE inline __attribute__((always_inline))
/* OW: the width of the output planes, W rounded up to whole vectors */
#define OUTPUT_WIDTH(W) (((W) + VW - 1) / VW * VW)
INLINE floatv load_v(__global const float *p) { return *(__global const floatv_u *)p; }
INLINE void store_v(__global float *p, const floatv v) { *(__global floatv_u *)p = v; }

/* On PoCL (CPU) floor, fmin, fmax, fabs, isfinite are out-of-line library calls; these
 * plain-arithmetic forms compile inline. (Comparisons give 1 for scalars, -1 per lane for
 * vectors: results are combined with & and used only as conditions.) */
INLINE floatv floor_f(const floatv x)
{
    const floatv t = convert_floatv(convert_intv(x));
    return t > x ? t - 1.0f : t;
}
INLINE floatv abs_f(const floatv x) { return x < 0.0f ? -x : x; }
INLINE floatv min_f(const floatv a, const floatv b) { return a < b ? a : b; }
INLINE floatv max_f(const floatv a, const floatv b) { return a > b ? a : b; }
INLINE intv finite_f(const floatv x) { return (x - x) == 0.0f; }  /* NaN and +-Inf fail */

/* atan2(y, x) in radians, (-pi, pi]. The builtin is an out-of-line library call on PoCL
 * (about 15x the cost of the rest of these kernels); this is a polynomial on [0, 1] with
 * octant folding: Abramowitz & Stegun 4.4.49, |error| <= 2e-8 rad before float32 rounding. */
INLINE floatv atan2_poly(const floatv y, const floatv x)
{
    const floatv ax = abs_f(x), ay = abs_f(y);
    const floatv hi = max_f(ax, ay), lo = min_f(ax, ay);
    const floatv a = hi > 0.0f ? lo / hi : 0.0f;
    const floatv s = a * a;
    floatv r = 0.0028662257f;
    r = r * s - 0.0161657367f;
    r = r * s + 0.0429096138f;
    r = r * s - 0.0752896400f;
    r = r * s + 0.1065626393f;
    r = r * s - 0.1420889944f;
    r = r * s + 0.1999355085f;
    r = r * s - 0.3333314528f;
    r = (r * s + 1.0f) * a;
    r = ay > ax ? 1.57079632679489662f - r : r;
    r = x < 0.0f ? 3.14159265358979324f - r : r;
    return y < 0.0f ? -r : r;
}

/* Phase of (i, q) in cycles, [0, 1). */
INLINE floatv phase_cycles(const floatv i, const floatv q)
{
    floatv t = atan2_poly(q, i) * (1.0f / TWO_PI_F);
    t = t < 0.0f ? t + 1.0f : t;
    return t >= 1.0f ? 0.0f : t;  /* -tiny + 1 rounds to 1 */
}

/* ---- network space (docs/MODEL.md §1), I/Q (F, 2, P), in place allowed ---------------
 * m = |i| + |q|; compress factor 16 / (sqrt(m + 36) + 6), expand factor m / 256 + 3/4:
 * the algebraic forms of (16 sqrt(m + 36) - 96) / m and ((m/16 + 6)^2 - 36) / m without
 * the cancellation at small m (see tof.py). COMPANDING: 0 none, 1 sqrt. One work-item a
 * pixel of one frequency, grid (P, F): I and Q of a pixel are P apart. */
#ifdef COMPANDING
__kernel void to_network(__global const float *iq, __global float *out, const float scale,
                         const int P)
{
    const int p = get_global_id(0), f = get_global_id(1);
    if (p >= P)
        return;
    const size_t oi = (size_t)(2 * f) * P + p, oq = oi + P;
    float i = iq[oi], q = iq[oq];
#if COMPANDING == 1
    const float g = 16.0f / (sqrt((i < 0.0f ? -i : i) + (q < 0.0f ? -q : q) + 36.0f) + 6.0f);
    i *= g;
    q *= g;
#endif
    out[oi] = i * scale;
    out[oq] = q * scale;
}

__kernel void from_network(__global const float *iq, __global float *out, const float scale,
                           const int P)
{
    const int p = get_global_id(0), f = get_global_id(1);
    if (p >= P)
        return;
    const size_t oi = (size_t)(2 * f) * P + p, oq = oi + P;
    const float inv_scale = 1.0f / scale;
    float i = iq[oi] * inv_scale, q = iq[oq] * inv_scale;
#if COMPANDING == 1
    const float g = ((i < 0.0f ? -i : i) + (q < 0.0f ? -q : q)) * (1.0f / 256.0f) + 0.75f;
    i *= g;
    q *= g;
#endif
    out[oi] = i;
    out[oq] = q;
}
#endif

/* ---- wrap-count hypotheses (method: docstrings of tof.unwrap and depth.hypotheses) -----
 * Per pixel: with t_k the phase in cycles, enumerate the finest frequency's wrap count n;
 * every other frequency takes the nearest wrap; d = sum_k ls_weight[k] (t_k + n_k) is the
 * least-squares depth, sum_k (t_k + n_k - d / R_k)^2 its residual (cycles^2). */
#ifdef NUM_CANDIDATES
__constant float unit_range[NUM_FREQS] = {UNIT_RANGES};  /* c / (2 f_k), m per cycle */
__constant float inv_range[NUM_FREQS] = {INV_RANGES};
__constant float ls_weight[NUM_FREQS] = {LS_WEIGHTS};

/* Sensor I/Q (F, 2, P) before the network -> usable (P + VW slack): 1 where some I or Q
 * is non-zero. Engine.denoise zeroes the input pixels it cannot use (engine.unusable_pixels)
 * before the upload, so this marks exactly the pixels the depth stage may use: the
 * network's output at a zeroed pixel is an interpolation and must not vote. */
__kernel void input_usable(__global const float *iq, __global float *usable, const int P)
{
    const int p = get_global_id(0);
    if (p >= P)
        return;
    int any = 0;
    for (int k = 0; k < 2 * NUM_FREQS; ++k)
        any = any | (iq[(size_t)k * P + p] != 0.0f);
    usable[p] = any ? 1.0f : 0.0f;
}

/* The VW pixels at row y, columns x.. of I/Q: phases t (cycles), amplitudes (0 unusable),
 * usable mask (non-zero where the input was usable, every frequency is finite with
 * non-zero amplitude and the column is inside the image). */
INLINE intv read_pixels(__global const float *iq, __global const float *input, const int P,
                        const int W, const int x, const int y, floatv *t, floatv *amp)
{
    intv usable = ((x + LANES) < W) & (load_v(input + y * W + x) > 0.0f);
    for (int k = 0; k < NUM_FREQS; ++k) {
        const floatv i = load_v(iq + (size_t)(2 * k) * P + y * W + x);
        const floatv q = load_v(iq + (size_t)(2 * k + 1) * P + y * W + x);
        const intv ok = finite_f(i) & finite_f(q);
        const floatv i0 = ok ? i : 0.0f, q0 = ok ? q : 0.0f;
        amp[k] = sqrt(i0 * i0 + q0 * q0);
        t[k] = phase_cycles(i0, q0);
        usable = usable & ok & (amp[k] > 0.0f);
    }
    return usable;
}

/* The two hypotheses of smallest residual (ties keep the smaller wrap count first). */
INLINE void best_two(const floatv *t, floatv *d0, floatv *r0, floatv *d1, floatv *r1)
{
    *r0 = INFINITY; *r1 = INFINITY; *d0 = 0.0f; *d1 = 0.0f;
    _Pragma("unroll")
    for (int n = 0; n < NUM_CANDIDATES; ++n) {
        const floatv hypothesis = (t[FINEST] + (float)n) * unit_range[FINEST];
        floatv u[NUM_FREQS];
        floatv d = 0.0f;
        _Pragma("unroll")
        for (int k = 0; k < NUM_FREQS; ++k) {
            u[k] = t[k] + (k == FINEST ? (floatv)(float)n
                                       : floor_f(hypothesis * inv_range[k] - t[k] + 0.5f));
            d += ls_weight[k] * u[k];
        }
        floatv res = 0.0f;
        _Pragma("unroll")
        for (int k = 0; k < NUM_FREQS; ++k) {
            const floatv e = u[k] - d * inv_range[k];
            res += e * e;
        }
        const intv first = res < *r0, second = (res < *r1) & !first;
        *r1 = first ? *r0 : (second ? res : *r1);
        *d1 = first ? *d0 : (second ? d : *d1);
        *r0 = first ? res : *r0;
        *d0 = first ? d : *d0;
    }
}

/* Per-pixel unwrapping (unwrap="pixel", tof.unwrap): depth of the best hypothesis,
 * confidence 1 - sqrt(r0 / r1), valid = usable and confidence >= min_confidence.
 * Outputs (H, OW). */
__kernel void phase_unwrap_iq(__global const float *iq, __global const float *input,
                              __global float *depth, __global float *confidence,
                              __global float *valid, const float min_confidence, const int W,
                              const int H)
{
    const int x = get_global_id(0) * VW, y = get_global_id(1);
    const int P = W * H, OW = OUTPUT_WIDTH(W);
    if (x >= OW || y >= H)
        return;
    floatv t[NUM_FREQS], amp[NUM_FREQS];
    const intv usable = read_pixels(iq, input, P, W, x, y, t, amp);
    floatv d0, r0, d1, r1;
    best_two(t, &d0, &r0, &d1, &r1);
    floatv conf = 1.0f;
    if (NUM_CANDIDATES > 1)
        conf = r1 > 0.0f ? 1.0f - sqrt(min_f(r0 / r1, 1.0f)) : 0.0f;
    const intv ok = usable & (conf >= min_confidence);
    store_v(depth + y * OW + x, ok ? min_f(max_f(d0, 0.0f), MAX_RANGE) : 0.0f);
    store_v(confidence + y * OW + x, ok ? conf : 0.0f);
    store_v(valid + y * OW + x, ok ? (floatv)1.0f : (floatv)0.0f);
}

/* unwrap="kde", step 1: the two hypotheses (hyp_depth, hyp_residual: 2 padded planes
 * each) and the mean amplitude (padded) of every pixel. */
__kernel void unwrap_hypotheses(__global const float *iq, __global const float *input,
                                __global float *hyp_depth, __global float *hyp_residual,
                                __global float *amplitude, const int W, const int H)
{
    const int x = get_global_id(0) * VW, y = get_global_id(1);
    const int P = W * H, PW = OUTPUT_WIDTH(W) + 2 * PAD;
    if (x >= W || y >= H)
        return;
    const int plane = (H + 2 * PAD) * PW, o = (y + PAD) * PW + x + PAD;
    floatv t[NUM_FREQS], amp[NUM_FREQS];
    const intv usable = read_pixels(iq, input, P, W, x, y, t, amp);
    floatv d0, r0, d1, r1;
    best_two(t, &d0, &r0, &d1, &r1);
    if (NUM_CANDIDATES == 1) { d1 = d0; r1 = NO_HYPOTHESIS; }
    floatv amp_sum = 0.0f;
    for (int k = 0; k < NUM_FREQS; ++k)
        amp_sum += amp[k];
    store_v(hyp_depth + o, usable ? min_f(max_f(d0, 0.0f), MAX_RANGE) : 0.0f);
    store_v(hyp_depth + plane + o, usable ? min_f(max_f(d1, 0.0f), MAX_RANGE) : 0.0f);
    store_v(hyp_residual + o, usable ? r0 : 0.0f);
    store_v(hyp_residual + plane + o, usable ? r1 : 0.0f);
    store_v(amplitude + o, usable ? amp_sum * (1.0f / NUM_FREQS) : 0.0f);
}
#endif

/* ---- unwrap="kde", steps 2 and 3 ------------------------------------------------------- */
#ifdef KDE_RADIUS
/* k(u) = max(0, 1 - u/4)^4, the compact stand-in for exp(-u) */
INLINE floatv kde_k(const floatv u)
{
    floatv v = max_f(1.0f - 0.25f * u, 0.0f);
    v = v * v;
    return v * v;
}

/* Spatial weights g over the (2 KDE_RADIUS + 1)^2 window, row-major from (-R, -R). */
__constant float kde_spatial[(2 * KDE_RADIUS + 1) * (2 * KDE_RADIUS + 1)] = {KDE_SPATIAL};

/* Step 2, the kernel-density vote (depth.kde_vote): padded inputs -> padded depth,
 * margin, residual of the chosen hypothesis. */
__kernel void unwrap_kde(__global const float *hyp_depth, __global const float *hyp_residual,
                         __global const float *amplitude, __global float *depth,
                         __global float *margin, __global float *residual, const int W,
                         const int H)
{
    const int x = get_global_id(0) * VW, y = get_global_id(1);
    const int PW = OUTPUT_WIDTH(W) + 2 * PAD;
    if (x >= W || y >= H)
        return;
    const int plane = (H + 2 * PAD) * PW, o = (y + PAD) * PW + x + PAD;
    const floatv d0 = load_v(hyp_depth + o), d1 = load_v(hyp_depth + plane + o);
    floatv s0 = 0.0f, s1 = 0.0f;
    for (int dy = -KDE_RADIUS; dy <= KDE_RADIUS; ++dy) {
        _Pragma("unroll")
        for (int dx = -KDE_RADIUS; dx <= KDE_RADIUS; ++dx) {
            const int q = o + dy * PW + dx;
            const float g = kde_spatial[(dy + KDE_RADIUS) * (2 * KDE_RADIUS + 1) + dx + KDE_RADIUS];
            const floatv a = g * load_v(amplitude + q);
            const floatv v0 = a * kde_k(load_v(hyp_residual + q) * INV_2S2);
            const floatv v1 = a * kde_k(load_v(hyp_residual + plane + q) * INV_2S2);
            const floatv q0 = load_v(hyp_depth + q), q1 = load_v(hyp_depth + plane + q);
            floatv e;
            e = d0 - q0; s0 += v0 * kde_k(e * e * INV_2H2);
            e = d0 - q1; s0 += v1 * kde_k(e * e * INV_2H2);
            e = d1 - q0; s1 += v0 * kde_k(e * e * INV_2H2);
            e = d1 - q1; s1 += v1 * kde_k(e * e * INV_2H2);
        }
    }
    const intv usable = load_v(amplitude + o) > 0.0f;
    const intv second = s1 > s0;
    const floatv hi = max_f(s0, s1), lo = min_f(s0, s1);
    const floatv r = second ? load_v(hyp_residual + plane + o) : load_v(hyp_residual + o);
    store_v(depth + o, usable ? (second ? d1 : d0) : 0.0f);
    store_v(margin + o, (usable & (hi + lo > 0.0f)) ? (hi - lo) / (hi + lo) : 0.0f);
    store_v(residual + o, usable ? r : 0.0f);
}

/* Step 3, the confidence (depth.confidence_features, depth.confidence) and the delivered
 * depth (depth.refine): padded inputs -> outputs (H, OW): depth (0 where invalid),
 * confidence, valid (1/0). calibration = bias, then one weight per feature in
 * depth.FEATURES order (a buffer, so that models share the program). */
__kernel void depth_confidence(__global const float *kde_depth, __global const float *margin,
                               __global const float *residual, __global const float *amplitude,
                               __constant float *calibration, __global float *depth,
                               __global float *confidence, __global float *valid,
                               const float min_confidence, const int W, const int H)
{
    const int x = get_global_id(0) * VW, y = get_global_id(1);
    const int OW = OUTPUT_WIDTH(W), PW = OW + 2 * PAD;
    if (x >= OW || y >= H)
        return;
    const int o = (y + PAD) * PW + x + PAD;
    const floatv d = load_v(kde_depth + o), a = load_v(amplitude + o);
    floatv brightest = 0.0f, spread = 0.0f, num = 0.0f, den = 0.0f;
    for (int dy = -KDE_RADIUS; dy <= KDE_RADIUS; ++dy) {
        _Pragma("unroll")
        for (int dx = -KDE_RADIUS; dx <= KDE_RADIUS; ++dx) {
            const int q = o + dy * PW + dx;
            const floatv aq = load_v(amplitude + q), dq = load_v(kde_depth + q);
            const floatv e = d - dq;
            const floatv wq = kde_spatial[(dy + KDE_RADIUS) * (2 * KDE_RADIUS + 1) + dx + KDE_RADIUS]
                              * aq * kde_k(e * e * INV_2R2);
            num += wq * dq;
            den += wq;
            if (dy >= -1 && dy <= 1 && dx >= -1 && dx <= 1) {   /* the 3x3 features */
                brightest = max_f(brightest, aq);
                spread = max_f(spread, aq > 0.0f ? abs_f(e) : 0.0f);
            }
        }
    }
    const floatv ratio = a / max_f(brightest, RATIO_FLOOR);
    spread = spread / max_f(d, DEPTH_FLOOR);
    __constant const float *w = calibration + 1;
    const floatv z = calibration[0] + w[0] * log(a + AMPLITUDE_FLOOR) + w[1] * ratio
                     + w[2] * spread + w[3] * (1.0f - ratio) * spread
                     + w[4] * load_v(margin + o)
                     + w[5] * log(load_v(residual + o) + RESIDUAL_FLOOR);
    const intv usable = a > 0.0f;
    const int out = y * OW + x;
#ifdef LOGIT_RANGE
    /* temporal_confidence decides validity: the refined depth of every usable pixel, the
     * clamped logit in `confidence` and usable (1/0) in `valid` */
    store_v(depth + out, usable ? num / den : 0.0f);
    store_v(confidence + out, usable ? min_f(max_f(z, -LOGIT_RANGE), LOGIT_RANGE) : -LOGIT_RANGE);
    store_v(valid + out, usable ? (floatv)1.0f : (floatv)0.0f);
#else
    const floatv c = usable ? 1.0f / (1.0f + exp(-z)) : 0.0f;
    const intv ok = usable & (c >= min_confidence);
    store_v(depth + out, ok ? num / den : 0.0f);   /* den >= the pixel's own a > 0 */
    store_v(confidence + out, c);
    store_v(valid + out, ok ? (floatv)1.0f : (floatv)0.0f);
#endif
}
#endif

#ifdef LOGIT_RANGE
__constant float temporal_g[9] = {TEMPORAL_G};

#if VW == 8
#define GATHER(p, i) ((floatv)((p)[(i).s0], (p)[(i).s1], (p)[(i).s2], (p)[(i).s3], \
                               (p)[(i).s4], (p)[(i).s5], (p)[(i).s6], (p)[(i).s7]))
#define FROM_LEFT(l, v) ((floatv)((l), (v).s0123, (v).s456))
#define FROM_RIGHT(v, r) ((floatv)((v).s1234, (v).s567, (r)))
#else
#define GATHER(p, i) ((p)[i])
#define FROM_LEFT(l, v) (l)
#define FROM_RIGHT(v, r) (r)
#endif

/* G3's row of a plane row at the lanes px: their left, own and right values, columns
 * clamped into [0, W - 1] (the last real column is its own right neighbour; lanes past it
 * are not output) */
INLINE floatv g3_row(__global const float *row, const int x, const floatv px, const int W,
                     const int OW, const float gl, const float gm, const float gr)
{
    const floatv mid = load_v(row + x);
    const floatv left = FROM_LEFT(row[x > 0 ? x - 1 : 0], mid);
    floatv right = FROM_RIGHT(mid, row[x + VW < OW ? x + VW : OW - 1]);
    right = px >= (float)(W - 1) ? mid : right;
    return gl * left + gm * mid + gr * right;
}

/* p + f clamped into [0, n - 1], as a whole sample index (in float) and a weight of the
 * next: the fraction from f alone (p + f in float keeps only ~3e-5 px of it at p ~ 300) */
INLINE floatv split_offset(const floatv p, const floatv f, const int n, floatv *weight)
{
    const floatv whole = floor_f(f);
    const floatv i0 = p + whole;
    *weight = i0 < 0.0f ? 0.0f : (i0 >= (float)(n - 1) ? 0.0f : f - whole);
    return i0 < 0.0f ? 0.0f : (i0 > (float)(n - 1) ? (float)(n - 1) : i0);
}

/* giga-tof-st's temporal confidence (depth.temporal_confidence, docs/DEPTH.md §4), after
 * depth_confidence's LOGIT_RANGE form (logit z in `logit`, usable in `valid`):
 *     s = (1 - beta) G3(z) + beta previous(p + F(p))     (has_previous; else s = G3(z)),
 * G3 over the 3x3 neighbours with clamped indices, F the region motion [2][rh][rw]
 * bilinear between region centres `cell` px apart (as glr.cl temporal_inputs), the
 * previous state sampled bilinearly at the point clamped into the image. Writes s to
 * `state`, the confidence sigmoid(s) (at most the pixel's own sigmoid(z) where that is
 * below `floor_c`), validity, and depth 0 where invalid. Planes (H, OW); work-item
 * (x / VW, y); the warp's corners are gathered lane by lane. */
__kernel void temporal_confidence(__global const float *restrict logit,
                                  __global const float *restrict previous,
                                  __global const float *restrict motion,
                                  __global float *restrict state, __global float *restrict depth,
                                  __global float *restrict confidence,
                                  __global float *restrict valid, const int rh, const int rw,
                                  const float cell, const float beta, const float floor_c,
                                  const float min_confidence, const int has_previous,
                                  const int W, const int H)
{
    const int x = get_global_id(0) * VW, y = get_global_id(1);
    const int OW = OUTPUT_WIDTH(W);
    if (x >= OW || y >= H)
        return;
    const int o = y * OW + x;
    const floatv px = (float)x + convert_floatv(LANES);
    floatv s = 0.0f;
    for (int dy = -1; dy <= 1; ++dy) {
        const int qy = y + dy < 0 ? 0 : (y + dy > H - 1 ? H - 1 : y + dy);
        __constant const float *g = temporal_g + (dy + 1) * 3;
        s += g3_row(logit + qy * OW, x, px, W, OW, g[0], g[1], g[2]);
    }
    if (has_previous) {
        floatv f[2];
        REGION_FLOW(motion, rh, rw, cell, y, px, f);
        floatv lx, ly;
        const floatv fx0 = split_offset(px, f[0], W, &lx);
        const floatv fy0 = split_offset((floatv)(float)y, f[1], H, &ly);
        const floatv fx1 = fx0 < (float)(W - 1) ? fx0 + 1.0f : fx0;
        const floatv fy1 = fy0 < (float)(H - 1) ? fy0 + 1.0f : fy0;
        const intv r0 = convert_intv(fy0) * OW, r1 = convert_intv(fy1) * OW;
        const intv c0 = convert_intv(fx0), c1 = convert_intv(fx1);
        const floatv top = (1.0f - lx) * GATHER(previous, r0 + c0) + lx * GATHER(previous, r0 + c1);
        const floatv bottom = (1.0f - lx) * GATHER(previous, r1 + c0) + lx * GATHER(previous, r1 + c1);
        s = (1.0f - beta) * s + beta * ((1.0f - ly) * top + ly * bottom);
    }
    store_v(state + o, s);
    const intv usable = load_v(valid + o) > 0.5f;
    const floatv own = 1.0f / (1.0f + exp(-load_v(logit + o))), smoothed = 1.0f / (1.0f + exp(-s));
    const floatv c = usable ? (own < floor_c ? min_f(own, smoothed) : smoothed) : 0.0f;
    const intv ok = usable & (c >= min_confidence);
    store_v(confidence + o, c);
    store_v(valid + o, ok ? (floatv)1.0f : (floatv)0.0f);
    store_v(depth + o, ok ? load_v(depth + o) : 0.0f);
}
#endif

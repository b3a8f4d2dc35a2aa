/* ToF physics (paper §3, DATA.md): the OpenCL twins of giga_tof_cl/tof.py.
 *
 * Buffers are planar float32. With P = H * W pixels a frame plane:
 *   I/Q          (F, 2, P)  I of frequency f at [f][0][p], Q at [f][1][p]
 *   samples      (F, N, P)  correlation sample of phase step k at [f][k][p]
 *   per-freq     (F, P)     phase, depth, amplitude
 *   per-pixel    (P)        unwrapped depth, confidence, valid (1.0 / 0.0)
 * Elementwise kernels run on a (P rounded up, F) grid; dimension 0 is the pixel, so x is
 * the vectorised axis on PoCL. Constants arrive as -D (giga_tof_cl/tof_ops.py builds them);
 * each section below exists only when its constants are defined.
 *
 * A pixel whose I or Q is not finite, or whose amplitude is zero, gets phase, depth and
 * amplitude 0 and is invalid after unwrapping: no output is ever NaN. */

#define TWO_PI_F 6.283185307179586f

/* On PoCL (CPU) floor, fmin, fmax, fabs, isfinite are out-of-line library calls
 * (POCL_VECTORIZER_REMARKS=1 shows them); these plain-arithmetic forms compile inline.
 * sqrt (and native_sqrt) remain calls: the cost left in the unwrapping kernels. */
#define INLINE inline __attribute__((always_inline))
INLINE float floor_f(float x) { const float t = (float)(int)x; return t > x ? t - 1.0f : t; }
INLINE float abs_f(float x) { return x < 0.0f ? -x : x; }
INLINE float min_f(float a, float b) { return a < b ? a : b; }
INLINE float max_f(float a, float b) { return a > b ? a : b; }
INLINE int finite_f(float x) { return (x - x) == 0.0f; }  /* NaN and +-Inf give NaN */

/* atan2(y, x) in radians, (-pi, pi]. The builtin is an out-of-line library call on PoCL
 * (about 15x the cost of the rest of these kernels); this is a polynomial on [0, 1] with
 * octant folding: Abramowitz & Stegun 4.4.49, |error| <= 2e-8 rad before float32 rounding. */
INLINE float atan2_poly(float y, float x)
{
    const float ax = abs_f(x), ay = abs_f(y);
    const float hi = max_f(ax, ay), lo = min_f(ax, ay);
    const float a = hi > 0.0f ? lo / hi : 0.0f;
    const float s = a * a;
    float r = 0.0028662257f;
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

/* Phase of (i, q) in cycles, [0, 1). (Amplitudes use sqrt(i*i + q*q), not hypot(): hypot is
 * also an out-of-line call, and sensor counts are far from float32 overflow.) */
INLINE float phase_cycles(float i, float q)
{
    float t = atan2_poly(q, i) * (1.0f / TWO_PI_F);
    t = t < 0.0f ? t + 1.0f : t;
    return t >= 1.0f ? 0.0f : t;  /* -tiny + 1 rounds to 1 */
}

/* ---- eq. (3): N-step correlation samples -> I/Q ------------------------------------- */
#ifdef NUM_STEPS
__constant float step_cos[NUM_STEPS] = {STEP_COS};
__constant float step_sin[NUM_STEPS] = {STEP_SIN};

__kernel void correlation_to_iq(__global const float *samples, __global float *iq, const int P)
{
    const int p = get_global_id(0);
    const int f = get_global_id(1);
    if (p >= P) return;
    __global const float *c = samples + (size_t)f * NUM_STEPS * P + p;
    float i = 0.0f, q = 0.0f;
    for (int k = 0; k < NUM_STEPS; ++k) {
        const float ck = c[(size_t)k * P];
        i += step_cos[k] * ck;
        q -= step_sin[k] * ck;
    }
    iq[(size_t)(2 * f) * P + p] = i;
    iq[(size_t)(2 * f + 1) * P + p] = q;
}
#endif

/* ---- eq. (4) and its inverse, per frequency ------------------------------------------ */
#ifdef NUM_FREQS
/* metres per phase cycle, c / (2 f_k), and its inverse */
__constant float unit_range[NUM_FREQS] = {UNIT_RANGES};
__constant float inv_range[NUM_FREQS] = {INV_RANGES};

__kernel void iq_to_phase_depth_amplitude(__global const float *iq, __global float *phase,
                                          __global float *depth, __global float *amplitude,
                                          const int P)
{
    const int p = get_global_id(0);
    const int f = get_global_id(1);
    if (p >= P) return;
    float i = iq[(size_t)(2 * f) * P + p];
    float q = iq[(size_t)(2 * f + 1) * P + p];
    if (!(finite_f(i) && finite_f(q))) { i = 0.0f; q = 0.0f; }
    const float t = phase_cycles(i, q);
    const size_t o = (size_t)f * P + p;
    phase[o] = t * TWO_PI_F;
    depth[o] = t * unit_range[f];
    amplitude[o] = sqrt(i * i + q * q);
}

/* Synthesis: depth (P) and amplitude (F, P) -> I/Q (F, 2, P); phase from the fractional
 * cycle count so long ranges keep precision. */
__kernel void depth_amplitude_to_iq(__global const float *depth, __global const float *amplitude,
                                    __global float *iq, const int P)
{
    const int p = get_global_id(0);
    const int f = get_global_id(1);
    if (p >= P) return;
    const float cycles = depth[p] * inv_range[f];
    const float phi = (cycles - floor_f(cycles)) * TWO_PI_F;
    const float a = amplitude[(size_t)f * P + p];
    iq[(size_t)(2 * f) * P + p] = a * cos(phi);
    iq[(size_t)(2 * f + 1) * P + p] = a * sin(phi);
}
#endif

/* ---- multi-frequency phase unwrapping (method: docstring of tof.unwrap) --------------- */
#ifdef NUM_CANDIDATES
/* d = sum_k ls_weight[k] * (t_k + n_k) is the least-squares depth of the unwrapped phases */
__constant float ls_weight[NUM_FREQS] = {LS_WEIGHTS};

/* t: phase in cycles per frequency; amp: amplitude per frequency; finite: all inputs finite */
INLINE void unwrap_pixel(const float *t, const float *amp, const int finite,
                         const float min_amplitude, const float min_amplitude_sum,
                         const float min_confidence, __global float *depth_out,
                         __global float *confidence_out, __global float *valid_out)
{
    float best = INFINITY, second = INFINITY, depth = 0.0f;
    /* fully unrolled (trip counts are -D constants) so t, u and amp stay in registers */
#pragma unroll
    for (int n = 0; n < NUM_CANDIDATES; ++n) {
        /* hypothesis from the finest frequency's n-th wrap; the others take the nearest wrap */
        const float hypothesis = (t[FINEST] + (float)n) * unit_range[FINEST];
        float u[NUM_FREQS];
        float d = 0.0f;
#pragma unroll
        for (int k = 0; k < NUM_FREQS; ++k) {
            const float wraps = k == FINEST ? (float)n
                                            : floor_f(hypothesis * inv_range[k] - t[k] + 0.5f);
            u[k] = t[k] + wraps;
            d += ls_weight[k] * u[k];
        }
        float res = 0.0f;
#pragma unroll
        for (int k = 0; k < NUM_FREQS; ++k) {
            const float e = u[k] - d * inv_range[k];
            res += e * e;
        }
        if (res < best) { second = best; best = res; depth = d; }
        else if (res < second) { second = res; }
    }
    float confidence = 1.0f;
    if (NUM_CANDIDATES > 1)
        confidence = second > 0.0f ? 1.0f - sqrt(min_f(best / second, 1.0f)) : 0.0f;

    int valid = finite && confidence >= min_confidence;
    float amp_sum = 0.0f;
    for (int k = 0; k < NUM_FREQS; ++k) {
        valid = valid && amp[k] > min_amplitude;
        amp_sum += amp[k];
    }
    valid = valid && amp_sum >= min_amplitude_sum;
    depth = min_f(max_f(depth, 0.0f), MAX_RANGE);
    *depth_out = valid ? depth : 0.0f;
    *confidence_out = valid ? confidence : 0.0f;
    *valid_out = valid ? 1.0f : 0.0f;
}

/* phases (F, P) radians, amplitudes (F, P) -> depth, confidence, valid (P) */
__kernel void phase_unwrap(__global const float *phases, __global const float *amplitudes,
                           __global float *depth, __global float *confidence,
                           __global float *valid, const float min_amplitude,
                           const float min_amplitude_sum, const float min_confidence,
                           const int P)
{
    const int p = get_global_id(0);
    if (p >= P) return;
    float t[NUM_FREQS], amp[NUM_FREQS];
    int finite = 1;
    for (int k = 0; k < NUM_FREQS; ++k) {
        const float phi = phases[(size_t)k * P + p];
        const float a = amplitudes[(size_t)k * P + p];
        const int ok = finite_f(phi) && finite_f(a);
        finite = finite && ok;
        const float c = ok ? phi * (1.0f / TWO_PI_F) : 0.0f;
        const float frac = c - floor_f(c);
        t[k] = frac >= 1.0f ? 0.0f : frac;
        amp[k] = ok ? a : 0.0f;
    }
    unwrap_pixel(t, amp, finite, min_amplitude, min_amplitude_sum, min_confidence,
                 depth + p, confidence + p, valid + p);
}

/* Fused eq. (4) + unwrapping: I/Q (F, 2, P) -> depth, confidence, valid (P). */
__kernel void phase_unwrap_iq(__global const float *iq, __global float *depth,
                              __global float *confidence, __global float *valid,
                              const float min_amplitude, const float min_amplitude_sum,
                              const float min_confidence, const int P)
{
    const int p = get_global_id(0);
    if (p >= P) return;
    float t[NUM_FREQS], amp[NUM_FREQS];
    int finite = 1;
    for (int k = 0; k < NUM_FREQS; ++k) {
        const float i = iq[(size_t)(2 * k) * P + p];
        const float q = iq[(size_t)(2 * k + 1) * P + p];
        const int ok = finite_f(i) && finite_f(q);
        finite = finite && ok;
        t[k] = ok ? phase_cycles(i, q) : 0.0f;
        amp[k] = ok ? sqrt(i * i + q * q) : 0.0f;
    }
    unwrap_pixel(t, amp, finite, min_amplitude, min_amplitude_sum, min_confidence,
                 depth + p, confidence + p, valid + p);
}
#endif

/* ---- network space (MODEL.md §1), I/Q (F, 2, P), in place allowed ---------------------
 * m = |i| + |q|; compress factor 16 / (sqrt(m + 36) + 6), expand factor m / 256 + 3/4:
 * the algebraic forms of MODEL.md's (16 sqrt(m + 36) - 96) / m and ((m/16 + 6)^2 - 36) / m
 * without the cancellation at small m (see tof.py). COMPANDING: 0 none, 1 sqrt. */
#ifdef COMPANDING
__kernel void to_network(__global const float *iq, __global float *out, const float scale,
                         const int P)
{
    const int p = get_global_id(0);
    const int f = get_global_id(1);
    if (p >= P) return;
    const size_t oi = (size_t)(2 * f) * P + p, oq = oi + P;
    float i = iq[oi], q = iq[oq];
#if COMPANDING == 1
    const float g = 16.0f / (sqrt(abs_f(i) + abs_f(q) + 36.0f) + 6.0f);
    i *= g;
    q *= g;
#endif
    out[oi] = i * scale;
    out[oq] = q * scale;
}

__kernel void from_network(__global const float *iq, __global float *out, const float scale,
                           const int P)
{
    const int p = get_global_id(0);
    const int f = get_global_id(1);
    if (p >= P) return;
    const size_t oi = (size_t)(2 * f) * P + p, oq = oi + P;
    const float inv_scale = 1.0f / scale;
    float i = iq[oi] * inv_scale, q = iq[oq] * inv_scale;
#if COMPANDING == 1
    const float g = (abs_f(i) + abs_f(q)) * (1.0f / 256.0f) + 0.75f;
    i *= g;
    q *= g;
#endif
    out[oi] = i;
    out[oq] = q;
}
#endif

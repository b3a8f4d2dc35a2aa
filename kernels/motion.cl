/* giga-tof-st's region motion (docs/MODEL.md §8 (2)): where frame t-1 holds what frame t
 * holds, one displacement per region of REGION x REGION pixels at H/2, found by block
 * matching the two frames' network-space I/Q:
 *
 *   motion_pool     the padded frame (PL [2][H][W]) averaged over 2x2 (H/2) into a plane
 *                   with an edge-replicated border of RADIUS pixels, [2][h2 + 2R][w2 + 2R];
 *                   a stream keeps the previous frame's (giga_tof_cl.network);
 *   region_costs    C_k = mean over the region's pixels p of |a(p) - b(p + k)|^2 for every
 *                   offset k = (dx, dy) in [-R, R]^2 (b at a clamped position: the border);
 *   region_softmax  the soft-argmin 2 sum_k softmax_k(-(C_k - C_min) / (beta C_min + 1e-20)) k,
 *                   in full-resolution pixels.
 *
 * The sums run in the reference's order (per pixel the I then the Q square, pixels row by
 * row), so that the costs, which a temperature of 0.02 C_min magnifies, stay close to
 * torch's. Build constants (-D, giga_tof_cl.giga_ops): RADIUS, REGION, POOL (= 2).
 * Grids are rounded up (ops.size_free_grid): every kernel checks its ids.
 */

#define SIDE (2 * RADIUS + 1)
#define OFFSETS (SIDE * SIDE)
typedef float8 float8_u __attribute__((aligned(4)));   /* unaligned vector access */

/* Work-item (x / POOL_XT, y) of the bordered H/2 plane: POOL_XT pooled pixels. Inside
 * the image (POOL 2) they are two rows of 2 POOL_XT input pixels as float16 vectors,
 * summed in the scalar order ((x00 + x01) + x10) + x11; the replicated border pixel by
 * pixel. Measured at 320x240: 0.25x the time of one pooled pixel a work-item (bitwise
 * equal). */
#define POOL_XT 8
typedef float16 float16_u __attribute__((aligned(4)));
/* vec_type_hint: the work-item is the vector (Intel's CPU runtime: 7x; docs/ENGINE.md) */
__kernel __attribute__((vec_type_hint(float16))) void motion_pool(__global const float *restrict x,        /* PL [2][H][W] */
                          __global float *restrict pooled,         /* [2][h2 + 2R][w2 + 2R] */
                          const int H, const int W)
{
    const int px0 = get_global_id(0) * POOL_XT, py = get_global_id(1);
    const int h2 = H / POOL, w2 = W / POOL, pw = w2 + 2 * RADIUS, ph = h2 + 2 * RADIUS;
    if (px0 >= pw || py >= ph)
        return;
    const int sy = clamp(py - RADIUS, 0, h2 - 1);
#if POOL == 2
    if (px0 >= RADIUS && px0 + POOL_XT <= RADIUS + w2) {
        for (int c = 0; c < 2; ++c) {
            __global const float *p = x + (c * H + 2 * sy) * W + 2 * (px0 - RADIUS);
            const float16 r0 = *(__global const float16_u *)p;
            const float16 r1 = *(__global const float16_u *)(p + W);
            *(__global float8_u *)(pooled + (c * ph + py) * pw + px0) =
                (((r0.even + r0.odd) + r1.even) + r1.odd) / 4.0f;
        }
        return;
    }
#endif
    for (int px = px0; px < min(px0 + POOL_XT, pw); ++px) {
        const int sx = clamp(px - RADIUS, 0, w2 - 1);
        for (int c = 0; c < 2; ++c) {
            __global const float *p = x + (c * H + POOL * sy) * W + POOL * sx;
            float s = 0.0f;
            for (int dy = 0; dy < POOL; ++dy)
                for (int dx = 0; dx < POOL; ++dx)
                    s += p[dy * W + dx];
            pooled[(c * ph + py) * pw + px] = s / (float)(POOL * POOL);
        }
    }
}

/* Work-item (chunk of offsets, region): CHUNK consecutive offsets dx as the lanes of a
 * float8 (their b values are consecutive: one vector load a pixel) at DYS (-D) consecutive
 * dy, which share each a(p); each lane summed in the order above (the costs bitwise those
 * of one offset a work-item); lanes past the last offset are computed and dropped
 * (motion_pooled_nbytes leaves the slack they read). Dimension 0 is CHUNKS (dy0 / DYS) +
 * chunk. A region at the image's right or bottom edge averages the pixels it has.
 * Measured at 320x240 (giga-tof profile, loaded machine): 0.16x the time of one offset a
 * work-item (5.4 -> 0.87 ms); DYS 7 the same, 1 (no sharing) 1.1 ms. */
#define CHUNK 8
#define CHUNKS ((SIDE + CHUNK - 1) / CHUNK)
#ifndef DYS
#define DYS 3
#endif
#if SIDE % DYS
#error "DYS must divide the 2 RADIUS + 1 offsets dy"
#endif
__kernel void region_costs(__global const float *restrict cur,     /* motion_pool of t */
                           __global const float *restrict ref,     /* motion_pool of t-1 */
                           __global float *restrict costs,         /* [regions][OFFSETS] */
                           const int h2, const int w2, const int rw, const int regions)
{
    const int q = get_global_id(0), r = get_global_id(1);
    if (q >= CHUNKS * (SIDE / DYS) || r >= regions)
        return;
    const int dyi0 = (q / CHUNKS) * DYS, dx0 = (q % CHUNKS) * CHUNK;   /* offsets dx0 + lane */
    const int y0 = (r / rw) * REGION, x0 = (r % rw) * REGION;
    const int y1 = min(y0 + REGION, h2), x1 = min(x0 + REGION, w2);
    const int pw = w2 + 2 * RADIUS, plane = (h2 + 2 * RADIUS) * pw;
    float8 s[DYS];
    _Pragma("unroll")
    for (int i = 0; i < DYS; ++i)
        s[i] = 0.0f;
    for (int y = y0; y < y1; ++y) {
        __global const float *a = cur + (y + RADIUS) * pw + RADIUS;
        /* b at offset (dx, dy) = (dx0 + lane - R, dyi0 + i - R) */
        __global const float *b = ref + (y + dyi0) * pw + dx0;
        for (int x = x0; x < x1; ++x) {
            const float a0 = a[x], a1 = a[plane + x];
            _Pragma("unroll")
            for (int i = 0; i < DYS; ++i) {
                const float8 d0 = a0 - *(__global const float8_u *)(b + i * pw + x);
                const float8 d1 = a1 - *(__global const float8_u *)(b + plane + i * pw + x);
                s[i] += d0 * d0 + d1 * d1;
            }
        }
    }
    const float n = (float)((y1 - y0) * (x1 - x0));
    _Pragma("unroll")
    for (int i = 0; i < DYS; ++i) {
        float v[CHUNK];
        *(float8_u *)v = s[i] / n;
        for (int j = 0; j < CHUNK && dx0 + j < SIDE; ++j)
            costs[r * OFFSETS + (dyi0 + i) * SIDE + dx0 + j] = v[j];
    }
}

/* Work-item (region): the soft-argmin of its costs, x into plane 0, y into plane 1; each
 * offset's exp computed once (kept for the weighted sum). */
__kernel void region_softmax(__global const float *restrict costs, /* [regions][OFFSETS] */
                             __global float *restrict motion,      /* [2][regions] */
                             const float beta, const int regions)
{
    const int r = get_global_id(0);
    if (r >= regions)
        return;
    __global const float *c = costs + r * OFFSETS;
    float best = c[0];
    for (int k = 1; k < OFFSETS; ++k)
        best = fmin(best, c[k]);
    const float scale = beta * best + 1e-20f;
    float e[OFFSETS], sum = 0.0f;
    for (int k = 0; k < OFFSETS; ++k) {
        e[k] = EXP(-(c[k] - best) / scale);
        sum += e[k];
    }
    float mx = 0.0f, my = 0.0f;
    for (int k = 0; k < OFFSETS; ++k) {
        const float a = e[k] / sum;
        mx += a * (float)(POOL * (k % SIDE - RADIUS));
        my += a * (float)(POOL * (k / SIDE - RADIUS));
    }
    motion[r] = mx;
    motion[regions + r] = my;
}

/* GIGA-ToF operators at H/8 (MODEL.md §4.1-§4.3 and §5): the per-pixel projections
 * q = Lq e3(t), k = Lk e3(t-1), the 7x7 windowed attention with its confidence, the
 * reference-graph softmax, and the sparse mapped-graph composition M_c = P Q_c P^T.
 *
 * One work-item per pixel; x is dimension 0, y dimension 1. Global sizes are rounded
 * up to the local size by the wrappers (OpenCL C 1.2 has no ragged work-groups), so
 * every kernel starts with a bounds check.
 *
 * Stencils, row-major: window positions j = 7(dy+3) + (dx+3), dy, dx in -3..3;
 * taps d = 3(dy+1) + (dx+1), dy, dx in -1..1.
 *
 * Defines:
 *   SELF_LOOP (giga_attention)  1: a'(m, 24) += 1 (release `giga-tof`); 0: paper form.
 *   W_PLUS_I  (giga_mapped_graph) 1: Q_c from W_c with +1 on its centre tap d = 4, the
 *             paper's A (W + I) A^T, eq. (5); 0: release form (P Q_c P^T from a').
 */

#define FEATURES 64          /* e3 channels = q, k channels */
#define WIN_R 3              /* attention window radius (7 x 7) */
#define WIN_SIDE 7
#define WIN_SIZE 49
#define WIN_CENTRE 24
#define TAP_R 1              /* graph stencil radius (3 x 3) */
#define TAP_SIDE 3
#define TAPS 9
#define TAP_CENTRE 4
#define BOX_R (WIN_R + TAP_R) /* (P Q)[m, v] is non-zero only for v within 4 of m */
#define BOX_SIDE (2 * BOX_R + 1)

inline int clamp_coord(int v, int n) { return v < 0 ? 0 : (v > n - 1 ? n - 1 : v); }

inline float sigmoid(float x) { return 1.0f / (1.0f + exp(-x)); }
/* Maxima below use a ternary, not fmax(): PoCL may compile builtins to out-of-line calls
 * (docs/POCL.md). */

/* The clamped-assignment rule (MODEL.md §4.3) along one axis. Row-major enumeration
 * makes the rule separable: the LAST window index that maps centre c to the in-image
 * coordinate v (of an axis of n pixels) is the largest offset o in [-r, r] with
 * clamp(c + o) = v. On the last row/column every offset >= v - c clamps there, so the
 * largest is r; elsewhere only o = v - c reaches v. Returns o + r, or -1 when v is
 * farther than r from c. The last 2-D index is then 7 iy + ix (or 3 iy + ix) because
 * the indices mapping to (vy, vx) form a product set. */
inline int last_index(int c, int v, int n, int r)
{
    const int reach = v - c;
    if (reach < -r || reach > r)
        return -1;
    return (v == n - 1 ? r : reach) + r;
}

/* ---------------------------------------------------------------------------------
 * y = W x + b per pixel, 64 -> 64, W stored [out, in] (MODEL.md §4.2: q = Lq e3(t),
 * k = Lk e3(t-1)). Input in the blocked layout (64 channels = 4 aligned blocks of 16
 * per pixel), output planar [64][h][w]. */
__kernel void giga_project(__global const float16 *restrict e3,   /* BLK [4][h+2][w+2][16] */
                           __global const float16 *restrict weight, /* [64][64] = [64][4] x 16 */
                           __global const float *restrict bias,    /* [64] */
                           __global float *restrict out,           /* PL [64][h][w] */
                           const int h, const int w)
{
    const int x = get_global_id(0), y = get_global_id(1);
    if (x >= w || y >= h)
        return;
    /* BLK(c, y, x) / 16 for c = 0, 16, 32, 48: one float16 per channel block */
    const int block_stride = (h + 2) * (w + 2);
    const int pixel = (y + 1) * (w + 2) + (x + 1);
    const float16 x0 = e3[pixel], x1 = e3[block_stride + pixel],
                  x2 = e3[2 * block_stride + pixel], x3 = e3[3 * block_stride + pixel];
    for (int o = 0; o < FEATURES; o++) {
        __global const float16 *row = weight + 4 * o;
        const float16 p = row[0] * x0 + row[1] * x1 + row[2] * x2 + row[3] * x3;
        const float8 s8 = p.lo + p.hi;
        const float4 s4 = s8.lo + s8.hi;
        const float2 s2 = s4.lo + s4.hi;
        out[PL(o, y, x, h, w)] = bias[o] + (s2.x + s2.y);
    }
}

/* ---------------------------------------------------------------------------------
 * Windowed attention (MODEL.md §4.2). l(m, j) = <q(m), k(m + off_j)> / 8 with k = 0
 * outside the image (logit 0 there, no bias); conf(m) = sigmoid(La . l(m, :) + ba)
 * over the 49 pre-softmax logits in order j; a(m, :) = softmax over all 49 logits,
 * outside positions included; SELF_LOOP adds 1 at the centre j = 24. */
__kernel void giga_attention(__global const float *restrict q,       /* PL [64][h][w] */
                             __global const float *restrict k,       /* PL [64][h][w] */
                             __global const float *restrict la_w,    /* [49] */
                             __global const float *restrict la_b,    /* [1] */
                             __global float *restrict attn,          /* PL [49][h][w] */
                             __global float *restrict conf,          /* PL [1][h][w] */
                             const int h, const int w)
{
    const int x = get_global_id(0), y = get_global_id(1);
    if (x >= w || y >= h)
        return;
    const int plane = h * w;
    float logit[WIN_SIZE];
    for (int dy = -WIN_R; dy <= WIN_R; dy++) {
        for (int dx = -WIN_R; dx <= WIN_R; dx++) {
            const int ny = y + dy, nx = x + dx;
            float dot = 0.0f;
            if (ny >= 0 && ny < h && nx >= 0 && nx < w) {
                __global const float *qm = q + PL(0, y, x, h, w);
                __global const float *kn = k + PL(0, ny, nx, h, w);
                for (int c = 0; c < FEATURES; c++)
                    dot += qm[c * plane] * kn[c * plane];
            }
            logit[WIN_SIDE * (dy + WIN_R) + (dx + WIN_R)] = dot * 0.125f; /* / sqrt(64) */
        }
    }
    float conf_logit = la_b[0], top = logit[0];
    for (int j = 0; j < WIN_SIZE; j++) {
        conf_logit += la_w[j] * logit[j];
        top = logit[j] > top ? logit[j] : top;
    }
    conf[PL(0, y, x, h, w)] = sigmoid(conf_logit);
    float total = 0.0f;
    for (int j = 0; j < WIN_SIZE; j++) {
        logit[j] = exp(logit[j] - top);
        total += logit[j];
    }
    const float inv_total = 1.0f / total;
    for (int j = 0; j < WIN_SIZE; j++) {
        float a = logit[j] * inv_total;
#if SELF_LOOP
        if (j == WIN_CENTRE)
            a += 1.0f;
#endif
        attn[PL(j, y, x, h, w)] = a;
    }
}

/* ---------------------------------------------------------------------------------
 * Reference graph (MODEL.md §4.1): W_c = softmax over taps of R[:, 9c : 9c+9], c = 0, 1.
 * R is the 18-channel conv output in the blocked layout; W is planar [18][h][w]. */
__kernel void giga_reference_graph_softmax(__global const float *restrict r, /* BLK 18 ch */
                                           __global float *restrict wc,      /* PL [18][h][w] */
                                           const int h, const int w)
{
    const int x = get_global_id(0), y = get_global_id(1);
    if (x >= w || y >= h)
        return;
    for (int c = 0; c < 2; c++) {
        float v[TAPS], top = r[BLK(TAPS * c, y, x, h, w)];
        for (int d = 0; d < TAPS; d++) {
            v[d] = r[BLK(TAPS * c + d, y, x, h, w)];
            top = v[d] > top ? v[d] : top;
        }
        float total = 0.0f;
        for (int d = 0; d < TAPS; d++) {
            v[d] = exp(v[d] - top);
            total += v[d];
        }
        const float inv_total = 1.0f / total;
        for (int d = 0; d < TAPS; d++)
            wc[PL(TAPS * c + d, y, x, h, w)] = v[d] * inv_total;
    }
}

/* ---------------------------------------------------------------------------------
 * Mapped graph (MODEL.md §4.3; paper form §5, eq. (5)), without dense matrices.
 *
 * P[m, u] = a(m, jlast(m, u)) for u in m's clamped 7x7 window, Q_c[u, v] =
 * W_c(u, dlast(u, v)) for v in u's clamped 3x3 stencil ("last" = the clamped-assignment
 * rule, see last_index). Then
 *     M_c[m, n] = sum_v (P Q_c)[m, v] P[n, v],
 *     (P Q_c)[m, v] = sum_{u in win(m)} P[m, u] Q_c[u, v],
 * and (P Q_c)[m, .] lives in the 9x9 box around m, which also holds n's whole window
 * for every tap target n = clamp(m + off_d). So each pixel first accumulates its row
 * of P Q_c in a private 9x9 box (<= 49 x 9 terms), then reads it against P[n, .] for
 * each tap (<= 9 x 49 terms): linear in N.
 * mapped_c(m, d) = M_c[m, n], or 0 where Q_c[m, n] = 0 (an underflowed softmax weight). */

inline float graph_weight(__global const float *wc, int c, int d, int y, int x, int h, int w)
{
    const float v = wc[PL(TAPS * c + d, y, x, h, w)];
#if W_PLUS_I
    return d == TAP_CENTRE ? v + 1.0f : v;
#else
    return v;
#endif
}

__kernel void giga_mapped_graph(__global const float *restrict attn,   /* PL [49][h][w]: a' or a */
                                __global const float *restrict wc,     /* PL [18][h][w] */
                                __global float *restrict mapped,       /* PL [18][h][w] */
                                const int h, const int w)
{
    const int mx = get_global_id(0), my = get_global_id(1);
    if (mx >= w || my >= h)
        return;
    /* m's clamped window: distinct in-image nodes u (each assignment slot once) */
    const int uy0 = max(my - WIN_R, 0), uy1 = min(my + WIN_R, h - 1);
    const int ux0 = max(mx - WIN_R, 0), ux1 = min(mx + WIN_R, w - 1);
    for (int c = 0; c < 2; c++) {
        float pq[BOX_SIDE * BOX_SIDE]; /* (P Q_c)[m, v], v = m + (by - 4, bx - 4) */
        for (int i = 0; i < BOX_SIDE * BOX_SIDE; i++)
            pq[i] = 0.0f;
        for (int uy = uy0; uy <= uy1; uy++) {
            const int jy = last_index(my, uy, h, WIN_R);
            for (int ux = ux0; ux <= ux1; ux++) {
                const int jx = last_index(mx, ux, w, WIN_R);
                const float p = attn[PL(WIN_SIDE * jy + jx, my, mx, h, w)];
                for (int vy = max(uy - TAP_R, 0); vy <= min(uy + TAP_R, h - 1); vy++) {
                    const int ty = last_index(uy, vy, h, TAP_R);
                    for (int vx = max(ux - TAP_R, 0); vx <= min(ux + TAP_R, w - 1); vx++) {
                        const int tx = last_index(ux, vx, w, TAP_R);
                        const float qv = graph_weight(wc, c, TAP_SIDE * ty + tx, uy, ux, h, w);
                        pq[(vy - my + BOX_R) * BOX_SIDE + (vx - mx + BOX_R)] += p * qv;
                    }
                }
            }
        }
        for (int d = 0; d < TAPS; d++) {
            const int ny = clamp_coord(my + d / TAP_SIDE - TAP_R, h);
            const int nx = clamp_coord(mx + d % TAP_SIDE - TAP_R, w);
            /* Q_c[m, n] holds the last tap landing on n */
            const int dlast = TAP_SIDE * last_index(my, ny, h, TAP_R) + last_index(mx, nx, w, TAP_R);
            float sum = 0.0f;
            if (graph_weight(wc, c, dlast, my, mx, h, w) != 0.0f) {
                for (int vy = max(ny - WIN_R, 0); vy <= min(ny + WIN_R, h - 1); vy++) {
                    const int jy = last_index(ny, vy, h, WIN_R);
                    for (int vx = max(nx - WIN_R, 0); vx <= min(nx + WIN_R, w - 1); vx++) {
                        const int jx = last_index(nx, vx, w, WIN_R);
                        sum += pq[(vy - my + BOX_R) * BOX_SIDE + (vx - mx + BOX_R)]
                             * attn[PL(WIN_SIDE * jy + jx, ny, nx, h, w)];
                    }
                }
            }
            mapped[PL(TAPS * c + d, my, mx, h, w)] = sum;
        }
    }
}

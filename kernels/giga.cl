/* GIGA-ToF operators at H/8 (docs/MODEL.md §4.1-§4.3 and §5): the per-pixel projections
 * q = Lq e3(t), k = Lk e3(t-1), the 7x7 windowed attention with its confidence, the
 * reference-graph softmax, and the sparse mapped-graph composition M_c = P Q_c P^T.
 *
 * Stencils, row-major: window positions j = 7(dy+3) + (dx+3), dy, dx in -3..3;
 * taps d = 3(dy+1) + (dx+1), dy, dx in -1..1.
 *
 * Speed on PoCL (docs/ENGINE.md, PoCL): the attention and mapped-graph kernels give each
 * work-item VW consecutive pixels of one row as one explicit vector (`floatv`), which the
 * planar layout stores contiguously; x is dimension 0. Neighbour reads along x come from
 * copies with a zero border (written by the wrappers), so the inner loops have no bounds
 * checks; out-of-image rows are skipped as a whole. No fma/mad/select/vloadN builtins:
 * plain a * b + c, ternaries, and an under-aligned vector type for unaligned access.
 * Loops over stencil positions and accumulators are unrolled (`_Pragma("unroll")`, the
 * form kernels/common.h names): PoCL does not unroll them itself, and without it every
 * accumulator array lives in memory (a load and a store around each multiply-add).
 *
 * Defines:
 *   VW        vector width in pixels (8 or 16; default 8).
 *   SELF_LOOP (attention)  1: a'(m, 24) += 1 (release `giga-tof`); 0: paper form.
 *   W_PLUS_I  (graph_tables, reference_graph_softmax with QE_OUT) 1: Q_c from W_c with
 *             +1 on its centre tap d = 4, the paper's A (W + I) A^T, eq. (5); 0: release
 *             form (P Q_c P^T from a').
 *   PE_OUT    (attention) 1: write mapped_graph's Pe table instead of a (no graph_tables).
 *   QE_OUT    (reference_graph_softmax) 1: write mapped_graph's Qe table instead of W_c.
 */

#define FEATURES 64          /* e3 channels = q, k channels */
#define WIN_R 3              /* attention window radius (7 x 7) */
#define WIN_SIDE 7
#define WIN_SIZE 49
#define WIN_CENTRE 24
#define TAP_R 1              /* graph stencil radius (3 x 3) */
#define TAP_SIDE 3
#define TAP_CENTRE 4
#define BOX_R (WIN_R + TAP_R) /* (P Q)[m, v] is non-zero only for v within 4 of m */
#define BOX_SIDE (2 * BOX_R + 1)

#ifndef VW
#define VW 8
#endif
#ifndef PE_OUT
#define PE_OUT 0
#endif
#ifndef QE_OUT
#define QE_OUT 0
#endif
#ifndef W_PLUS_I
#define W_PLUS_I 0
#endif
#define CAT_(a, b) a##b
#define CAT(a, b) CAT_(a, b)
typedef CAT(float, VW) floatv;
typedef CAT(int, VW) intv;
typedef floatv floatv_u __attribute__((aligned(4))); /* unaligned vector access */
typedef float16 float16_u __attribute__((aligned(4)));
typedef float2 float2_u __attribute__((aligned(4)));
#if VW == 8
#define LANES ((intv)(0, 1, 2, 3, 4, 5, 6, 7))
#elif VW == 16
#define LANES ((intv)(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15))
#else
#error "VW must be 8 or 16"
#endif
/* Row length of a zero-bordered copy: the row rounded up to whole vectors plus the border
 * on both sides, so a vector read at any in-row offset of the stencil stays in the row.
 * The wrappers compute the same (giga_ops.padded_width). */
#define PADDED_W(w, border) ((((w) + VW - 1) / VW) * VW + 2 * (border))

inline floatv load_v(__global const float *p) { return *(__global const floatv_u *)p; }
inline void store_v(__global float *p, floatv v) { *(__global floatv_u *)p = v; }

/* The `n` valid lanes of a row segment (n < VW only for the last vector of a row); the
 * rest read as 0. Never reads past the row's end. */
inline floatv load_row(__global const float *p, int n)
{
    if (n >= VW)
        return load_v(p);
    float v[VW];
    for (int i = 0; i < VW; i++)
        v[i] = i < n ? p[i] : 0.0f;
    return *(floatv_u *)v;
}

inline void store_row(__global float *p, floatv v, int n)
{
    if (n >= VW) {
        store_v(p, v);
        return;
    }
    float s[VW];
    *(floatv_u *)s = v;
    for (int i = 0; i < n; i++)
        p[i] = s[i];
}

inline int clamp_coord(int v, int n) { return v < 0 ? 0 : (v > n - 1 ? n - 1 : v); }

/* The clamped-assignment rule (docs/MODEL.md §4.3) along one axis. Row-major enumeration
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
 * y = W x + b per pixel, 64 -> 64, W stored [out, in] (docs/MODEL.md §4.2: q = Lq e3(t),
 * k = Lk e3(t-1)). Input in the blocked layout, output planar [64][h][w] (out_w = w,
 * border 0) or, for k, straight into attention's zero-bordered copy (out_w =
 * PADDED_W(w, 3), border 3: the borders stay the zeros of allocation), so no pad_x runs.
 * A grid of 8 blocks runs a second projection of the same e3 (q and k in one launch). 
 * Vectorised over output channels: the wrapper uploads W^T ([in][out]) once
 * (giga_ops.project_weight), so each input value, broadcast, multiplies a float16 column
 * of 16 outputs; work-item (x / VW, y, b) does outputs 16 b .. 16 b + 15 at VW pixels
 * along x (VW accumulators reuse each weight vector) and stores each output's pixels as
 * one row vector (store_row). Measured at 40x30 (VW 8): 0.8x the time of 4 blocks x 2
 * pixels a work-item with one scalar store per output and pixel; 4 or 16 pixels slower. */
#define PROJECT_XT VW

__kernel void project(__global const float *restrict e3,         /* BLK [4][h+2][w+2][16] */
                      __global const float16 *restrict weight_t, /* [64 in][4 x 16 out] */
                      __global const float16 *restrict bias,     /* [64] = 4 x 16 */
                      __global float *restrict out,              /* [64][h][out_w] */
                      const int h, const int w, const int out_w, const int border,
                      /* a second projection of the same e3 (blocks b 4-7), as the first */
                      __global const float16 *restrict weight2_t,
                      __global const float16 *restrict bias2,
                      __global float *restrict out2, const int out2_w, const int border2)
{
    const int x0 = get_global_id(0) * PROJECT_XT, y = get_global_id(1);
    int b = get_global_id(2), ow = out_w, ob = border;
    if (b >= 4) {
        b -= 4;
        weight_t = weight2_t;
        bias = bias2;
        out = out2;
        ow = out2_w;
        ob = border2;
    }
    float16 acc[PROJECT_XT];
_Pragma("unroll")
    for (int p = 0; p < PROJECT_XT; p++)
        acc[p] = bias[b];
    /* pixels past the row's end read the border, the next row or the slack: in bounds,
     * discarded */
    const int block_stride = (h + 2) * (w + 2) * 16;
    __global const float *px = e3 + BLK(0, y, x0, h, w);
    for (int cb = 0; cb < 4; cb++, px += block_stride) {
        for (int ci = 0; ci < 16; ci++) {
            const float16 wv = weight_t[4 * (16 * cb + ci) + b];
_Pragma("unroll")
            for (int p = 0; p < PROJECT_XT; p++)
                acc[p] += wv * px[16 * p + ci];
        }
    }
    /* [16 outputs][PROJECT_XT pixels], then one row segment per output */
    float s[16][PROJECT_XT];
_Pragma("unroll")
    for (int p = 0; p < PROJECT_XT; p++) {
        float t[16];
        *(float16_u *)t = acc[p];
_Pragma("unroll")
        for (int o = 0; o < 16; o++)
            s[o][p] = t[o];
    }
    const int n = w - x0;
    for (int o = 0; o < 16; o++)
        store_row(out + ((16 * b + o) * h + y) * ow + ob + x0, *(floatv_u *)s[o], n);
}

/* ---------------------------------------------------------------------------------
 * Zero-bordered copy along x: dst[c][y][border + x] = src[c][y][x] (PL [C][h][w] ->
 * [C][h][dst_w]). dst's border and slack are zero from allocation; only the interior is
 * written. One work-item per VW pixels of a row of a channel. */
__kernel void pad_x(__global const float *restrict src,
                    __global float *restrict dst,
                    const int h, const int w, const int dst_w, const int border)
{
    const int x0 = get_global_id(0) * VW, y = get_global_id(1), c = get_global_id(2);
    const int n = w - x0;
    store_row(dst + (c * h + y) * dst_w + border + x0, load_row(src + PL(c, y, x0, h, w), n), n);
}

#define PE_BORDER 1  /* Pe is read at n = m + (-1..1) */
#define QE_BORDER 3  /* Qe is read at u = m + (-3..3) */

/* Pe, Qe: VW pixels per work-item. Along x the assignment rule only differs from the
 * plain offset on the lanes whose neighbour is the last column (last_index: the largest
 * offset wins there); those lanes take the last offset's value, out-of-image ones 0. */
inline floatv assign_x(floatv plain, floatv last, intv vx, int w)
{
    const floatv v = vx == w - 1 ? last : plain;
    return ((vx < 0) | (vx >= w)) ? (floatv)0.0f : v;
}
inline float assign_x1(float plain, float last, int vx, int w)
{
    return vx < 0 || vx >= w ? 0.0f : (vx == w - 1 ? last : plain);
}
/* Stores of a table entry at p: VW pixels at x0 (xs their columns, n valid), or one at x */
#define STORE_V(p, plain, last, off) store_row(p, assign_x(plain, last, xs + (off), w), n)
#define STORE_1(p, plain, last, off) (*(p) = assign_x1(plain, last, x + (off), w))

/* The Pe table at pixel row y, from a(m, j) = A(j) (of type T), into p = the table at
 * (y, x) (advancing one plane per entry): Pe[o](m) = a(m, jlast(m, m + o)), the row
 * assignment here, the column one in STORE (graph_tables; attention with PE_OUT). */
#define PE_TABLE(T, A, STORE)                                                            \
    for (int oy = 0; oy < WIN_SIDE; oy++) {                                              \
        const int vy = y + oy - WIN_R;                                                   \
        const bool in_y = vy >= 0 && vy < h;                                             \
        const int iy = last_index(y, vy, h, WIN_R);                                      \
        const T last = in_y ? A(WIN_SIDE * iy + WIN_SIDE - 1) : 0.0f;                    \
        for (int ox = 0; ox < WIN_SIDE; ox++, p += (h + 2 * PE_BORDER) * pw) {            \
            const T plain = in_y ? A(WIN_SIDE * iy + ox) : 0.0f;                         \
            STORE(p, plain, last, ox - WIN_R);                                           \
        }                                                                                \
    }

/* The Qe table likewise from W_c(m, d) = WC(9 c + d) into qp: Qe_c[t](u) =
 * W_c(u, dlast(u, u + t)), + 1 on the source tap d = 4 with W_PLUS_I (the last column's
 * source tap 3 iy + 2 is never the centre) (graph_tables; reference_graph_softmax with
 * QE_OUT). */
#define QE_TABLE(T, WC, STORE)                                                           \
    for (int c = 0; c < 2; c++) {                                                        \
        for (int ty = 0; ty < TAP_SIDE; ty++) {                                          \
            const int vy = y + ty - TAP_R;                                               \
            const bool in_y = vy >= 0 && vy < h;                                         \
            const int iy = last_index(y, vy, h, TAP_R);                                  \
            const T last = in_y ? WC(TAPS * c + TAP_SIDE * iy + TAP_SIDE - 1) : 0.0f;     \
            for (int tx = 0; tx < TAP_SIDE; tx++, qp += (h + 2 * QE_BORDER) * qw) {       \
                const int d = TAP_SIDE * iy + tx;                                        \
                T plain = 0.0f;                                                          \
                if (in_y) {                                                              \
                    plain = WC(TAPS * c + d);                                            \
                    if (W_PLUS_I && d == TAP_CENTRE)                                     \
                        plain += 1.0f;                                                   \
                }                                                                        \
                STORE(qp, plain, last, tx - TAP_R);                                      \
            }                                                                            \
        }                                                                                \
    }


/* ---------------------------------------------------------------------------------
 * Windowed attention (docs/MODEL.md §4.2). l(m, j) = <q(m), k(m + off_j)> / 8 with k = 0
 * outside the image (logit 0 there, no bias); conf(m) = sigmoid(La . l(m, :) + ba)
 * over the 49 pre-softmax logits in order j; a(m, :) = softmax over all 49 logits,
 * outside positions included; SELF_LOOP adds 1 at the centre j = 24.
 * k comes zero-bordered along x (border 3: project writes it so, pad_x copies a given
 * k so); rows outside are skipped. */
__kernel void attention(__global const float *restrict q,       /* PL [64][h][w] */
                        __global const float *restrict kpad,    /* [64][h][PADDED_W(w, 3)] */
                        __global const float *restrict la_w,    /* [49] */
                        __global const float *restrict la_b,    /* [1] */
                        __global float *restrict attn,          /* PL [49][h][w] */
                        __global float *restrict conf,          /* PL [1][h][w] */
                        const int h, const int w)
{
    const int x0 = get_global_id(0) * VW, y = get_global_id(1);
    const int n = w - x0, plane = h * w;
    const int kw = PADDED_W(w, WIN_R), kplane = h * kw;
    floatv qv[FEATURES];
    for (int c = 0; c < FEATURES; c++)
        qv[c] = load_row(q + PL(c, y, x0, h, w), n);

    floatv logit[WIN_SIZE];
    for (int dy = -WIN_R; dy <= WIN_R; dy++) {
        floatv acc[WIN_SIDE];
_Pragma("unroll")
        for (int i = 0; i < WIN_SIDE; i++)
            acc[i] = 0.0f;
        if (y + dy >= 0 && y + dy < h) {
            /* padded x of pixel x0 - 3 is x0 */
            __global const float *krow = kpad + (y + dy) * kw + x0;
            for (int c = 0; c < FEATURES; c++, krow += kplane) {
                const floatv qc = qv[c];
_Pragma("unroll")
                for (int i = 0; i < WIN_SIDE; i++)
                    acc[i] += qc * load_v(krow + i);
            }
        }
_Pragma("unroll")
        for (int i = 0; i < WIN_SIDE; i++)
            logit[WIN_SIDE * (dy + WIN_R) + i] = acc[i] * 0.125f; /* / sqrt(64) */
    }

    floatv conf_logit = la_b[0], top = logit[0];
    for (int j = 0; j < WIN_SIZE; j++) {
        conf_logit += la_w[j] * logit[j];
        top = logit[j] > top ? logit[j] : top;
    }
    store_row(conf + PL(0, y, x0, h, w), 1.0f / (1.0f + EXP(-conf_logit)), n);
    floatv total = 0.0f;
    for (int j = 0; j < WIN_SIZE; j++) {
        logit[j] = EXP(logit[j] - top);
        total += logit[j];
    }
    const floatv inv_total = 1.0f / total;
    for (int j = 0; j < WIN_SIZE; j++) {
        floatv a = logit[j] * inv_total;
#if SELF_LOOP
        if (j == WIN_CENTRE)
            a += 1.0f;
#endif
#if PE_OUT
        logit[j] = a;
#else
        store_row(attn + PL(j, y, x0, h, w), a, n);
#endif
    }
#if PE_OUT
    /* mapped_graph's Pe table straight from the registers, as graph_tables makes it from
     * the stored a (attn is the table [49][h+2][PADDED_W(w, 1)]) */
    const intv xs = x0 + LANES;
    const int pw = PADDED_W(w, PE_BORDER);
    __global float *p = attn + (y + PE_BORDER) * pw + x0 + PE_BORDER;
#define A_REG(j) logit[j]
    PE_TABLE(floatv, A_REG, STORE_V)
#undef A_REG
#endif
}

/* ---------------------------------------------------------------------------------
 * Reference graph (docs/MODEL.md §4.1): W_c = softmax over taps of R[:, 9c : 9c+9], c = 0, 1.
 * R is the 18-channel conv output in the blocked layout; W is planar [18][h][w].
 * One work-item per pixel; the 18 values are one float16 (taps 0..15) and a float2
 * (16, 17), so the exponentials run as two vector calls. */
__kernel void reference_graph_softmax(__global const float *restrict r, /* BLK 18 ch */
                                      __global float *restrict wc,      /* PL [18][h][w] */
                                      const int h, const int w)
{
    const int x = get_global_id(0), y = get_global_id(1);
    if (x >= w || y >= h)       /* the grid is rounded up (giga_ops.SOFTMAX_GROUP) */
        return;
    const float16 lo = *(__global const float16 *)(r + BLK(0, y, x, h, w));
    const float2 hi = *(__global const float2 *)(r + BLK(16, y, x, h, w));
    float top0 = lo.s0, top1 = lo.s9;
    top0 = lo.s1 > top0 ? lo.s1 : top0;
    top0 = lo.s2 > top0 ? lo.s2 : top0;
    top0 = lo.s3 > top0 ? lo.s3 : top0;
    top0 = lo.s4 > top0 ? lo.s4 : top0;
    top0 = lo.s5 > top0 ? lo.s5 : top0;
    top0 = lo.s6 > top0 ? lo.s6 : top0;
    top0 = lo.s7 > top0 ? lo.s7 : top0;
    top0 = lo.s8 > top0 ? lo.s8 : top0;
    top1 = lo.sa > top1 ? lo.sa : top1;
    top1 = lo.sb > top1 ? lo.sb : top1;
    top1 = lo.sc > top1 ? lo.sc : top1;
    top1 = lo.sd > top1 ? lo.sd : top1;
    top1 = lo.se > top1 ? lo.se : top1;
    top1 = lo.sf > top1 ? lo.sf : top1;
    top1 = hi.s0 > top1 ? hi.s0 : top1;
    top1 = hi.s1 > top1 ? hi.s1 : top1;
    const float16 shift = (float16)(top0, top0, top0, top0, top0, top0, top0, top0, top0,
                                    top1, top1, top1, top1, top1, top1, top1);
    float e[16 + 2];
    *(float16_u *)e = EXP(lo - shift);
    *(float2_u *)(e + 16) = EXP(hi - top1);
    float total0 = 0.0f, total1 = 0.0f;
_Pragma("unroll")
    for (int d = 0; d < TAPS; d++) {
        total0 += e[d];
        total1 += e[TAPS + d];
    }
    const float inv0 = 1.0f / total0, inv1 = 1.0f / total1;
_Pragma("unroll")
    for (int d = 0; d < TAPS; d++) {
#if QE_OUT
        e[d] *= inv0;
        e[TAPS + d] *= inv1;
#else
        wc[PL(d, y, x, h, w)] = e[d] * inv0;
        wc[PL(TAPS + d, y, x, h, w)] = e[TAPS + d] * inv1;
#endif
    }
#if QE_OUT
    /* mapped_graph's Qe table of this pixel, as graph_tables makes it from the stored W_c
     * (wc is the table [18][h+6][PADDED_W(w, 3)]; W_PLUS_I as there) */
    const int qw = PADDED_W(w, QE_BORDER);
    __global float *qp = wc + (y + QE_BORDER) * qw + x + QE_BORDER;
#define WC_REG(i) e[i]
    QE_TABLE(float, WC_REG, STORE_1)
#undef WC_REG
#endif
}

/* ---------------------------------------------------------------------------------
 * Mapped graph (docs/MODEL.md §4.3; paper form §5, eq. (5)), without dense matrices.
 *
 * Relative to a node, both sparse matrices become per-offset tables ("effective" P, Q):
 *     Pe[o](m)   = P[m, m + o]     = a(m, jlast(m, m + o)),  o in the 7x7 window,
 *     Qe_c[t](u) = Q_c[u, u + t]   = W_c(u, dlast(u, u + t)), t in the 3x3 stencil,
 * zero where m + o (u + t) is outside the image ("last" = the clamped-assignment rule,
 * see last_index; W_PLUS_I's +1 sits on the source tap d = 4). Then with v = m + b,
 *     (P Q_c)[m, m + b] = sum_o Pe[o](m) Qe_c[b - o](m + o),   |b| <= 4 per axis,
 *     M_c[m, n]         = sum_b (P Q_c)[m, m + b] Pe[b - (n - m)](n),
 * and for tap d, n = clamp(m + off_d): mapped_c(m, d) = M_c[m, n], or 0 where
 * Q_c[m, n] = Qe_c[n - m](m) = 0 (a softmax weight that underflowed to 0).
 * graph_tables builds Pe and Qe once (zero-bordered, so every read of a neighbour
 * is in bounds and needs no check); mapped_graph does the two sums on VW pixels at
 * once, for all 9 unclamped offsets n - m, and picks the clamped one per lane. */


__kernel void graph_tables(__global const float *restrict attn,  /* PL [49][h][w]: a' or a */
                           __global const float *restrict wc,    /* PL [18][h][w] */
                           __global float *restrict pe,          /* [49][h+2][PADDED_W(w, 1)] */
                           __global float *restrict qe,          /* [18][h+6][PADDED_W(w, 3)] */
                           const int h, const int w)
{
    const int x0 = get_global_id(0) * VW, y = get_global_id(1);
    const int n = w - x0;
    const intv xs = x0 + LANES;
    const int pw = PADDED_W(w, PE_BORDER), qw = PADDED_W(w, QE_BORDER);
    __global float *p = pe + (y + PE_BORDER) * pw + x0 + PE_BORDER;
#define A_LOAD(j) load_row(attn + PL(j, y, x0, h, w), n)
    PE_TABLE(floatv, A_LOAD, STORE_V)
#undef A_LOAD
    __global float *qp = qe + (y + QE_BORDER) * qw + x0 + QE_BORDER;
#define WC_LOAD(i) load_row(wc + PL(i, y, x0, h, w), n)
    QE_TABLE(floatv, WC_LOAD, STORE_V)
#undef WC_LOAD
}

__kernel void mapped_graph(__global const float *restrict pe,  /* graph_tables' */
                           __global const float *restrict qe,
                           __global float *restrict mapped,    /* PL [18][h][w] */
                           const int h, const int w)
{
    const int x0 = get_global_id(0) * VW, my = get_global_id(1);
    const int n = w - x0, plane = h * w;
    const int pw = PADDED_W(w, PE_BORDER), pplane = (h + 2 * PE_BORDER) * pw;
    const int qw = PADDED_W(w, QE_BORDER), qplane = (h + 2 * QE_BORDER) * qw;
    const intv mx = x0 + LANES;
    /* Pe at pixel (y, x0 + dx): pe_at + (y * pw + dx) */
    __global const float *pe_at = pe + PE_BORDER * pw + x0 + PE_BORDER;
    for (int c = 0; c < 2; c++) {
        __global const float *qc = qe + c * TAPS * qplane;
        /* (P Q_c)[m, m + b], b = (by - 4, bx - 4), one box row at a time in registers */
        floatv box[BOX_SIDE * BOX_SIDE];
        for (int by = 0; by < BOX_SIDE; by++) {
            floatv row[BOX_SIDE];
_Pragma("unroll")
            for (int i = 0; i < BOX_SIDE; i++)
                row[i] = 0.0f;
            for (int ty = 0; ty < TAP_SIDE; ty++) {
                const int oy = by - ty, uy = my + oy - WIN_R;
                if (oy < 0 || oy >= WIN_SIDE || uy < 0 || uy >= h)
                    continue; /* Pe[o](m) = 0: u outside the image */
_Pragma("unroll")
                for (int ox = 0; ox < WIN_SIDE; ox++) {
                    const floatv p = load_v(pe_at + (WIN_SIDE * oy + ox) * pplane + my * pw);
                    /* Qe_c[t](u) at u = (uy, x0 + ox - 3): padded x0 + ox */
                    __global const float *qu = qc + (uy + QE_BORDER) * qw + x0 + ox
                                               + TAP_SIDE * ty * qplane;
_Pragma("unroll")
                    for (int tx = 0; tx < TAP_SIDE; tx++)
                        row[ox + tx] += p * load_v(qu + tx * qplane);
                }
            }
_Pragma("unroll")
            for (int i = 0; i < BOX_SIDE; i++)
                box[BOX_SIDE * by + i] = row[i];
        }
        /* M_c[m, m + delta] for the 9 unclamped delta = off_d */
        floatv m_delta[TAPS];
        for (int dy = -TAP_R; dy <= TAP_R; dy++) {
            const bool row_in = my + dy >= 0 && my + dy < h;
            for (int dx = -TAP_R; dx <= TAP_R; dx++) {
                floatv acc = 0.0f;
                if (row_in) {
                    for (int oy = 0; oy < WIN_SIDE; oy++) {
                        __global const float *pn = pe_at + (my + dy) * pw + dx
                                                   + WIN_SIDE * oy * pplane;
                        const floatv *b = box + BOX_SIDE * (dy + TAP_R + oy) + dx + TAP_R;
_Pragma("unroll")
                        for (int ox = 0; ox < WIN_SIDE; ox++)
                            acc += b[ox] * load_v(pn + ox * pplane);
                    }
                }
                m_delta[TAP_SIDE * (dy + TAP_R) + dx + TAP_R] = acc;
            }
        }
        /* tap d -> n = clamp(m + off_d): the row is uniform, the column per lane */
        __global const float *q_m = qc + (my + QE_BORDER) * qw + x0 + QE_BORDER;
        for (int d = 0; d < TAPS; d++) {
            const int dy = d / TAP_SIDE - TAP_R, dx = d % TAP_SIDE - TAP_R;
            const int ty = (my + dy >= 0 && my + dy < h) ? dy + TAP_R : TAP_R;
            const int t = TAP_SIDE * ty + dx + TAP_R, t_centre = TAP_SIDE * ty + TAP_R;
            const intv clamped = (mx + dx < 0) | (mx + dx >= w);
            const floatv mv = clamped ? m_delta[t_centre] : m_delta[t];
            const floatv q_mn = clamped ? load_v(q_m + t_centre * qplane)
                                        : load_v(q_m + t * qplane);
            store_row(mapped + PL(TAPS * c + d, my, x0, h, w),
                      q_mn != 0.0f ? mv : (floatv)0.0f, n);
        }
    }
}

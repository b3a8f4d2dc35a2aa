/* Graph construction and the unrolled GLR at full resolution (MODEL.md §3, §4.4, §5).
 *
 * All tensors planar PL [C][H][W]; per-pixel 3x3 stencils as [2][9][H][W] (component,
 * tap). Taps are row-major, tap d = 3(dy+1) + (dx+1); a tap reads zero outside the image.
 * One work-item per pixel and component: (x, y, c), x is dimension 0. Sizes are kernel
 * arguments, global sizes exact.
 *
 * Each GLR iteration is one launch: an iteration reads its neighbours' values of the
 * previous one, so fusing iterations needs halos (a later, measured optimisation).
 */

#define TAPS 9

inline float sigmoid(float x) { return 1.0f / (1.0f + exp(-x)); }

/* Softmax over the 9 taps of one component, max-subtracted as torch does. `taps` points
 * at the component's first tap logit of this pixel; taps are `hw` floats apart. Loops
 * are unrolled and indices hoisted: measured 2.4x faster than PL() per access on PoCL. */
inline void tap_softmax(__global const float *taps, int hw, float k[TAPS])
{
    float m = taps[0];
    _Pragma("unroll")
    for (int d = 1; d < TAPS; ++d) {
        const float v = taps[d * hw];
        m = v > m ? v : m;
    }
    float s = 0.0f;
    _Pragma("unroll")
    for (int d = 0; d < TAPS; ++d) {
        k[d] = exp(taps[d * hw] - m);
        s += k[d];
    }
    _Pragma("unroll")
    for (int d = 0; d < TAPS; ++d)
        k[d] = k[d] / s;
}

/* kernel_c = softmax over taps (glrun §3; W_c of the reference graph §4.1). Component c's
 * logits are channels c * group .. c * group + 8 (group 10 for the 20-channel guide G,
 * 9 for the 18-channel R). */
__kernel void stencil_softmax(__global const float *restrict logits,
                              __global float *restrict stencil,     /* [2][9][H][W] */
                              const int group, const int H, const int W)
{
    const int x = get_global_id(0), y = get_global_id(1), c = get_global_id(2);
    const int hw = H * W, p = y * W + x;
    float k[TAPS];
    tap_softmax(logits + c * group * hw + p, hw, k);
    __global float *dst = stencil + c * TAPS * hw + p;
    _Pragma("unroll")
    for (int d = 0; d < TAPS; ++d)
        dst[d * hw] = k[d];
}

/* Elementwise logistic: mu = sigmoid(up2(mh)) (MODEL.md §2). */
__kernel void sigmoid_pl(__global const float *restrict in, __global float *restrict out)
{
    const int i = get_global_id(0);
    out[i] = sigmoid(in[i]);
}

/* One GLR iteration of glrun / giga-tof (MODEL.md §3), both components:
 *     f(q)   = (mu(q) x(q) + anchor x0(q)) / (mu(q) + anchor)
 *     out(p) = sum_d kernel_d(p) f(p + off_d)          (f = 0 outside the image)
 * and on the last iteration (add_bias) out += G[bias_group c + bias_offset]. */
__kernel void glr_iteration(__global const float *restrict x,       /* [2][H][W] */
                            __global const float *restrict x0,      /* [2][H][W] */
                            __global const float *restrict mu,      /* [2][H][W] */
                            __global const float *restrict stencil,  /* [2][9][H][W] */
                            __global const float *restrict bias,    /* [.][H][W] */
                            __global float *restrict out,           /* [2][H][W] */
                            const float anchor, const int add_bias,
                            const int bias_group, const int bias_offset,
                            const int H, const int W)
{
    const int px = get_global_id(0), py = get_global_id(1), c = get_global_id(2);
    float s = 0.0f;
    _Pragma("unroll")
    for (int d = 0; d < TAPS; ++d) {
        const int qy = py + d / 3 - 1, qx = px + d % 3 - 1;
        if (qy < 0 || qy >= H || qx < 0 || qx >= W)
            continue;
        const int q = PL(c, qy, qx, H, W);
        const float f = (mu[q] * x[q] + anchor * x0[q]) / (mu[q] + anchor);
        s += stencil[PL(c * TAPS + d, py, px, H, W)] * f;
    }
    if (add_bias)
        s += bias[PL(c * bias_group + bias_offset, py, px, H, W)];
    out[PL(c, py, px, H, W)] = s;
}

/* giga-tof fusion at full resolution (MODEL.md §4.4):
 *     K = softmax(G taps of c) + conf * mapped_c,  kernel_c = K / max(sum_d K, 1e-10). */
__kernel void fuse_release(__global const float *restrict G,        /* [20][H][W] */
                           __global const float *restrict conf,     /* [1][H][W] = up8(conf) */
                           __global const float *restrict mapped,   /* [2][9][H][W] = up8(mapped) */
                           __global float *restrict stencil,         /* [2][9][H][W] */
                           const int H, const int W)
{
    const int x = get_global_id(0), y = get_global_id(1), c = get_global_id(2);
    float k[TAPS];
    tap_softmax(G + 10 * c * H * W + y * W + x, H * W, k);
    const float cf = conf[PL(0, y, x, H, W)];
    float s = 0.0f;
    _Pragma("unroll")
    for (int d = 0; d < TAPS; ++d) {
        k[d] = k[d] + cf * mapped[PL(c * TAPS + d, y, x, H, W)];
        s += k[d];
    }
    s = s > 1e-10f ? s : 1e-10f;
    _Pragma("unroll")
    for (int d = 0; d < TAPS; ++d)
        stencil[PL(c * TAPS + d, y, x, H, W)] = k[d] / s;
}

/* giga-tof-paper fused graph, eq. (6), and the stage-1 Lambda (MODEL.md §5):
 *     Wt_c = up8(conf) up8(mapped_c) + softmax(G taps of c),  Dt_c = sum_d Wt_c[d],
 *     Lambda0_c = lambda_max sigmoid(G[10c + 9]). */
__kernel void fuse_paper(__global const float *restrict G,
                         __global const float *restrict conf,
                         __global const float *restrict mapped,
                         __global float *restrict weights,          /* [2][9][H][W] */
                         __global float *restrict degree,           /* [2][H][W] */
                         __global float *restrict lambda0,          /* [2][H][W] */
                         const float lambda_max, const int H, const int W)
{
    const int x = get_global_id(0), y = get_global_id(1), c = get_global_id(2);
    float k[TAPS];
    tap_softmax(G + 10 * c * H * W + y * W + x, H * W, k);
    const float cf = conf[PL(0, y, x, H, W)];
    float s = 0.0f;
    _Pragma("unroll")
    for (int d = 0; d < TAPS; ++d) {
        const float wt = cf * mapped[PL(c * TAPS + d, y, x, H, W)] + k[d];
        weights[PL(c * TAPS + d, y, x, H, W)] = wt;
        s += wt;
    }
    degree[PL(c, y, x, H, W)] = s;
    lambda0[PL(c, y, x, H, W)] = lambda_max * sigmoid(G[PL(10 * c + 9, y, x, H, W)]);
}

/* Lambda of a later stage, eq. (15) as MODEL.md §5 writes it, for component c:
 *     L = min(lambda_max, strength (xI^2 + xQ^2) / (o^2 + 1e-3)),  strength = 2 softplus(lam_c),
 * o the other component, read from the current GLR state x = (xI, xQ): within a stage I
 * is updated before Q's Lambda is computed (giga_tof_train.models.glr_paper).
 * Work-item (x, y); writes plane c of `lambda`. */
__kernel void paper_lambda(__global const float *restrict x,        /* [2][H][W] */
                           __global float *restrict lambda,         /* [2][H][W] */
                           const int c, const float strength, const float lambda_max,
                           const int H, const int W)
{
    const int p = PL(0, get_global_id(1), get_global_id(0), H, W);
    const float a = x[p], b = x[H * W + p];
    const float o = c == 0 ? b : a;
    const float L = strength * (a * a + b * b) / (o * o + 1e-3f);
    lambda[c * H * W + p] = L < lambda_max ? L : lambda_max;
}

/* One inner iteration of the paper's GLR, eq. (14), for component c:
 *     z'(p) = (x_c(p) + L_c(p) sum_d Wt_c[d](p) z_c(p + off_d)) / (1 + L_c(p) Dt_c(p)),
 * x the stage input x^{r-1}. `out` may be `x` itself on the last inner iteration (each
 * work-item reads x only at its own pixel before writing it), never `z`. Work-item (x, y). */
__kernel void paper_glr_iteration(__global const float *x,                 /* [2][H][W] */
                                  __global const float *restrict z,        /* [2][H][W] */
                                  __global const float *restrict weights,  /* [2][9][H][W] */
                                  __global const float *restrict degree,   /* [2][H][W] */
                                  __global const float *restrict lambda,   /* [2][H][W] */
                                  __global float *out,                     /* [2][H][W] */
                                  const int c, const int H, const int W)
{
    const int px = get_global_id(0), py = get_global_id(1);
    float s = 0.0f;
    _Pragma("unroll")
    for (int d = 0; d < TAPS; ++d) {
        const int qy = py + d / 3 - 1, qx = px + d % 3 - 1;
        if (qy < 0 || qy >= H || qx < 0 || qx >= W)
            continue;
        s += weights[PL(c * TAPS + d, py, px, H, W)] * z[PL(c, qy, qx, H, W)];
    }
    const int p = PL(c, py, px, H, W);
    out[p] = (x[p] + lambda[p] * s) / (1.0f + lambda[p] * degree[p]);
}

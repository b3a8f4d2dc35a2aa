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
#define LRELU_SLOPE 0.01f
inline float lrelu(float x) { return x > 0.0f ? x : LRELU_SLOPE * x; }

/* Blocked layout for conv activations: [ceil(C/16)][H+2][W+2][16], zero 1-px border. */
#define BLK(c, y, x, H, W) \
    (((((c) >> 4) * ((H) + 2) + ((y) + 1)) * ((W) + 2) + ((x) + 1)) * 16 + ((c) & 15))
/* Planar layout for everything else: [C][H][W], no padding. */
#define PL(c, y, x, H, W) ((((c) * (H)) + (y)) * (W) + (x))
/* 3x3 graph stencil taps, row-major: tap d = 3(dy+1) + (dx+1), dy, dx in -1..1. */
#define TAPS 9

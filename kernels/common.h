/* Shared by every kernel file (prepended by giga_tof_cl.runtime.kernel_source). */
#define LRELU_SLOPE 0.01f
inline float lrelu(float x) { return x > 0.0f ? x : LRELU_SLOPE * x; }

/* Blocked layout for conv activations: [ceil(C/16)][H+2][W+2][16], zero 1-px border. */
#define BLK(c, y, x, H, W) \
    (((((c) >> 4) * ((H) + 2) + ((y) + 1)) * ((W) + 2) + ((x) + 1)) * 16 + ((c) & 15))
/* Planar layout for everything else: [C][H][W], no padding. */
#define PL(c, y, x, H, W) ((((c) * (H)) + (y)) * (W) + (x))

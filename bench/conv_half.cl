/* bench/conv_half.py's kernels: the inner loop of kernels/conv.cl (3x3, BLK layout, NB x XT
 * tile of float16 accumulators, bias + LeakyReLU; no pool, one input) with the storage and
 * the arithmetic type chosen by -D, to time reduced precision against float on a device
 * with cl_khr_fp16.
 *   HALF_STORE  0: activations and weights float; 1: half in memory (vload_half /
 *               vstore_half16: no cl_khr_fp16 needed for these)
 *   HALF_MATH   1: half arithmetic (half16 accumulators, half weights and activations;
 *               needs HALF_STORE = 1 and cl_khr_fp16)
 *   CIN, NB, XT as conv.cl's (CIN_A, NB, XT). */
#if HALF_MATH
#pragma OPENCL EXTENSION cl_khr_fp16 : enable
typedef half ACC;
typedef half16 ACC16;
#define LOAD_IN(i, p) ((p)[i])
#define LOAD_W(i, p) ((p)[i])
#define STORE_OUT(v, i, p) ((p)[i] = (v))
#define IN_T half
#define W_T half16
#define OUT_T half16
#elif HALF_STORE
typedef float ACC;
typedef float16 ACC16;
#define LOAD_IN(i, p) vload_half(i, p)
#define LOAD_W(i, p) vload_half16(i, p)
#define STORE_OUT(v, i, p) vstore_half16(v, i, p)
#define IN_T half
#define W_T half
#define OUT_T half
#else
typedef float ACC;
typedef float16 ACC16;
#define LOAD_IN(i, p) ((p)[i])
#define LOAD_W(i, p) ((p)[i])
#define STORE_OUT(v, i, p) ((p)[i] = (v))
#define IN_T float
#define W_T float16
#define OUT_T float16
#endif
/* W_T / OUT_T elements per 16 channels: 16 through a scalar half pointer, else 1 vector */
#if HALF_STORE && !HALF_MATH
#define VEC 16
#else
#define VEC 1
#endif

__kernel void conv3x3(__global const IN_T *restrict a, __global const W_T *restrict weight,
                      __global const ACC16 *restrict bias, __global OUT_T *restrict out,
                      const int H, const int W)
{
    const int x0 = get_global_id(0) * XT;
    const int y = get_global_id(1);
    const int g = get_global_id(2);
    const int wp = W + 2;
    const int plane = (H + 2) * wp * 16;
    ACC16 acc[NB][XT];
    _Pragma("unroll")
    for (int nb = 0; nb < NB; ++nb) {
        _Pragma("unroll")
        for (int i = 0; i < XT; ++i)
            acc[nb][i] = bias[g * NB + nb];
    }
    __global const W_T *wg = weight + g * CIN * 9 * NB * VEC;
    const int window = (y * wp + x0) * 16;
    for (int ci = 0; ci < CIN; ++ci) {
        __global const IN_T *src = a + (ci >> 4) * plane + window + (ci & 15);
        __global const W_T *wv = wg + ci * 9 * NB * VEC;
        _Pragma("unroll")
        for (int ky = 0; ky < 3; ++ky) {
            __global const IN_T *v = src + ky * wp * 16;
            _Pragma("unroll")
            for (int kx = 0; kx < 3; ++kx) {
                _Pragma("unroll")
                for (int nb = 0; nb < NB; ++nb) {
                    const ACC16 wk = LOAD_W((ky * 3 + kx) * NB + nb, wv);
                    _Pragma("unroll")
                    for (int i = 0; i < XT; ++i)
                        acc[nb][i] = LOAD_IN((i + kx) * 16, v) * wk + acc[nb][i];
                }
            }
        }
    }
    const int row = (y + 1) * wp + x0 + 1;
    _Pragma("unroll")
    for (int nb = 0; nb < NB; ++nb) {
        __global OUT_T *dst = out + ((g * NB + nb) * (plane / 16) + row) * VEC;
        _Pragma("unroll")
        for (int i = 0; i < XT; ++i) {
            ACC16 v = acc[nb][i];
            v = v > (ACC)0 ? v : (ACC)0.01f * v;
            if (x0 + i < W)
                STORE_OUT(v, i, dst);
        }
    }
}

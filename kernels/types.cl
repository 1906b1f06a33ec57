// Storage types of the warp kernels, chosen by -D defines from the host:
//   SRC_T, DST_T      OpenCL C element types (uchar, short, half, float, double, ...)
//   SRC_HALF/DST_HALF 1 for half storage (vload_half / vstore_half_rte)
//   DST_FLOAT         1 for float or double output (no rounding); otherwise the output is an
//                     integer type, rounded to nearest even and saturated (NaN -> 0).
//   USE_FP64          1 when a double buffer is used.

#if USE_FP64
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
#endif
#ifndef SRC_T
#define SRC_T float
#endif
#ifndef DST_T
#define DST_T float
#define DST_FLOAT 1
#endif

#define PASTE_SAT(T) convert_##T##_sat_rte
#define CONVERT_SAT(T) PASTE_SAT(T)

#if SRC_HALF
#define LOAD(p, i) vload_half((i), (p))
#else
#define LOAD(p, i) ((float)(p)[(i)])
#endif

#if DST_HALF
#define STORE(p, i, v) vstore_half_rte((v), (i), (p))
#elif DST_FLOAT
#define STORE(p, i, v) ((p)[(i)] = (DST_T)(v))
#else
#define STORE(p, i, v) ((p)[(i)] = CONVERT_SAT(DST_T)(v))
#endif

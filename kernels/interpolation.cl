// Interpolation from plain buffers (no image samplers), mirrored by birffd_cl/reference.py.
//
// The input is a C-order (or bricked, BRICKED) block (z, y, x, c) of shape src_shape = (nx, ny, nz) that starts at
// index src_offset of the full input volume. Continuous indices f are in full-volume voxel
// units (voxel centres at integers; the parameter cube spans [-0.5, n - 0.5]). Stencils are
// clamped to the volume ("nearest" extension inside the box), then to the block for safety.
//
// Each sampler has a scalar form (one point, CHANNELS values) and, for one channel, an 8-lane
// form beside it (the row kernel's float8 lanes, *_v), with the same rules and sums.
//
// Defines: SRC_T (storage type of src), LOAD(p, i) (read element i as float), SRC_FLOAT32
// (1: src is float, so the lanes may use AVX2's gather), CHANNELS (values per voxel), ORDER
// (0 nearest, 1 trilinear, 3 cubic B-spline: which samplers SAMPLE and SAMPLE_V are),
// WIDE_INDEX (1: element offsets of the lanes in 64 bits, for blocks of 2^31 elements or
// more), __AVX2__ and __AVX512F__ (set by the compiler for x86 targets with AVX2, AVX-512),
// CUBIC_PAIRS (set here: sample_cubic_v reads taps in pairs, gather_pairs_v), BRICKED (1:
// the block is stored in bricks of BRICK_X, BRICK_Y, BRICK_Z, kernels/brick.cl, which comes
// first and sets it; orders 0 and 1 only; 0 when not set).

#ifndef CHANNELS
#define CHANNELS 1
#endif
#ifndef ORDER
#define ORDER 1
#endif

#ifndef BRICKED
#define BRICKED 0
#endif
#if BRICKED && ORDER == 3
#error "bricked input is for orders 0 and 1 (the cubic stencil's taps are fixed C-order offsets)"
#endif

typedef float8 floatV;
#if WIDE_INDEX
typedef long8 indexV;
typedef long index_t;
#define CONVERT_INDEX convert_long8
#else
typedef int8 indexV;
typedef int index_t;
#define CONVERT_INDEX convert_int8
#endif

typedef struct {
    int4 shape;   // block (nx, ny, nz, 0)
    int4 offset;  // block start in the full volume
    int4 full;    // full volume (nx, ny, nz, 0)
} src_geometry;

// (1-w) a + w b: exact at both ends (mix() is not at w = 1), so voxel-aligned maps reproduce
// their input exactly, last voxel included.
#define LERP(a, b, w) ((1.0f - (w)) * (a) + (w) * (b))

inline size_t src_index(const src_geometry *g, int ix, int iy, int iz)
{
    ix = clamp(ix - g->offset.x, 0, g->shape.x - 1);
    iy = clamp(iy - g->offset.y, 0, g->shape.y - 1);
    iz = clamp(iz - g->offset.z, 0, g->shape.z - 1);
#if BRICKED
    return brick_offset(brick_strides(g->shape), ix, iy, iz) * CHANNELS;
#else
    return (((size_t)iz * g->shape.y + iy) * g->shape.x + ix) * CHANNELS;
#endif
}

// Plain vector operations (PoCL calls its vector min and clamp out of line): min(i, hi)
// and i clamped to [0, hi] (0 where hi < 0) of 8 lanes, and f clamped to [0, hi] with NaN
// read as 0 (clamp's fmax/fmin order).
inline int8 min_v(int8 i, int hi)
{
    return i > hi ? (int8)(hi) : i;
}

inline int8 clamp_v(int8 i, int hi)
{
    i = min_v(i, hi);
    return i < 0 ? (int8)(0) : i;
}

inline floatV clamp_fv(floatV f, float hi)
{
    f = f > 0.0f ? f : (floatV)(0.0f);
    return f < hi ? f : (floatV)(hi);
}

// Lanes: block-local element offsets of full-volume indices i along one axis (clamped to the
// block), and the 8 elements at offsets i: AVX2's 8-lane gather where the compiler targets it
// (x86 CPUs under PoCL) and the input is float32 with 32-bit offsets; otherwise 8 loads.
inline indexV local_v(int8 i, int offset, int size, int stride)
{
    return CONVERT_INDEX(clamp_v(i - offset, size - 1)) * stride;
}

// The same in the bricked layout (brick.cl): the clamped index split into its brick, at
// `stride` voxels per brick, and its place inside, shifted by `inner`.
inline indexV brick_local_v(int8 i, int offset, int size, int b, int inner, long stride)
{
    int8 l = clamp_v(i - offset, size - 1);
    return CONVERT_INDEX(l >> b) * (index_t)stride + CONVERT_INDEX((l & ((1 << b) - 1)) << inner);
}

// The lanes' offsets along x, y and z in the block's layout (bs: brick_strides, or unused).
#if BRICKED
#define BRICK_STRIDES(g) brick_strides((g)->shape)
#define LOCAL_X(g, bs, i) brick_local_v(i, (g)->offset.x, (g)->shape.x, BRICK_X, 0, (bs).x)
#define LOCAL_Y(g, bs, i) \
    brick_local_v(i, (g)->offset.y, (g)->shape.y, BRICK_Y, BRICK_X, (bs).y)
#define LOCAL_Z(g, bs, i) \
    brick_local_v(i, (g)->offset.z, (g)->shape.z, BRICK_Z, BRICK_X + BRICK_Y, (bs).z)
#else
#define BRICK_STRIDES(g) ((long4)(0L))
#define LOCAL_X(g, bs, i) local_v(i, (g)->offset.x, (g)->shape.x, 1)
#define LOCAL_Y(g, bs, i) local_v(i, (g)->offset.y, (g)->shape.y, (g)->shape.x)
#define LOCAL_Z(g, bs, i) local_v(i, (g)->offset.z, (g)->shape.z, (g)->shape.x * (g)->shape.y)
#endif

#if defined(__AVX2__) && SRC_FLOAT32 && !WIDE_INDEX
inline floatV gather_v(global const SRC_T *src, indexV i)
{
    return __builtin_ia32_gatherd_ps256((floatV)(0.0f), src, i, (floatV)(-1.0f), 4);
}
#else
inline floatV gather_v(global const SRC_T *src, indexV i)
{
    return (floatV)(LOAD(src, i.s0), LOAD(src, i.s1), LOAD(src, i.s2), LOAD(src, i.s3),
                    LOAD(src, i.s4), LOAD(src, i.s5), LOAD(src, i.s6), LOAD(src, i.s7));
}
#endif

// The two adjacent elements at offsets i and i + 1 of 8 lanes, *a and *b: with AVX-512 and
// float32 input one 64-bit gather (8 element pairs) in place of two 32-bit ones, so the
// cubic stencil's 64 taps per lane are 32 loads.
#if defined(__AVX512F__) && SRC_FLOAT32 && !WIDE_INDEX
#define CUBIC_PAIRS 1
inline void gather_pairs_v(global const SRC_T *src, indexV i, floatV *a, floatV *b)
{
    float16 f = as_float16(__builtin_ia32_gathersiv8df((double8)(0.0), src, i, (uchar)0xff, 4));
    *a = __builtin_shufflevector(f, f, 0, 2, 4, 6, 8, 10, 12, 14);
    *b = __builtin_shufflevector(f, f, 1, 3, 5, 7, 9, 11, 13, 15);
}
#else
#define CUBIC_PAIRS 0
#endif

// floor(f) of 8 lanes as integers (|f| < 2^31; exact: the truncation, less one where it
// rounded up), in plain vector operations: PoCL's vector floor, clamp and max are
// out-of-line calls (perf: 7% of the cubic kernel).
inline int8 floor_int_v(floatV f)
{
    int8 i = convert_int8(f);
    return i + (convert_float8(i) > f);
}

// floor(f) of one float as an integer (|f| < 2^31), the same plain operations (PoCL's
// floor is a call).
inline int floor_int(float f)
{
    int i = (int)f;
    return i - ((float)i > f);
}

inline void sample_nearest(global const SRC_T *src, const src_geometry *g, float3 f,
                           float *out)
{
    int ix = clamp((int)floor(f.x + 0.5f), 0, g->full.x - 1);
    int iy = clamp((int)floor(f.y + 0.5f), 0, g->full.y - 1);
    int iz = clamp((int)floor(f.z + 0.5f), 0, g->full.z - 1);
    size_t i = src_index(g, ix, iy, iz);
    for (int c = 0; c < CHANNELS; ++c)
        out[c] = LOAD(src, i + c);
}

inline floatV sample_nearest_v(global const SRC_T *src, const src_geometry *g, floatV fx,
                               floatV fy, floatV fz)
{
    long4 bs = BRICK_STRIDES(g);
    int8 ix = clamp_v(floor_int_v(fx + 0.5f), g->full.x - 1);  // plain operations
    int8 iy = clamp_v(floor_int_v(fy + 0.5f), g->full.y - 1);
    int8 iz = clamp_v(floor_int_v(fz + 0.5f), g->full.z - 1);
    return gather_v(src, LOCAL_X(g, bs, ix) + LOCAL_Y(g, bs, iy) + LOCAL_Z(g, bs, iz));
}

// Lower stencil index and weight of a 2-tap linear stencil on [0, n-1].
inline int linear_tap(float f, int n, float *w)
{
    f = clamp(f, 0.0f, (float)(n - 1));
    int i0 = min((int)floor(f), max(n - 2, 0));
    *w = f - (float)i0;
    return i0;
}

inline void sample_linear(global const SRC_T *src, const src_geometry *g, float3 f, float *out)
{
    float wx, wy, wz;
    int x0 = linear_tap(f.x, g->full.x, &wx);
    int y0 = linear_tap(f.y, g->full.y, &wy);
    int z0 = linear_tap(f.z, g->full.z, &wz);
    int x1 = min(x0 + 1, g->full.x - 1), y1 = min(y0 + 1, g->full.y - 1);
    int z1 = min(z0 + 1, g->full.z - 1);
    size_t i000 = src_index(g, x0, y0, z0), i100 = src_index(g, x1, y0, z0);
    size_t i010 = src_index(g, x0, y1, z0), i110 = src_index(g, x1, y1, z0);
    size_t i001 = src_index(g, x0, y0, z1), i101 = src_index(g, x1, y0, z1);
    size_t i011 = src_index(g, x0, y1, z1), i111 = src_index(g, x1, y1, z1);
    for (int c = 0; c < CHANNELS; ++c) {
        float c00 = LERP(LOAD(src, i000 + c), LOAD(src, i100 + c), wx);
        float c10 = LERP(LOAD(src, i010 + c), LOAD(src, i110 + c), wx);
        float c01 = LERP(LOAD(src, i001 + c), LOAD(src, i101 + c), wx);
        float c11 = LERP(LOAD(src, i011 + c), LOAD(src, i111 + c), wx);
        out[c] = LERP(LERP(c00, c10, wy), LERP(c01, c11, wy), wz);
    }
}

inline floatV sample_linear_v(global const SRC_T *src, const src_geometry *g, floatV fx,
                              floatV fy, floatV fz)
{
    long4 bs = BRICK_STRIDES(g);
    fx = clamp_fv(fx, (float)(g->full.x - 1));
    fy = clamp_fv(fy, (float)(g->full.y - 1));
    fz = clamp_fv(fz, (float)(g->full.z - 1));
    int8 x0 = min_v(convert_int8(fx), max(g->full.x - 2, 0));  // fx >= 0: truncation is floor
    int8 y0 = min_v(convert_int8(fy), max(g->full.y - 2, 0));
    int8 z0 = min_v(convert_int8(fz), max(g->full.z - 2, 0));
    floatV wx = fx - convert_float8(x0), wy = fy - convert_float8(y0);
    floatV wz = fz - convert_float8(z0);
    indexV lx0 = LOCAL_X(g, bs, x0), lx1 = LOCAL_X(g, bs, min_v(x0 + 1, g->full.x - 1));
    indexV ly0 = LOCAL_Y(g, bs, y0), ly1 = LOCAL_Y(g, bs, min_v(y0 + 1, g->full.y - 1));
    indexV lz0 = LOCAL_Z(g, bs, z0), lz1 = LOCAL_Z(g, bs, min_v(z0 + 1, g->full.z - 1));
    floatV c00 = LERP(gather_v(src, lz0 + ly0 + lx0), gather_v(src, lz0 + ly0 + lx1), wx);
    floatV c10 = LERP(gather_v(src, lz0 + ly1 + lx0), gather_v(src, lz0 + ly1 + lx1), wx);
    floatV c01 = LERP(gather_v(src, lz1 + ly0 + lx0), gather_v(src, lz1 + ly0 + lx1), wx);
    floatV c11 = LERP(gather_v(src, lz1 + ly1 + lx0), gather_v(src, lz1 + ly1 + lx1), wx);
    return LERP(LERP(c00, c10, wy), LERP(c01, c11, wy), wz);
}

// Cubic B-spline weights w[0..3] of the 4 taps floor(f)-1 .. floor(f)+2 at t = f - floor(f),
// for T float (sample_cubic) or float8 (the row kernel's lanes).
#define BSPLINE_WEIGHTS(T, t, w) do { \
        T t2_ = (t) * (t), t3_ = t2_ * (t), s_ = 1.0f - (t); \
        (w)[0] = (s_ * s_ * s_) * (1.0f / 6.0f); \
        (w)[1] = (4.0f - 6.0f * t2_ + 3.0f * t3_) * (1.0f / 6.0f); \
        (w)[2] = (1.0f + 3.0f * (t) + 3.0f * t2_ - 3.0f * t3_) * (1.0f / 6.0f); \
        (w)[3] = t3_ * (1.0f / 6.0f); \
    } while (0)

inline void bspline_weights(float t, float *w)
{
    BSPLINE_WEIGHTS(float, t, w);
}

inline void bspline_weights_v(float8 t, float8 *w)
{
    BSPLINE_WEIGHTS(float8, t, w);
}

// Cubic B-spline from prefiltered coefficients. The coefficient block is the full volume
// padded by CUBIC_PAD voxels on each side (offset already accounts for the pad), so the
// 4-tap stencil never needs clamping inside the parameter cube.
inline void sample_cubic(global const SRC_T *src, const src_geometry *g, float3 f, float *out)
{
    float fx = floor(f.x), fy = floor(f.y), fz = floor(f.z);
    float wxs[4], wys[4], wzs[4];
    bspline_weights(f.x - fx, wxs);
    bspline_weights(f.y - fy, wys);
    bspline_weights(f.z - fz, wzs);
    int x0 = (int)fx - 1, y0 = (int)fy - 1, z0 = (int)fz - 1;
    // separable sums: rows of 4 x-taps by wx, a plane's rows by wy, the planes by wz
    for (int c = 0; c < CHANNELS; ++c)
        out[c] = 0.0f;
    for (int k = 0; k < 4; ++k) {
        float plane[CHANNELS];
        for (int c = 0; c < CHANNELS; ++c)
            plane[c] = 0.0f;
        for (int j = 0; j < 4; ++j) {
            size_t i0 = src_index(g, x0, y0 + j, z0 + k), i1 = src_index(g, x0 + 1, y0 + j, z0 + k);
            size_t i2 = src_index(g, x0 + 2, y0 + j, z0 + k);
            size_t i3 = src_index(g, x0 + 3, y0 + j, z0 + k);
            for (int c = 0; c < CHANNELS; ++c) {
                float row = wxs[0] * LOAD(src, i0 + c) + wxs[1] * LOAD(src, i1 + c)
                            + wxs[2] * LOAD(src, i2 + c) + wxs[3] * LOAD(src, i3 + c);
                plane[c] += wys[j] * row;
            }
        }
        for (int c = 0; c < CHANNELS; ++c)
            out[c] += wzs[k] * plane[c];
    }
}

// The padded coefficient block holds every stencil inside the cube (sample_cubic), so the
// 4x4x4 stencil is placed once per lane (clamped to the block for safety) and its taps are
// fixed offsets from there. The sum is separable: each of the 16 rows of 4 x-taps weighted
// by wx, each plane's 4 rows by wy, the 4 planes by wz (84 multiply-adds in short
// independent chains, against 144 in one chain of 64 before: 1.2-1.6x
// faster for the kernel, measured A/B); sample_cubic sums in the same order.
inline floatV sample_cubic_v(global const SRC_T *src, const src_geometry *g, floatV fx,
                             floatV fy, floatV fz)
{
    int sy = g->shape.x, sz = g->shape.x * g->shape.y;
    int8 ix = floor_int_v(fx), iy = floor_int_v(fy), iz = floor_int_v(fz);
    floatV wx[4], wy[4], wz[4];
    bspline_weights_v(fx - convert_float8(ix), wx);
    bspline_weights_v(fy - convert_float8(iy), wy);
    bspline_weights_v(fz - convert_float8(iz), wz);
    int8 x0 = clamp_v(ix - 1 - g->offset.x, g->shape.x - 4);
    int8 y0 = clamp_v(iy - 1 - g->offset.y, g->shape.y - 4);
    int8 z0 = clamp_v(iz - 1 - g->offset.z, g->shape.z - 4);
    indexV base = CONVERT_INDEX(x0) + CONVERT_INDEX(y0) * sy + CONVERT_INDEX(z0) * sz;
    floatV acc = (floatV)(0.0f);
    for (int k = 0; k < 4; ++k) {
        floatV plane = (floatV)(0.0f);
        for (int j = 0; j < 4; ++j) {
            indexV r = base + (j * sy + k * sz);
            floatV t[4];
#if CUBIC_PAIRS
            gather_pairs_v(src, r, t, t + 1);
            gather_pairs_v(src, r + 2, t + 2, t + 3);
#else
            for (int i = 0; i < 4; ++i)
                t[i] = gather_v(src, r + i);
#endif
            floatV row = wx[0] * t[0] + wx[1] * t[1] + wx[2] * t[2] + wx[3] * t[3];
            plane += wy[j] * row;
        }
        acc += wz[k] * plane;
    }
    return acc;
}

// SAMPLE(src, g, f, out): one point, CHANNELS values; SAMPLE_V(src, g, fx, fy, fz): 8 lanes of
// one channel. Both at full-volume continuous indices.
#if ORDER == 0
#define SAMPLE sample_nearest
#define SAMPLE_V sample_nearest_v
#elif ORDER == 1
#define SAMPLE sample_linear
#define SAMPLE_V sample_linear_v
#else
#define SAMPLE sample_cubic
#define SAMPLE_V sample_cubic_v
#endif

// Warp a volume through the closed-form inverse, one output voxel or one output row per
// work-item, and the Jacobian-determinant map. Concatenated after closed_form.cl and
// interpolation.cl. Mirrored by birffd_cl/reference.py and birffd_cl/warpmap.py.
//
// The constant buffer holds CHAIN + 1 stage blocks, then the index map [M | c] (12 floats).
// Stage 0 is given in output-index coordinates of the whole output (x = (ix, iy, iz)); a
// launch covers the box of dst_shape voxels starting at dst_first in that frame, so
// slabbed, tiled and one-pass results are bitwise identical. Stage k > 0 takes stage k-1's
// parameters. The last stage's parameters are scaled, pn = param * n_in, and the input
// continuous index is f = M pn + c (INDEX_MAP 1) or f = pn - 0.5 (INDEX_MAP 0: the parameter
// cube spans the input box edge to edge, axes in order).
//
// Defines: ORDER (0, 1, 3), MODE_NEAREST (0: cval outside the cube, 1: clamp to the cube),
// MASS_PRESERVING (0/1), CUBIC_PAD, CHAIN (stages after the first), INDEX_MAP (0/1),
// INDEX_BOX (1: f outside the input box [-0.5, n - 0.5] is cval, or clamped with
// MODE_NEAREST), DST_T, STORE(p, i, v), plus those of closed_form.cl and interpolation.cl.

#ifndef MODE_NEAREST
#define MODE_NEAREST 0
#endif
#ifndef MASS_PRESERVING
#define MASS_PRESERVING 0
#endif
#ifndef CUBIC_PAD
#define CUBIC_PAD 0
#endif
#ifndef CHAIN
#define CHAIN 0
#endif
#ifndef INDEX_MAP
#define INDEX_MAP 0
#endif
#ifndef INDEX_BOX
#define INDEX_BOX 0
#endif
#define INDEX_OFFSET (BLOCK_SIZE * (CHAIN + 1))

typedef struct {
    float3 n_in;   // scale of the last stage's parameters: pn = param * n_in
    float3 n_box;  // input shape (x, y, z) in voxels, without the cubic pad
    float cval;
    float det_scale;
} warp_params;

inline int inside_box(float3 pn, float3 n)
{
    return pn.x >= 0.0f && pn.x <= n.x && pn.y >= 0.0f && pn.y <= n.y
        && pn.z >= 0.0f && pn.z <= n.z;
}

// Stage 0's pn at output-index point x (scale n).
inline float3 scaled_inverse(constant const float *blk, float3 x, float3 n)
{
    return (float3)(scaled_param(numerators(blk, 0, x), 0, n.x),
                    scaled_param(numerators(blk, 1, x), 1, n.y),
                    scaled_param(numerators(blk, 2, x), 2, n.z));
}

// Test one stage's parameters against [0, n] (constant mode) or clamp them (nearest).
inline int stage_ok(float3 *p, float3 n)
{
#if MODE_NEAREST
    if (isnan(p->x) || isnan(p->y) || isnan(p->z))
        return 0;
    *p = clamp(*p, (float3)(0.0f), n);
    return 1;
#else
    return inside_box(*p, n);
#endif
}

// The whole chain at output-index x: the last stage's pn, and with MASS_PRESERVING the
// product of the stages' det d(param)/d(input). 0 where no input maps.
inline int map_point(constant const float *blk, float3 x, float3 n, float3 *pn, float *det)
{
#if CHAIN == 0
    *pn = scaled_inverse(blk, x, n);
#if MASS_PRESERVING
    *det = inverse_jacobian_det(blk, x);
#endif
    return stage_ok(pn, n);
#else
    float3 one = (float3)(1.0f);
    float3 p = scaled_inverse(blk, x, one);
#if MASS_PRESERVING
    *det = inverse_jacobian_det(blk, x);
#endif
    if (!stage_ok(&p, one))
        return 0;
    for (int k = 1; k < CHAIN; ++k) {
#if MASS_PRESERVING
        *det *= inverse_jacobian_det_q(blk + BLOCK_SIZE * k, p, 1);
#endif
        p = stage_inverse(blk + BLOCK_SIZE * k, p, one);
        if (!stage_ok(&p, one))
            return 0;
    }
#if MASS_PRESERVING
    *det *= inverse_jacobian_det_q(blk + BLOCK_SIZE * CHAIN, p, 1);
#endif
    *pn = stage_inverse(blk + BLOCK_SIZE * CHAIN, p, n);
    return stage_ok(pn, n);
#endif
}

// Continuous input index of pn; 0 where it leaves the input box (INDEX_BOX, constant mode).
inline int input_index(constant const float *blk, float3 pn, float3 n_box, float3 *f)
{
#if INDEX_MAP
    constant const float *m = blk + INDEX_OFFSET;
    *f = (float3)(m[0] * pn.x + m[1] * pn.y + m[2] * pn.z + m[3],
                  m[4] * pn.x + m[5] * pn.y + m[6] * pn.z + m[7],
                  m[8] * pn.x + m[9] * pn.y + m[10] * pn.z + m[11]);
#else
    *f = pn - 0.5f;
#endif
#if INDEX_BOX
#if MODE_NEAREST
    *f = clamp(*f, (float3)(-0.5f), n_box - 0.5f);
#else
    if (!inside_box(*f + 0.5f, n_box))
        return 0;
#endif
#endif
    return 1;
}

inline void store_cval(global DST_T *dst, size_t o, float cval)
{
    for (int c = 0; c < CHANNELS; ++c)
        STORE(dst, o + c, cval);
}

// Sample the input at continuous index f (scaled by |det| with MASS_PRESERVING) into dst[o...].
inline void sample_store(global const SRC_T *src, const src_geometry *g, const warp_params *w,
                         float3 f, float det, global DST_T *dst, size_t o)
{
    float v[CHANNELS];
    SAMPLE(src, g, f + (float)CUBIC_PAD, v);
#if MASS_PRESERVING
    float scale = fabs(det * w->det_scale);
    for (int c = 0; c < CHANNELS; ++c)
        v[c] *= scale;
#endif
    for (int c = 0; c < CHANNELS; ++c)
        STORE(dst, o + c, v[c]);
}

// The output voxel at output-index x: map it through the chain, sample, store at dst[o ...].
inline void warp_store(global const SRC_T *src, const src_geometry *g, const warp_params *w,
                       constant const float *blk, float3 x, global DST_T *dst, size_t o)
{
    float3 pn, f;
    float det = 1.0f;
    if (!map_point(blk, x, w->n_in, &pn, &det) || !input_index(blk, pn, w->n_box, &f)) {
        store_cval(dst, o, w->cval);
        return;
    }
    sample_store(src, g, w, f, det, dst, o);
}

inline float3 box_size(int4 full)
{
    return (float3)((float)(full.x - 2 * CUBIC_PAD), (float)(full.y - 2 * CUBIC_PAD),
                    (float)(full.z - 2 * CUBIC_PAD));
}

kernel void warp_voxel(global const SRC_T *src, global DST_T *dst, constant const float *blk,
                       int4 src_shape, int4 src_offset, int4 src_full, int4 dst_shape,
                       int4 dst_first, float4 n_in, float cval, float det_scale)
{
    int ix = get_global_id(0), iy = get_global_id(1), iz = get_global_id(2);
    if (ix >= dst_shape.x || iy >= dst_shape.y || iz >= dst_shape.z)
        return;
    src_geometry g = {src_shape, src_offset, src_full};
    warp_params w = {n_in.xyz, box_size(src_full), cval, det_scale};
    float3 x = (float3)((float)(ix + dst_first.x), (float)(iy + dst_first.y),
                        (float)(iz + dst_first.z));
    size_t o = (((size_t)iz * dst_shape.y + iy) * dst_shape.x + ix) * CHANNELS;
    warp_store(src, &g, &w, blk, x, dst, o);
}

// Row variant: one work-item per output row, VW = 8 voxels at a time in float8 lanes. Plane
// values are linear along the row, c + d * ix; rows are clipped analytically to where every
// planar numerator is non-negative (with one voxel of margin; the per-voxel test inside the
// interval keeps the rule identical to warp_voxel's).
#define VW 8
typedef float8 floatV;
#if WIDE_INDEX
typedef long8 indexV;
#define CONVERT_INDEX convert_long8
#else
typedef int8 indexV;
#define CONVERT_INDEX convert_int8
#endif
#define LANES ((float8)(0.0f, 1.0f, 2.0f, 3.0f, 4.0f, 5.0f, 6.0f, 7.0f))

typedef struct {
    float2 p, q, a0, b0, a1, b1;  // (value at ix = 0, increment per voxel)
} axis_row;

inline float2 row_form(constant const float *blk, int axis, int plane, float y, float z)
{
    constant const float *pl = blk + 4 * (PLANES_PER_AXIS * axis + plane);
    return (float2)(pl[0] + pl[2] * y + pl[3] * z, pl[1]);
}

inline axis_row make_axis_row(constant const float *blk, int axis, float y, float z)
{
    axis_row r;
    r.a0 = row_form(blk, axis, PLANE_A0, y, z);
    r.a1 = row_form(blk, axis, PLANE_A1, y, z);
    r.p = r.q = r.b0 = r.b1 = (float2)(0.0f);
    if (axis == QUADRIC_AXIS) {
        r.p = row_form(blk, axis, PLANE_P, y, z);
        r.q = row_form(blk, axis, PLANE_Q, y, z);
        r.b0 = row_form(blk, axis, PLANE_B0, y, z);
        r.b1 = row_form(blk, axis, PLANE_B1, y, z);
    }
    return r;
}

// pn along the row (param * n, as scaled_param).
inline floatV row_param(const axis_row *r, int axis, floatV x, float n_in)
{
    floatV a0 = r->a0.x + r->a0.y * x;
    if (IS_AFFINE(axis))
        return a0;
    floatV a1 = r->a1.x + r->a1.y * x;
    if (axis != QUADRIC_AXIS)
        return n_in * (a0 / (a0 + a1));
    floatV p = r->p.x + r->p.y * x, q = r->q.x + r->q.y * x;
    floatV n = p * a0 + q * (r->b0.x + r->b0.y * x);
    floatV m = p * a1 + q * (r->b1.x + r->b1.y * x);
    return n_in * (n / (n + m));
}

// Shrink [lo, hi] to where c + d * x >= 0.
inline void clip_form(float2 cd, float *lo, float *hi)
{
    if (cd.y > 0.0f)
        *lo = fmax(*lo, -cd.x / cd.y);
    else if (cd.y < 0.0f)
        *hi = fmin(*hi, -cd.x / cd.y);
    else if (cd.x < 0.0f)
        *lo = INFINITY;
}

// AVX2's 8-lane gather where the compiler targets it (x86 CPUs under PoCL) and the input
// is float32 with 32-bit offsets; otherwise 8 scalar loads.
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

// Block-local element offsets of full-volume indices i along one axis (clamped to the block).
inline indexV local_v(int8 i, int offset, int size, int stride)
{
    return CONVERT_INDEX(clamp(i - offset, 0, size - 1)) * stride;
}

#if CHANNELS == 1 && !MASS_PRESERVING
#define VECTOR_SAMPLING 1
// Nearest, trilinear or cubic sample of 8 lanes at full-volume indices (fx, fy, fz).
inline floatV sample_v(global const SRC_T *src, const src_geometry *g, floatV fx, floatV fy,
                       floatV fz)
{
    int sy = g->shape.x, sz = g->shape.x * g->shape.y;
#if ORDER == 0
    int8 ix = clamp(convert_int8(floor(fx + 0.5f)), 0, g->full.x - 1);
    int8 iy = clamp(convert_int8(floor(fy + 0.5f)), 0, g->full.y - 1);
    int8 iz = clamp(convert_int8(floor(fz + 0.5f)), 0, g->full.z - 1);
    return gather_v(src, local_v(ix, g->offset.x, g->shape.x, 1)
                         + local_v(iy, g->offset.y, g->shape.y, sy)
                         + local_v(iz, g->offset.z, g->shape.z, sz));
#elif ORDER == 1
    fx = clamp(fx, 0.0f, (float)(g->full.x - 1));
    fy = clamp(fy, 0.0f, (float)(g->full.y - 1));
    fz = clamp(fz, 0.0f, (float)(g->full.z - 1));
    int8 x0 = min(convert_int8(fx), max(g->full.x - 2, 0));
    int8 y0 = min(convert_int8(fy), max(g->full.y - 2, 0));
    int8 z0 = min(convert_int8(fz), max(g->full.z - 2, 0));
    floatV wx = fx - convert_float8(x0), wy = fy - convert_float8(y0);
    floatV wz = fz - convert_float8(z0);
    indexV lx0 = local_v(x0, g->offset.x, g->shape.x, 1);
    indexV lx1 = local_v(min(x0 + 1, g->full.x - 1), g->offset.x, g->shape.x, 1);
    indexV ly0 = local_v(y0, g->offset.y, g->shape.y, sy);
    indexV ly1 = local_v(min(y0 + 1, g->full.y - 1), g->offset.y, g->shape.y, sy);
    indexV lz0 = local_v(z0, g->offset.z, g->shape.z, sz);
    indexV lz1 = local_v(min(z0 + 1, g->full.z - 1), g->offset.z, g->shape.z, sz);
    floatV c00 = LERP(gather_v(src, lz0 + ly0 + lx0), gather_v(src, lz0 + ly0 + lx1), wx);
    floatV c10 = LERP(gather_v(src, lz0 + ly1 + lx0), gather_v(src, lz0 + ly1 + lx1), wx);
    floatV c01 = LERP(gather_v(src, lz1 + ly0 + lx0), gather_v(src, lz1 + ly0 + lx1), wx);
    floatV c11 = LERP(gather_v(src, lz1 + ly1 + lx0), gather_v(src, lz1 + ly1 + lx1), wx);
    return LERP(LERP(c00, c10, wy), LERP(c01, c11, wy), wz);
#elif ORDER == 3
    // The padded coefficient block holds every stencil inside the cube (sample_cubic), so
    // the 4x4x4 stencil is placed once per lane (clamped to the block for safety) and its
    // taps are fixed offsets from there; sums in sample_cubic's order.
    floatV flx = floor(fx), fly = floor(fy), flz = floor(fz);
    floatV wx[4], wy[4], wz[4];
    bspline_weights_v(fx - flx, wx);
    bspline_weights_v(fy - fly, wy);
    bspline_weights_v(fz - flz, wz);
    int8 x0 = clamp(convert_int8(flx) - 1 - g->offset.x, 0, max(g->shape.x - 4, 0));
    int8 y0 = clamp(convert_int8(fly) - 1 - g->offset.y, 0, max(g->shape.y - 4, 0));
    int8 z0 = clamp(convert_int8(flz) - 1 - g->offset.z, 0, max(g->shape.z - 4, 0));
    indexV base = CONVERT_INDEX(x0) + CONVERT_INDEX(y0) * sy + CONVERT_INDEX(z0) * sz;
    floatV acc = (floatV)(0.0f);
    for (int k = 0; k < 4; ++k) {
        for (int j = 0; j < 4; ++j) {
            floatV wjk = wy[j] * wz[k];
            indexV r = base + (j * sy + k * sz);
            for (int i = 0; i < 4; ++i)
                acc += (wx[i] * wjk) * gather_v(src, r + i);
        }
    }
    return acc;
#endif
}
#endif

inline void store_cval_run(global DST_T *dst, size_t o, int count, float cval)
{
    for (int i = 0; i < count * CHANNELS; ++i)
        STORE(dst, o + i, cval);
}

// Plane value of a later chain stage at 8 points (sx, ty, uz).
inline floatV plane_v(constant const float *pl, floatV x, floatV y, floatV z)
{
    return pl[0] + pl[1] * x + pl[2] * y + pl[3] * z;
}

// One later chain stage (full form on every axis) on 8 lanes, scaled by n, in place.
inline void stage_inverse_v(constant const float *blk, floatV *s, floatV *t, floatV *u,
                            float3 n)
{
    floatV p[3];
    for (int axis = 0; axis < 3; ++axis) {
        constant const float *pl = blk + 4 * PLANES_PER_AXIS * axis;
        floatV pv = plane_v(pl + 4 * PLANE_P, *s, *t, *u);
        floatV qv = plane_v(pl + 4 * PLANE_Q, *s, *t, *u);
        floatV nn = pv * plane_v(pl + 4 * PLANE_A0, *s, *t, *u)
                    + qv * plane_v(pl + 4 * PLANE_B0, *s, *t, *u);
        floatV mm = pv * plane_v(pl + 4 * PLANE_A1, *s, *t, *u)
                    + qv * plane_v(pl + 4 * PLANE_B1, *s, *t, *u);
        p[axis] = nn / (nn + mm);
    }
    *s = n.x * p[0];
    *t = n.y * p[1];
    *u = n.z * p[2];
}

// Lanes whose parameters lie in [0, n] (constant mode), or all non-NaN lanes clamped there.
inline int8 stage_ok_v(floatV *s, floatV *t, floatV *u, float3 n)
{
#if MODE_NEAREST
    int8 ok = !(isnan(*s) | isnan(*t) | isnan(*u));
    *s = clamp(*s, 0.0f, n.x);
    *t = clamp(*t, 0.0f, n.y);
    *u = clamp(*u, 0.0f, n.z);
    return ok;
#else
    return (*s >= 0.0f) & (*s <= n.x) & (*t >= 0.0f) & (*t <= n.y) & (*u >= 0.0f)
           & (*u <= n.z);
#endif
}

kernel void warp_row(global const SRC_T *src, global DST_T *dst, constant const float *blk,
                     int4 src_shape, int4 src_offset, int4 src_full, int4 dst_shape,
                     int4 dst_first, float4 n_in, float cval, float det_scale)
{
    int iy = get_global_id(0), iz = get_global_id(1);
    if (iy >= dst_shape.y || iz >= dst_shape.z)
        return;
    src_geometry g = {src_shape, src_offset, src_full};
    warp_params w = {n_in.xyz, box_size(src_full), cval, det_scale};
    float3 first_n = CHAIN ? (float3)(1.0f) : w.n_in;
    float y = (float)(iy + dst_first.y), z = (float)(iz + dst_first.z);
    axis_row rs = make_axis_row(blk, 0, y, z);
    axis_row rt = make_axis_row(blk, 1, y, z);
    axis_row ru = make_axis_row(blk, 2, y, z);
    int nx = dst_shape.x, x_first = dst_first.x;
    int lo = 0, hi = nx - 1;
#if !MODE_NEAREST
    // Clip in the full output frame, then move to this launch's columns.
    float flo = (float)(x_first - 1), fhi = (float)(x_first + nx);
    if (QUADRIC_AXIS != 0) { clip_form(rs.a0, &flo, &fhi); clip_form(rs.a1, &flo, &fhi); }
    if (QUADRIC_AXIS != 1) { clip_form(rt.a0, &flo, &fhi); clip_form(rt.a1, &flo, &fhi); }
    if (QUADRIC_AXIS != 2) { clip_form(ru.a0, &flo, &fhi); clip_form(ru.a1, &flo, &fhi); }
    if (!(flo <= fhi)) {
        lo = nx;
        hi = nx - 1;
    } else {
        lo = max(0, (int)ceil(fmax(flo, (float)(x_first - 1))) - 1 - x_first);
        hi = min(nx - 1, (int)floor(fmin(fhi, (float)(x_first + nx))) + 1 - x_first);
    }
#endif
    size_t row = ((size_t)iz * dst_shape.y + iy) * nx;
    int start = min(lo, nx), stop = max(hi + 1, start);
    store_cval_run(dst, row * CHANNELS, start, cval);
    store_cval_run(dst, (row + stop) * CHANNELS, nx - stop, cval);
    for (int x0 = start; x0 < stop; x0 += VW) {
        int count = min(VW, stop - x0);
        floatV x = (float)(x0 + x_first) + LANES;
        floatV s = row_param(&rs, 0, x, first_n.x), t = row_param(&rt, 1, x, first_n.y);
        floatV u = row_param(&ru, 2, x, first_n.z);
        int8 ok = (convert_int8(LANES) < count) & stage_ok_v(&s, &t, &u, first_n);
#if CHAIN
        for (int k = 1; k <= CHAIN; ++k) {
            float3 n = k == CHAIN ? w.n_in : (float3)(1.0f);
            stage_inverse_v(blk + BLOCK_SIZE * k, &s, &t, &u, n);
            ok &= stage_ok_v(&s, &t, &u, n);
        }
#endif
#if INDEX_MAP
        constant const float *m = blk + INDEX_OFFSET;
        floatV fx = m[0] * s + m[1] * t + m[2] * u + m[3];
        floatV fy = m[4] * s + m[5] * t + m[6] * u + m[7];
        floatV fz = m[8] * s + m[9] * t + m[10] * u + m[11];
#else
        floatV fx = s - 0.5f, fy = t - 0.5f, fz = u - 0.5f;
#endif
#if INDEX_BOX
#if MODE_NEAREST
        fx = clamp(fx, -0.5f, w.n_box.x - 0.5f);
        fy = clamp(fy, -0.5f, w.n_box.y - 0.5f);
        fz = clamp(fz, -0.5f, w.n_box.z - 0.5f);
#else
        ok &= (fx >= -0.5f) & (fx <= w.n_box.x - 0.5f) & (fy >= -0.5f)
              & (fy <= w.n_box.y - 0.5f) & (fz >= -0.5f) & (fz <= w.n_box.z - 0.5f);
#endif
#endif
        size_t o = (row + x0) * CHANNELS;
        if (!any(ok)) {
            store_cval_run(dst, o, count, cval);
            continue;
        }
#ifdef VECTOR_SAMPLING
        floatV v = select((floatV)(cval), sample_v(src, &g, fx + (float)CUBIC_PAD,
                                                   fy + (float)CUBIC_PAD,
                                                   fz + (float)CUBIC_PAD), ok);
#if DST_FLOAT && !USE_FP64
        if (count == VW) {
            vstore8(v, 0, dst + o);
            continue;
        }
#endif
        float vs[VW];
        vstore8(v, 0, vs);
        for (int l = 0; l < count; ++l)
            STORE(dst, o + l, vs[l]);
#else
        float fxs[VW], fys[VW], fzs[VW];
        int oks[VW];
        vstore8(fx, 0, fxs);
        vstore8(fy, 0, fys);
        vstore8(fz, 0, fzs);
        vstore8(ok, 0, oks);
        for (int l = 0; l < count; ++l) {
            size_t ol = o + (size_t)l * CHANNELS;
            if (!oks[l]) {
                store_cval(dst, ol, cval);
                continue;
            }
            float det = 1.0f;
#if MASS_PRESERVING
            float3 pn;
            map_point(blk, (float3)((float)(x0 + l + x_first), y, z), w.n_in, &pn, &det);
#endif
            sample_store(src, &g, &w, (float3)(fxs[l], fys[l], fzs[l]), det, dst, ol);
        }
#endif
    }
}

// Jacobian determinant of the forward deformation at each output voxel (volume change,
// world units): 1 / (det_scale * det d(param)/d(index)) over the chain's stages; cval
// where no input maps. Built with MASS_PRESERVING 1 (the stages' determinants).
kernel void jacobian_voxel(global float *dst, constant const float *blk, int4 dst_shape,
                           float cval, float det_scale)
{
    int ix = get_global_id(0), iy = get_global_id(1), iz = get_global_id(2);
    if (ix >= dst_shape.x || iy >= dst_shape.y || iz >= dst_shape.z)
        return;
    float3 x = (float3)((float)ix, (float)iy, (float)iz), pn;
    float det = 1.0f;
    int inside = map_point(blk, x, (float3)(1.0f), &pn, &det);
    size_t o = ((size_t)iz * dst_shape.y + iy) * dst_shape.x + ix;
    dst[o] = inside ? 1.0f / (det_scale * det) : cval;
}

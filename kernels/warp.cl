// Warp a volume through the closed-form inverse, one output voxel or one output row per
// work-item, and the Jacobian-determinant map. Concatenated after types.cl, closed_form.cl,
// brick.cl, interpolation.cl, lattice.cl and lattice_line.cl (engine/opencl.py's
// PROGRAM_FILES). Mirrored by birffd_cl/engine/reference.py and birffd_cl/engine/warpmap.py.
//
// The constant buffer holds a header of STAGE_HEADER floats per stage (kind, L, M, N, offset
// of the stage's cell blocks, identity outside its cube, rest cells follow (lattice.cl),
// 1 spare, the rows (c, x, y, z) of
// its scaled rest-box parameters, and for stage 0 the rows of output index -> input
// index, used where it is the identity), the index map [M | c] (INDEX_MAP_FLOATS = 12 floats,
// row-major 3 x 4), then the blocks of stage 0 (at STAGE_BASE), stage 1, ...: one block
// for a single map, L * M * N for a lattice (lattice.cl). Stage 0 is given in output-index
// coordinates of the whole output (x = (ix, iy, iz)); a launch covers the box of dst_shape
// voxels starting at dst_first in that frame, so slabbed, tiled and one-pass results are
// bitwise identical. Stage k > 0 takes stage k-1's parameters. The last stage's parameters
// are scaled, pn = param * n_in, and the input continuous index is f = M pn + c (INDEX_MAP 1)
// or f = pn - 0.5 (INDEX_MAP 0: the parameter cube spans the input box edge to edge, axes in
// order).
//
// Defines: ORDER (0, 1, 3; with 3 the input is B-spline coefficients padded by CUBIC_PAD),
// MODE_NEAREST (0: cval outside the cube, 1: clamp to the cube), MASS_PRESERVING (0/1: scale
// samples by |det|; the Jacobian kernel is built with 1), CHAIN (stages after the first),
// INDEX_MAP (0/1), INDEX_BOX (1: f outside the input box [-0.5, n - 0.5] is cval, or clamped
// with MODE_NEAREST), CHANNELS (values per voxel), DST_T and STORE(p, i, v) (output type and
// store, types.cl), DST_FLOAT and USE_FP64 (the row kernel stores 8 float lanes at once when
// DST_FLOAT && !USE_FP64), LATTICE0 (stage 0's kind: LATTICE_SINGLE, LATTICE_PLANE or
// LATTICE_COLUMN, lattice.cl) with LAT0_L, LAT0_M, LAT0_N (its cells), LATER_LATTICES (1: a
// later stage may be a lattice or the identity outside, read from its header), plus those
// of closed_form.cl, interpolation.cl and lattice.cl. Shared with the
// host, which passes them to every build (birffd_cl/engine/opencl.py, shared_defines; the
// fallbacks below carry the same values, tests/test_kernel_constants.py holds them equal):
// CUBIC_PAD (voxels of edge padding per side of order 3's coefficients, launch.CUBIC_PAD),
// VW (voxels per step of the row kernel, its float8 lanes, launch.ROW_LANES),
// INDEX_MAP_FLOATS (floats of the index map, warpmap.INDEX_MAP_FLOATS), STAGE_HEADER (floats
// of a stage's header, warpmap.STAGE_HEADER). Defined here:
// INPUT_PAD (this build's pad: CUBIC_PAD with ORDER 3, else 0), VECTOR_SAMPLING (the row
// kernel samples its 8 lanes at once: one channel, no MASS_PRESERVING), DIRECT_IDENTITY
// (stage 0 alone: its identity voxels sample the input at their own point).

#ifndef MODE_NEAREST
#define MODE_NEAREST 0
#endif
#ifndef MASS_PRESERVING
#define MASS_PRESERVING 0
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
#ifndef CUBIC_PAD
#define CUBIC_PAD 12
#endif
#ifndef VW
#define VW 8
#endif
#ifndef INDEX_MAP_FLOATS
#define INDEX_MAP_FLOATS 12
#endif
#ifndef STAGE_HEADER
#define STAGE_HEADER 32
#endif
#ifndef LATTICE0
#define LATTICE0 0
#endif
#ifndef LAT0_L
#define LAT0_L 1
#endif
#ifndef LAT0_M
#define LAT0_M 1
#endif
#ifndef LAT0_N
#define LAT0_N 1
#endif
#ifndef LATER_LATTICES
#define LATER_LATTICES 0
#endif
#if VW != 8
#error "the row kernel's lanes are float8"
#endif
#if INDEX_MAP_FLOATS != 12
#error "the index map is [M | c], 3 x 4"
#endif
#if ORDER == 3
#define INPUT_PAD CUBIC_PAD
#else
#define INPUT_PAD 0
#endif
#if CHANNELS == 1 && !MASS_PRESERVING
#define VECTOR_SAMPLING 1
#endif
#if STAGE_HEADER != 32
#error "a stage header is kind, L, M, N, offset, identity, rest, 1 spare and two 3 x 4 blocks"
#endif
// Stage 0 alone and the identity outside its cube: those voxels take the input index of
// their own point (the header's output-index -> input-index rows), exactly.
#define DIRECT_IDENTITY (LATTICE0 && CHAIN == 0)
#define INDEX_OFFSET (STAGE_HEADER * (CHAIN + 1))
#define STAGE_BASE (INDEX_OFFSET + INDEX_MAP_FLOATS)
#define STAGE0(blk) ((blk) + STAGE_BASE)
#define STAGE_HDR(blk, k) ((blk) + STAGE_HEADER * (k))
#define STAGE_CELLS(blk, k) ((blk) + (int)STAGE_HDR(blk, k)[4])

typedef struct {
    float3 n_in;   // scale of the last stage's parameters: pn = param * n_in
    float3 n_box;  // input shape (x, y, z) in voxels, without the cubic pad
    float cval;
    float det_scale;
} warp_params;

// The constant/nearest rule, written once for one point (float coordinates, int mask 1/0)
// and 8 lanes (floatV, int8 mask -1/0): ok &= the points that sample the input, against the
// box [lo, hi] (float3): in constant mode those inside it, with MODE_NEAREST those that are
// not NaN, clamped into it (c0, c1, c2 are lvalues).
#if MODE_NEAREST
#define BOX_RULE(ok, c0, c1, c2, lo, hi) do { \
        (ok) &= !(isnan(c0) | isnan(c1) | isnan(c2)); \
        (c0) = clamp((c0), (lo).x, (hi).x); \
        (c1) = clamp((c1), (lo).y, (hi).y); \
        (c2) = clamp((c2), (lo).z, (hi).z); \
    } while (0)
#else
#define BOX_RULE(ok, c0, c1, c2, lo, hi) \
    ((ok) &= ((c0) >= (lo).x) & ((c0) <= (hi).x) & ((c1) >= (lo).y) & ((c1) <= (hi).y) \
             & ((c2) >= (lo).z) & ((c2) <= (hi).z))
#endif
// One stage's parameters against [0, n].
#define STAGE_RULE(ok, c0, c1, c2, n) BOX_RULE(ok, c0, c1, c2, (float3)(0.0f), n)

// The continuous input index (fx, fy, fz) of the last stage's (s, t, u), one point or lanes:
// f = M q + c (INDEX_MAP 1) or q - 0.5 (the callers apply, with INDEX_BOX, the rule against
// the input box [-0.5, n_box - 0.5]).
#define INDEX_ROW(m, r, s, t, u) \
    ((m)[4 * (r)] * (s) + (m)[4 * (r) + 1] * (t) + (m)[4 * (r) + 2] * (u) + (m)[4 * (r) + 3])
#if INDEX_MAP
#define TO_INDEX(blk, fx, fy, fz, s, t, u) do { \
        constant const float *m_ = (blk) + INDEX_OFFSET; \
        (fx) = INDEX_ROW(m_, 0, s, t, u); \
        (fy) = INDEX_ROW(m_, 1, s, t, u); \
        (fz) = INDEX_ROW(m_, 2, s, t, u); \
    } while (0)
#else
#define TO_INDEX(blk, fx, fy, fz, s, t, u) do { \
        (fx) = (s) - 0.5f; \
        (fy) = (t) - 0.5f; \
        (fz) = (u) - 0.5f; \
    } while (0)
#endif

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
    int ok = 1;
    STAGE_RULE(ok, p->x, p->y, p->z, n);
    return ok;
}

// The whole chain at output-index x: the last stage's pn, and with MASS_PRESERVING the
// product of the stages' det d(param)/d(input). 0 where no input maps.
#if !LATTICE0 && !LATER_LATTICES
inline int map_point(constant const float *blk, float3 x, float3 n, float3 *pn, float *det)
{
#if CHAIN == 0
    *pn = scaled_inverse(STAGE0(blk), x, n);
#if MASS_PRESERVING
    *det = inverse_jacobian_det(STAGE0(blk), x);
#endif
    return stage_ok(pn, n);
#else
    float3 one = (float3)(1.0f);
    float3 p = scaled_inverse(STAGE0(blk), x, one);
#if MASS_PRESERVING
    *det = inverse_jacobian_det(STAGE0(blk), x);
#endif
    if (!stage_ok(&p, one))
        return 0;
    for (int k = 1; k < CHAIN; ++k) {
#if MASS_PRESERVING
        *det *= inverse_jacobian_det_q(STAGE_CELLS(blk, k), p, 1);
#endif
        p = stage_inverse(STAGE_CELLS(blk, k), p, one);
        if (!stage_ok(&p, one))
            return 0;
    }
#if MASS_PRESERVING
    *det *= inverse_jacobian_det_q(STAGE_CELLS(blk, CHAIN), p, 1);
#endif
    *pn = stage_inverse(STAGE_CELLS(blk, CHAIN), p, n);
    return stage_ok(pn, n);
#endif
}
#endif

// Continuous input index of pn; 0 where it leaves the input box (INDEX_BOX, constant mode).
// Continuous input index of pn (of output-index x itself where `direct`, DIRECT_IDENTITY);
// 0 where it leaves the input box (INDEX_BOX, constant mode).
inline int input_index(constant const float *blk, float3 pn, float3 x, int direct, float3 n_box,
                       float3 *f)
{
    int ok = 1;
    float fx, fy, fz;
    TO_INDEX(blk, fx, fy, fz, pn.x, pn.y, pn.z);
#if DIRECT_IDENTITY
    if (direct) {
        constant const float *id = STAGE_HDR(blk, 0) + 20;
        fx = PLANE_AT(id, x.x, x.y, x.z);
        fy = PLANE_AT(id + 4, x.x, x.y, x.z);
        fz = PLANE_AT(id + 8, x.x, x.y, x.z);
    }
#endif
#if INDEX_BOX
    BOX_RULE(ok, fx, fy, fz, (float3)(-0.5f), n_box - 0.5f);
#endif
    *f = (float3)(fx, fy, fz);
    return ok;
}

// cval into the voxels dst[o ...] (all their channels).
inline void store_cval(global DST_T *dst, size_t o, int voxels, float cval)
{
    for (int i = 0; i < voxels * CHANNELS; ++i)
        STORE(dst, o + i, cval);
}

// The output voxel dst[o ...]: cval where ok is 0, else the sample at continuous index f
// (scaled by |det| with MASS_PRESERVING).
inline void store_voxel(global const SRC_T *src, const src_geometry *g, const warp_params *w,
                        int ok, float3 f, float det, global DST_T *dst, size_t o)
{
    if (!ok) {
        store_cval(dst, o, 1, w->cval);
        return;
    }
    float v[CHANNELS];
    SAMPLE(src, g, f + (float)INPUT_PAD, v);
#if MASS_PRESERVING
    float scale = fabs(det * w->det_scale);
    for (int c = 0; c < CHANNELS; ++c)
        v[c] *= scale;
#endif
    for (int c = 0; c < CHANNELS; ++c)
        STORE(dst, o + c, v[c]);
}

// Row variant: one work-item per output row, VW = 8 voxels at a time in float8 lanes. Plane
// values are linear along the row, c + d * ix; rows are clipped analytically to where every
// planar numerator is non-negative (with one voxel of margin; the per-voxel test inside the
// interval keeps the rule identical to warp_voxel's).
#define LANE_INDEX ((floatV)(0.0f, 1.0f, 2.0f, 3.0f, 4.0f, 5.0f, 6.0f, 7.0f))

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

// One later chain stage (full form on every axis) on 8 lanes, scaled by n, in place.
inline void stage_inverse_v(constant const float *blk, floatV *s, floatV *t, floatV *u,
                            float3 n)
{
    floatV p[3];
    for (int axis = 0; axis < 3; ++axis) {
        floatV nn, mm;
        FULL_FORM(floatV, blk + 4 * PLANES_PER_AXIS * axis, *s, *t, *u, nn, mm);
        p[axis] = nn / (nn + mm);
    }
    *s = n.x * p[0];
    *t = n.y * p[1];
    *u = n.z * p[2];
}

// The rule of a stage on 8 lanes at its input points (x, y, z): the stage rule, or, for a
// stage that is the identity outside its cube (a lattice with fixed outer faces), lanes
// whose parameters leave [0, n] take the stage's scaled rest-box parameters of the point
// (its header's rows) and stay valid. Returns the lanes mapped by the identity.
inline int8 stage_rule_v(constant const float *hdr, floatV x, floatV y, floatV z, floatV *s,
                         floatV *t, floatV *u, float3 n, int8 *ok)
{
    if (hdr[5] != 0.0f) {
        int8 inside = (*s >= 0.0f) & (*s <= n.x) & (*t >= 0.0f) & (*t <= n.y)
                      & (*u >= 0.0f) & (*u <= n.z);
        if (!lat_all8(inside)) {
            *s = select(PLANE_AT(hdr + 8, x, y, z), *s, inside);
            *t = select(PLANE_AT(hdr + 12, x, y, z), *t, inside);
            *u = select(PLANE_AT(hdr + 16, x, y, z), *u, inside);
        }
        return ~inside;
    }
    int8 k = *ok;
    STAGE_RULE(k, *s, *t, *u, n);
    *ok = k;
    return (int8)(0);
}

// Stage k of the chain on 8 lanes at its input points (x, y, z), its kind read from its
// header: the parameters scaled by n, and the rule.
inline void stage_v(constant const float *blk, int k, floatV x, floatV y, floatV z, float3 n,
                    floatV *s, floatV *t, floatV *u, int8 *ok)
{
    constant const float *hdr = STAGE_HDR(blk, k);
    constant const float *cells = blk + (int)hdr[4];
    int kind = (int)hdr[0];
    if (kind == LATTICE_SINGLE) {
        *s = x;
        *t = y;
        *u = z;
        stage_inverse_v(cells, s, t, u, n);
    } else {
        float rest_u = PLANE_AT(hdr + 16, x.s0, y.s0, z.s0) / n.z;
        lattice_inverse_v(cells, kind, (int)hdr[1], (int)hdr[2], (int)hdr[3], x, y, z, n,
                          rest_u, s, t, u);
    }
    int8 ident = stage_rule_v(hdr, x, y, z, s, t, u, n, ok);
    if (kind != LATTICE_SINGLE)
        lattice_rest_v(cells, hdr, ident, n, s, t, u);
}

// det d(param)/d(input) of stage k at its input point x, whose parameters (unscaled) are p:
// the cell's closed form, over the cells' count; the rest-box map outside an identity stage.
inline float stage_det(constant const float *blk, int k, float3 x, float3 p, float3 scale)
{
    constant const float *hdr = STAGE_HDR(blk, k);
    constant const float *cells = blk + (int)hdr[4];
    int kind = (int)hdr[0];
    if (kind == LATTICE_SINGLE)
        return k == 0 ? inverse_jacobian_det(cells, x) : inverse_jacobian_det_q(cells, x, 1);
    int l = (int)hdr[1], m = (int)hdr[2], n = (int)hdr[3];
    if (hdr[6] != 0.0f)  // p is phi_rest's: the cell needs the global parameters
        p = lattice_global(cells, hdr, x, scale);
    int off = p.x < 0.0f || p.x > 1.0f || p.y < 0.0f || p.y > 1.0f || p.z < 0.0f
              || p.z > 1.0f;
    if (off && hdr[5] != 0.0f) {
        float3 r0 = vload3(0, hdr + 9), r1 = vload3(0, hdr + 13), r2 = vload3(0, hdr + 17);
        return dot(r0, cross(r1, r2)) / (scale.x * scale.y * scale.z);
    }
    int a = clamp((int)floor(p.x * (float)l), 0, l - 1);
    int b = clamp((int)floor(p.y * (float)m), 0, m - 1);
    int c = clamp((int)floor(p.z * (float)n), 0, n - 1);
    float det = inverse_jacobian_det_q(lat_cell(cells, a, b, c, m, n), x, 1) / (float)(l * m * n);
    return hdr[6] != 0.0f ? det * lattice_rest_det(cells, l, m, n, p) : det;
}

#if LATTICE0
// Stage 0, a lattice, after its cells' parameters (s, t, u: lattice parameters scaled by
// first_n): the stage's rule and the rest lattice; returns the lanes mapped by the identity
// outside its cube.
LAT_HOT inline int8 lattice0_rule_v(constant const float *blk, floatV x, floatV y, floatV z,
                            float3 first_n, floatV *s, floatV *t, floatV *u, int8 *ok)
{
    int8 ident = stage_rule_v(STAGE_HDR(blk, 0), x, y, z, s, t, u, first_n, ok);
    lattice_rest_v(STAGE0(blk), STAGE_HDR(blk, 0), ident, first_n, s, t, u);
    return ident;
}

// The lattice parameters of 8 lanes at output-index points (x, y, z), scaled by first_n.
inline void lattice0_params_v(constant const float *blk, floatV x, floatV y, floatV z,
                              float3 first_n, floatV *s, floatV *t, floatV *u)
{
    lattice_inverse_v(STAGE0(blk), LATTICE0, LAT0_L, LAT0_M, LAT0_N, x, y, z, first_n,
                      PLANE_AT(STAGE_HDR(blk, 0) + 16, x.s0, y.s0, z.s0) / first_n.z, s, t, u);
}

// Stage 0, a lattice, on 8 lanes at output-index points (x, y, z).
inline int8 lattice0_v(constant const float *blk, floatV x, floatV y, floatV z, float3 first_n,
                       floatV *s, floatV *t, floatV *u, int8 *ok)
{
    lattice0_params_v(blk, x, y, z, first_n, s, t, u);
    return lattice0_rule_v(blk, x, y, z, first_n, s, t, u, ok);
}

// The same along a line `ln` (a row of the row kernel, a ray of the marcher) whose lanes are
// at its indices w (columns x0 .. x0 + count - 1 of the launch; points x, y, z): the
// lattice's line forms (lattice_line.cl, lat_row_inverse).
LAT_HOT inline int8 lattice0_row_v(constant const float *blk, lat_row *r, const lat_line *ln, int x0,
                           int count, floatV w, floatV x, floatV y, floatV z, float3 first_n,
                           floatV *s, floatV *t, floatV *u, int8 *ok)
{
    lat_row_inverse(r, STAGE0(blk), LATTICE0, ln, x0, count, w, first_n, s, t, u);
    return lattice0_rule_v(blk, x, y, z, first_n, s, t, u, ok);
}
#endif

#if LATTICE0 || LATER_LATTICES
// The whole chain at output-index x (one point, through the 8-lane stages): the last stage's
// pn, and with MASS_PRESERVING the product of the stages' det d(param)/d(input). Returns 0
// where no input maps, 2 where stage 0 alone is the identity (DIRECT_IDENTITY), else 1.
inline int map_point(constant const float *blk, float3 x, float3 n, float3 *pn, float *det)
{
    float3 first_n = CHAIN ? (float3)(1.0f) : n;
    floatV px = (floatV)(x.x), py = (floatV)(x.y), pz = (floatV)(x.z), s, t, u;
    int8 ok = (int8)(-1);
    int8 ident = (int8)(0);
#if LATTICE0
    ident = lattice0_v(blk, px, py, pz, first_n, &s, &t, &u, &ok);
#else
    float3 p0 = scaled_inverse(STAGE0(blk), x, first_n);
    s = (floatV)(p0.x);
    t = (floatV)(p0.y);
    u = (floatV)(p0.z);
    STAGE_RULE(ok, s, t, u, first_n);
#endif
#if MASS_PRESERVING
    *det = stage_det(blk, 0, x, (float3)(s.s0, t.s0, u.s0) / first_n, first_n);
#endif
    for (int k = 1; k <= CHAIN; ++k) {
        float3 nk = k == CHAIN ? n : (float3)(1.0f);
        float3 xk = (float3)(s.s0, t.s0, u.s0);
        stage_v(blk, k, s, t, u, nk, &s, &t, &u, &ok);
#if MASS_PRESERVING
        *det *= stage_det(blk, k, xk, (float3)(s.s0, t.s0, u.s0) / nk, nk);
#endif
    }
    *pn = (float3)(s.s0, t.s0, u.s0);
    return ok.s0 == 0 ? 0 : (DIRECT_IDENTITY && ident.s0 ? 2 : 1);
}
#endif

// The output voxel at output-index x: map it through the chain, sample, store at dst[o ...].
inline void warp_store(global const SRC_T *src, const src_geometry *g, const warp_params *w,
                       constant const float *blk, float3 x, global DST_T *dst, size_t o)
{
    float3 pn, f = (float3)(0.0f);
    float det = 1.0f;
    int code = map_point(blk, x, w->n_in, &pn, &det);
    int ok = code && input_index(blk, pn, x, code == 2, w->n_box, &f);
    store_voxel(src, g, w, ok, f, det, dst, o);
}

inline float3 box_size(int4 full)
{
    return (float3)((float)(full.x - 2 * INPUT_PAD), (float)(full.y - 2 * INPUT_PAD),
                    (float)(full.z - 2 * INPUT_PAD));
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

// The chain after stage 0 on 8 lanes at output-index points (x, y, z), from stage 0's
// parameters (s, t, u) (`ident`: lanes stage 0 maps by the identity): the continuous input
// indices f of the last stage's parameters, and the rule in ok (the row kernel's and the
// ray marcher's, kernels/raycast.cl).
inline void chain_to_index_v(constant const float *blk, const warp_params *w, floatV x,
                             floatV y, floatV z, int8 ident, floatV s, floatV t, floatV u,
                             int8 *ok, floatV *fx, floatV *fy, floatV *fz)
{
#if CHAIN
    for (int k = 1; k <= CHAIN; ++k) {
        float3 n = k == CHAIN ? w->n_in : (float3)(1.0f);
#if LATER_LATTICES
        stage_v(blk, k, s, t, u, n, &s, &t, &u, ok);
#else
        stage_inverse_v(STAGE_CELLS(blk, k), &s, &t, &u, n);
        int8 k_ok = *ok;
        STAGE_RULE(k_ok, s, t, u, n);
        *ok = k_ok;
#endif
    }
#endif
    floatV gx, gy, gz;
    TO_INDEX(blk, gx, gy, gz, s, t, u);
#if DIRECT_IDENTITY
    if (lat_any8(ident)) {
        constant const float *id = STAGE_HDR(blk, 0) + 20;
        gx = select(gx, PLANE_AT(id, x, y, z), ident);
        gy = select(gy, PLANE_AT(id + 4, x, y, z), ident);
        gz = select(gz, PLANE_AT(id + 8, x, y, z), ident);
    }
#endif
#if INDEX_BOX
    int8 b_ok = *ok;
    BOX_RULE(b_ok, gx, gy, gz, (float3)(-0.5f), w->n_box - 0.5f);
    *ok = b_ok;
#endif
    *fx = gx;
    *fy = gy;
    *fz = gz;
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
#if LATTICE0
    lat_row lr;
    const lat_line ln = {(float3)(0.0f, y, z), (float3)(1.0f, 0.0f, 0.0f)};
    lat_row_init(&lr, STAGE0(blk), LATTICE0, &ln, dst_first.x, dst_shape.x,
                 PLANE_AT(STAGE_HDR(blk, 0) + 16, (float)dst_first.x, y, z) / first_n.z);
#else
    axis_row rs = make_axis_row(STAGE0(blk), 0, y, z);
    axis_row rt = make_axis_row(STAGE0(blk), 1, y, z);
    axis_row ru = make_axis_row(STAGE0(blk), 2, y, z);
#endif
    int nx = dst_shape.x, x_first = dst_first.x;
    int lo = 0, hi = nx - 1;
#if !MODE_NEAREST && !LATTICE0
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
    store_cval(dst, row * CHANNELS, start, cval);
    store_cval(dst, (row + stop) * CHANNELS, nx - stop, cval);
    for (int x0 = start; x0 < stop; x0 += VW) {
        int count = min(VW, stop - x0);
        floatV x = (float)(x0 + x_first) + LANE_INDEX;
        int8 ok = convert_int8(LANE_INDEX) < count;
#if LATTICE0
        floatV s, t, u;
        int8 ident = lattice0_row_v(blk, &lr, &ln, x0, count, x, x, (floatV)(y), (floatV)(z),
                                    first_n, &s, &t, &u, &ok);
#else
        floatV s = row_param(&rs, 0, x, first_n.x), t = row_param(&rt, 1, x, first_n.y);
        floatV u = row_param(&ru, 2, x, first_n.z);
        STAGE_RULE(ok, s, t, u, first_n);
        int8 ident = (int8)(0);
#endif
        floatV fx, fy, fz;
        chain_to_index_v(blk, &w, x, (floatV)(y), (floatV)(z), ident, s, t, u, &ok, &fx, &fy,
                         &fz);
        size_t o = (row + x0) * CHANNELS;
        if (!any(ok)) {
            store_cval(dst, o, count, cval);
            continue;
        }
#ifdef VECTOR_SAMPLING
        floatV v = select((floatV)(cval), SAMPLE_V(src, &g, fx + (float)INPUT_PAD,
                                                   fy + (float)INPUT_PAD,
                                                   fz + (float)INPUT_PAD), ok);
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
            float det = 1.0f;
#if MASS_PRESERVING
            float3 pn;
            if (oks[l])
                map_point(blk, (float3)((float)(x0 + l + x_first), y, z), w.n_in, &pn, &det);
#endif
            store_voxel(src, &g, &w, oks[l], (float3)(fxs[l], fys[l], fzs[l]), det, dst,
                        o + (size_t)l * CHANNELS);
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

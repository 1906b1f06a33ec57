// Ray-marched render of a volume through the closed-form inverse, one pixel per work-item.
// Concatenated after types.cl, closed_form.cl, brick.cl, interpolation.cl, lattice.cl,
// lattice_line.cl, warp.cl (program "raycast", engine/opencl.py's PROGRAM_FILES),
// raycast_lattice.cl, raycast_lanes.cl (the unshaded composite and the sampler on 8
// samples at once) and raycast_forms.cl (the ray's clip, one map's stage 0 on per-ray
// forms); warp.cl's map_point / input_index and chain_to_index_v undo the deformation per
// sample (the warp's own code: one closed form serves warp and render); raycast_tables.cl
// follows. Mirrored in float64 by
// birffd_cl/engine/raycast_reference.py; launched by birffd_cl/engine/raycast.py.
//
// Rays live in the frame's index coordinates (the output grid the deformation is bound to,
// or the input grid itself with NO_DEFORM): pixel (i, j) starts at p00 + j du + i dv
// (parallel) or at the eye along p00 + j du + i dv (perspective, p00 relative to the
// eye), direction of unit length in
// index units. Samples are anchored on the ray, t_k = (k + u) * step (index units from the ray's
// start), k over the clip interval: the frame's box, then (single map at stage 0) the
// planar faces of the deformed region (linear along the ray, warp.cl's clip_form) and its
// quadric faces (quadratic along the ray, clip_quadratic), widened by one step; each
// sample keeps the warp's own inside test, so clipping only skips samples.
//
// Defines: RENDER_MODE (RENDER_COMPOSITE, RENDER_MIP, RENDER_ISO or RENDER_LABELS), NO_DEFORM
// (1: no deformation, the frame is the input's index space), SHADING (0/1: headlight Phong
// with normals J^-T grad f), FACE_CLIP (1: stage 0 is one map, clip to its faces),
// SKIP_EMPTY (1: skip empty space: the empty cube of frame blocks around a sample at a
// step, by the blocks' Chebyshev distances to a flagged one; 8 samples whose input blocks
// the transfer makes empty; labels: 8 samples whose labels are transparent), LATTICE_HINT
// (1: a lattice stage 0 along a ray by its line forms, LATTICE_RAY_FORMS; 0: searched per chunk;
// raycast_lattice.cl),
// LANE_COMPOSITE (derived here: unshaded composite, 8
// samples at a time by raycast_lanes.cl's composite_v), JITTER (1: samples at t_k = (k + u) * step, u = pixel_jitter
// in [0, 1), against wood-grain rings; 0: u = 0), RAY_FORMS (derived in raycast_forms.cl:
// stage 0 is one map, on the ray's forms), RAY_MAP_INLINE (1, default: a chunk's map inlined
// into the march; 0: the compiler decides, for A/B timings), plus
// those of warp.cl (ORDER, CHAIN, INDEX_MAP, INDEX_BOX, LATTICE0, ...). Shared with the
// host, which passes them to every build (birffd_cl/engine/opencl.py, shared_defines:
// birffd_cl/engine/raycast.py's constants; the fallbacks below carry the same values):
// RENDER_COMPOSITE, RENDER_MIP, RENDER_ISO, RENDER_LABELS (the modes), JITTER_SHIFT (the
// hash bits dropped from a pixel's jitter), ISO_REFINE
// (bisection steps of an iso hit), SKIP_BLOCK_SHIFT (log2 of the empty-space blocks' edge
// in input voxels; the host's flags cover each block and one block around it).

#ifndef RENDER_COMPOSITE
#define RENDER_COMPOSITE 0
#endif
#ifndef RENDER_MIP
#define RENDER_MIP 1
#endif
#ifndef RENDER_ISO
#define RENDER_ISO 2
#endif
#ifndef RENDER_LABELS
#define RENDER_LABELS 3
#endif
#ifndef ISO_REFINE
#define ISO_REFINE 6
#endif
#ifndef SKIP_BLOCK_SHIFT
#define SKIP_BLOCK_SHIFT 3
#endif
#ifndef SKIP_EMPTY
#define SKIP_EMPTY 0
#endif
#ifndef JITTER
#define JITTER 0
#endif
#ifndef JITTER_SHIFT
#define JITTER_SHIFT 8
#endif
#ifndef RENDER_MODE
#define RENDER_MODE RENDER_COMPOSITE
#endif
#ifndef NO_DEFORM
#define NO_DEFORM 0
#endif
#ifndef SHADING
#define SHADING 0
#endif
#ifndef FACE_CLIP
#define FACE_CLIP 0
#endif
// Unshaded composite: 8 samples at a time (raycast_lanes.cl's composite_v).
// RAY_MAP_INLINE (default 1): the map of a ray's chunk (to_input_ray_v, to_input_hint_v)
// inlined into the march, its lanes in registers and its latency overlapped with the
// sampling around it (a call passes them through memory); the shading's gradient keeps one
// call (to_input_v). 0: the compiler decides, for A/B timings.
#ifndef RAY_MAP_INLINE
#define RAY_MAP_INLINE 1
#endif
#if RAY_MAP_INLINE
#define RAY_MAP_HOT LAT_HOT inline
#define RAY_MAP_COLD inline __attribute__((noinline))
#else
#define RAY_MAP_HOT inline
#define RAY_MAP_COLD inline
#endif
#define LANE_COMPOSITE (RENDER_MODE == RENDER_COMPOSITE && !SHADING)

// Headlight Phong terms (the numpy mirror: raycast_reference.py's AMBIENT, DIFFUSE, ...).
#define AMBIENT 0.25f
#define DIFFUSE 0.75f
#define SPECULAR 0.3f
#define SHININESS 24.0f

typedef struct {
    global const SRC_T *src;
    src_geometry g;
    constant const float *blk;
    warp_params w;
} render_volume;

typedef struct {
    global const float4 *table;  // RGBA, alpha already corrected for the step
    float lo, scale;             // table index = (v - lo) * scale
    int size;
    float iso;
} transfer_fn;

// Continuous input index f of frame point x; 0 where nothing is sampled there (the warp's
// rule: outside the deformed region, or off the input box).
inline int to_input(const render_volume *v, float3 x, float3 *f)
{
#if NO_DEFORM
    *f = x;
    float3 hi = v->w.n_box - 0.5f;
    return x.x >= -0.5f && x.y >= -0.5f && x.z >= -0.5f && x.x <= hi.x && x.y <= hi.y
           && x.z <= hi.z;
#else
    float3 pn;
    float det = 1.0f;
    int code = map_point(v->blk, x, v->w.n_in, &pn, &det);
    return code && input_index(v->blk, pn, x, code == 2, v->w.n_box, f);
#endif
}

inline float value_at(const render_volume *v, float3 f)
{
    float out[CHANNELS];
    SAMPLE(v->src, &v->g, f + (float)INPUT_PAD, out);
    return out[0];
}

inline float4 lookup(const transfer_fn *tf, float value)
{
#if RENDER_MODE == RENDER_LABELS
    int i = floor_int(value + 0.5f);  // interpolation.cl: plain operations
    return (i >= 0 && i < tf->size) ? tf->table[i] : (float4)(0.0f);
#else
    float u = clamp((value - tf->lo) * tf->scale, 0.0f, (float)(tf->size - 1));
    int i0 = min((int)floor(u), tf->size - 2);
    float w = u - (float)i0;
    return LERP(tf->table[i0], tf->table[i0 + 1], w);
#endif
}

#if RENDER_MODE == RENDER_LABELS
// Lanes whose label `lookup` gives an opacity (NaN lanes too: the lane loop decides); a
// chunk without one adds nothing. (The same test on composite's blended entries made the
// smooth volume's frames slower: few of its chunks are wholly transparent.)
inline int8 visible_v(const transfer_fn *tf, floatV value)
{
    global const float *alpha = (global const float *)tf->table + 3;
    int8 i = floor_int_v(value + 0.5f);
    int8 in = (i >= 0) & (i < tf->size);
    int idx[VW];
    vstore8(4 * select((int8)(0), i, in), 0, idx);
    floatV a = (floatV)(alpha[idx[0]], alpha[idx[1]], alpha[idx[2]], alpha[idx[3]],
                        alpha[idx[4]], alpha[idx[5]], alpha[idx[6]], alpha[idx[7]]);
    return (in & (a > 0.0f)) | isnan(value);
}
#endif

// The scalar whose gradient gives the normal: the value, or a label's opacity.
inline float field_at(const render_volume *v, const transfer_fn *tf, float3 f)
{
#if RENDER_MODE == RENDER_LABELS
    return lookup(tf, value_at(v, f)).w > 0.0f ? 1.0f : 0.0f;
#else
    return value_at(v, f);
#endif
}

// Gradient in frame-index coordinates: J^T grad_f, grad_f by central differences of the
// input (one voxel), J = df/dx by central differences of the map (half a voxel; one-sided
// at the region's edge).
inline float3 frame_gradient(const render_volume *v, const transfer_fn *tf, float3 x, float3 f)
{
    float3 gf = (float3)(field_at(v, tf, f + (float3)(1.0f, 0.0f, 0.0f))
                             - field_at(v, tf, f - (float3)(1.0f, 0.0f, 0.0f)),
                         field_at(v, tf, f + (float3)(0.0f, 1.0f, 0.0f))
                             - field_at(v, tf, f - (float3)(0.0f, 1.0f, 0.0f)),
                         field_at(v, tf, f + (float3)(0.0f, 0.0f, 1.0f))
                             - field_at(v, tf, f - (float3)(0.0f, 0.0f, 1.0f)))
                * 0.5f;
#if NO_DEFORM
    return gf;
#else
    const float h = 0.5f;
    float g[3];
    for (int j = 0; j < 3; ++j) {
        float3 e = (float3)(j == 0, j == 1, j == 2) * h;
        float3 fp, fm, col;
        int okp = to_input(v, x + e, &fp), okm = to_input(v, x - e, &fm);
        if (okp && okm)
            col = (fp - fm) / (2.0f * h);
        else if (okp)
            col = (fp - f) / h;
        else if (okm)
            col = (f - fm) / h;
        else
            col = (float3)(0.0f);
        g[j] = dot(col, gf);
    }
    return (float3)(g[0], g[1], g[2]);
#endif
}

typedef struct {
    float3 o, d;     // ray start and unit direction, frame-index coordinates
    float3 light;    // unit world direction towards the eye
    float4 rt0, rt1, rt2;  // rows of d(frame index)/d(world): world gradient = R^T g
} ray_info;

// Headlight Phong, two-sided: rgb lit by the normal of the frame gradient g, at most 1
// (unchanged where the gradient vanishes); `shade` at the point x.
inline float3 shade_g(const ray_info *r, float3 g, float3 rgb)
{
    float3 gw = r->rt0.xyz * g.x + r->rt1.xyz * g.y + r->rt2.xyz * g.z;
    float len = length(gw);
    if (!(len > 0.0f))
        return rgb;
    float c = fabs(dot(gw, r->light)) / len;
    return fmin(rgb * (AMBIENT + DIFFUSE * c) + SPECULAR * pown(c, (int)SHININESS), 1.0f);
}

inline float3 shade(const render_volume *v, const transfer_fn *tf, const ray_info *r,
                    float3 x, float3 f, float3 rgb)
{
    return shade_g(r, frame_gradient(v, tf, x, f), rgb);
}

// The start offset in [0, 1) steps of pixel (i, j) of an image `width` wide: an integer
// hash of i * width + j (multiply-add, xor-shift-multiply), its top 32 - JITTER_SHIFT bits over 2^24,
// exact in float32 (the host's raycast.pixel_jitter, the same uint32 arithmetic).
inline float pixel_jitter(int i, int j, int width)
{
    uint x = (uint)i * (uint)width + (uint)j;
    x = x * 0x9e3779b9u + 0x632be5abu;  // spread neighbours apart
    x ^= x >> 16;
    x *= 0x7feb352du;
    x ^= x >> 15;
    x *= 0x846ca68bu;
    x ^= x >> 16;
    return (float)(x >> JITTER_SHIFT) * (1.0f / (float)(1u << (32 - JITTER_SHIFT)));
}

// The samples k0 .. k1 of a ray (t_k = (k + u) * step) that the clip interval can reach;
// empty (k0 > k1) for a ray that misses; *t_e: where it enters the box; with RAY_FORMS, *rf:
// stage 0's forms from there (set where the ray meets the box).
inline int2 ray_samples(const render_volume *v, float3 o, float3 d, float3 box_lo,
                        float3 box_hi, float3 sign, float step, float u, float *t_e,
                        ray_forms *rf)
{
    float t0 = 0.0f, t1 = INFINITY;
    clip_box(o, d, box_lo, box_hi, &t0, &t1);
    *t_e = t0;
    if (!(t0 <= t1))
        return (int2)(1, 0);
#if RAY_FORMS
    // from the box entry: smaller values, less cancellation (the faces' and the samples')
    ray_forms_init(rf, STAGE0(v->blk), o + t0 * d, d, t0);
#endif
#if FACE_CLIP
    float s0 = 0.0f, s1 = t1 - t0;
    clip_faces(rf, sign, &s0, &s1);
    if (!(s0 <= s1))
        return (int2)(1, 0);
    t1 = t0 + s1;
    t0 = t0 + s0;
#endif
    return (int2)((int)ceil(fmax(t0 / step - u - 1.0f, 0.0f)),
                  (int)floor(t1 / step - u + 1.0f));
}

// Continuous input indices of 8 frame points (lanes) and the lanes that sample the input:
// stage 0 on the lanes, then warp.cl's chain_to_index_v (the row kernel's own chain).
RAY_MAP_HOT int8 to_input_hint_v(const render_volume *v, floatV x, floatV y, floatV z, int8 ok,
                            floatV *fx, floatV *fy, floatV *fz, ray_hint *hint)
{
#if NO_DEFORM
    *fx = x;
    *fy = y;
    *fz = z;
    BOX_RULE(ok, x, y, z, (float3)(-0.5f), v->w.n_box - 0.5f);
    return ok;
#else
    float3 first_n = CHAIN ? (float3)(1.0f) : v->w.n_in;
    floatV s, t, u;
#if LATTICE_RAY_FORMS
    int8 ident = hint ? lattice0_ray_v(v->blk, x, y, z, first_n, &s, &t, &u, &ok, hint)
                      : lattice0_v(v->blk, x, y, z, first_n, &s, &t, &u, &ok);
#elif LATTICE0
    int8 ident = lattice0_v(v->blk, x, y, z, first_n, &s, &t, &u, &ok);
#else
    constant const float *blk = STAGE0(v->blk);
    floatV p[3];
    for (int axis = 0; axis < 3; ++axis) {
        constant const float *pl = blk + 4 * PLANES_PER_AXIS * axis;
        floatV nn = PLANE_AT(pl + 4 * PLANE_A0, x, y, z), mm;
        if (axis == QUADRIC_AXIS)
            FULL_FORM(floatV, pl, x, y, z, nn, mm);
        else
            mm = PLANE_AT(pl + 4 * PLANE_A1, x, y, z);
        float n = axis == 0 ? first_n.x : axis == 1 ? first_n.y : first_n.z;
        p[axis] = IS_AFFINE(axis) ? nn : n * (nn / (nn + mm));
    }
    s = p[0];
    t = p[1];
    u = p[2];
    STAGE_RULE(ok, s, t, u, first_n);
    int8 ident = (int8)(0);
#endif
    chain_to_index_v(v->blk, &v->w, x, y, z, ident, s, t, u, &ok, fx, fy, fz);
    return ok;
#endif
}

// to_input_hint_v without a ray's hint.
RAY_MAP_COLD int8 to_input_v(const render_volume *v, floatV x, floatV y, floatV z, int8 ok,
                       floatV *fx, floatV *fy, floatV *fz)
{
    return to_input_hint_v(v, x, y, z, ok, fx, fy, fz, 0);
}

// to_input_hint_v of the ray's samples at parameters tv (points x, y, z): with RAY_FORMS
// stage 0 from the ray's forms (raycast_forms.cl), then the chain as there.
RAY_MAP_HOT int8 to_input_ray_v(const render_volume *v, const ray_forms *rf, floatV tv, floatV x,
                           floatV y, floatV z, int8 ok, floatV *fx, floatV *fy, floatV *fz,
                           ray_hint *hint)
{
#if RAY_FORMS
    floatV s, t, u;
    ray_stage0_v(rf, tv, CHAIN ? (float3)(1.0f) : v->w.n_in, &ok, &s, &t, &u);
    chain_to_index_v(v->blk, &v->w, x, y, z, (int8)(0), s, t, u, &ok, fx, fy, fz);
    return ok;
#else
    return to_input_hint_v(v, x, y, z, ok, fx, fy, fz, hint);
#endif
}

#if SHADING && RENDER_MODE == RENDER_COMPOSITE
// frame_gradient on 8 lanes (frame points x, y, z; input indices f; lanes `ok`): the same
// central differences, the map's through to_input_v.
inline void frame_gradient_v(const render_volume *v, floatV x, floatV y, floatV z, floatV fx,
                             floatV fy, floatV fz, int8 ok, floatV *g)
{
    const float p = (float)INPUT_PAD;
    floatV gf[3];
    gf[0] = (SAMPLE_V(v->src, &v->g, fx + 1.0f + p, fy + p, fz + p)
             - SAMPLE_V(v->src, &v->g, fx - 1.0f + p, fy + p, fz + p)) * 0.5f;
    gf[1] = (SAMPLE_V(v->src, &v->g, fx + p, fy + 1.0f + p, fz + p)
             - SAMPLE_V(v->src, &v->g, fx + p, fy - 1.0f + p, fz + p)) * 0.5f;
    gf[2] = (SAMPLE_V(v->src, &v->g, fx + p, fy + p, fz + 1.0f + p)
             - SAMPLE_V(v->src, &v->g, fx + p, fy + p, fz - 1.0f + p)) * 0.5f;
#if NO_DEFORM
    for (int j = 0; j < 3; ++j)
        g[j] = gf[j];
#else
    const float h = 0.5f;
    for (int j = 0; j < 3; ++j) {
        floatV ex = (floatV)(j == 0 ? h : 0.0f), ey = (floatV)(j == 1 ? h : 0.0f);
        floatV ez = (floatV)(j == 2 ? h : 0.0f);
        floatV px, py, pz, mx, my, mz;
        int8 okp = to_input_v(v, x + ex, y + ey, z + ez, ok, &px, &py, &pz);
        int8 okm = to_input_v(v, x - ex, y - ey, z - ez, ok, &mx, &my, &mz);
        int8 both = okp & okm, only_p = okp & ~okm, only_m = okm & ~okp;
        floatV cx = select(select(select((floatV)(0.0f), (fx - mx) / h, only_m), (px - fx) / h,
                                  only_p), (px - mx) / (2.0f * h), both);
        floatV cy = select(select(select((floatV)(0.0f), (fy - my) / h, only_m), (py - fy) / h,
                                  only_p), (py - my) / (2.0f * h), both);
        floatV cz = select(select(select((floatV)(0.0f), (fz - mz) / h, only_m), (pz - fz) / h,
                                  only_p), (pz - mz) / (2.0f * h), both);
        g[j] = cx * gf[0] + cy * gf[1] + cz * gf[2];
    }
#endif
}
#endif

// One sample of value `val` at frame point x (input index f, ray parameter t) into the
// accumulated premultiplied colour: composite (front to back; g its frame gradient),
// labels (first labelled voxel) or iso (first crossing, refined between t_prev and t);
// *early set where the ray ends here.
inline float4 sample_step(const render_volume *v, const transfer_fn *tf, const ray_info *r,
                          float3 x, float3 f, float t, float val, float3 g, float4 acc,
                          float *t_prev, uint *early, float ert_alpha)
{
#if RENDER_MODE == RENDER_ISO
    if (!(val >= tf->iso)) {
        *t_prev = t;
        return acc;
    }
    if (!isnan(*t_prev)) {
        float lo = *t_prev, hi = t;
        for (int it = 0; it < ISO_REFINE; ++it) {
            float mid = 0.5f * (lo + hi);
            float3 fm;
            if (to_input(v, r->o + mid * r->d, &fm) && value_at(v, fm) >= tf->iso)
                hi = mid;
            else
                lo = mid;
        }
        float3 fh;
        x = r->o + hi * r->d;
        if (to_input(v, x, &fh))
            f = fh;
    }
    float3 rgb = lookup(tf, tf->iso).xyz;
#else
    float4 c = lookup(tf, val);
    if (c.w <= 0.0f)
        return acc;
    float3 rgb = c.xyz;
#endif
#if SHADING && RENDER_MODE == RENDER_COMPOSITE
    rgb = shade_g(r, g, rgb);  // the lanes' gradient at x (frame_gradient_v)
#elif SHADING
    rgb = shade(v, tf, r, x, f, rgb);
#endif
#if RENDER_MODE == RENDER_COMPOSITE
    acc.xyz += (1.0f - acc.w) * c.w * rgb;
    acc.w += (1.0f - acc.w) * c.w;
    *early = acc.w >= ert_alpha;
    return acc;
#else
    *early = 1;
    return (float4)(rgb, 1.0f);
#endif
}

// Lanes whose sample's stencil may read a voxel the transfer makes visible: the flag of the
// block of floor(f) in the sampled array (the host dilates the flags by one block, which
// covers every stencil's reach).
inline int8 occupied_v(global const uchar *occ, int4 dims, floatV fx, floatV fy, floatV fz)
{
    // interpolation.cl's floor_int_v, clamp_v: plain operations (PoCL's are calls)
    int8 bx = clamp_v(floor_int_v(fx + (float)INPUT_PAD) >> SKIP_BLOCK_SHIFT, dims.x - 1);
    int8 by = clamp_v(floor_int_v(fy + (float)INPUT_PAD) >> SKIP_BLOCK_SHIFT, dims.y - 1);
    int8 bz = clamp_v(floor_int_v(fz + (float)INPUT_PAD) >> SKIP_BLOCK_SHIFT, dims.z - 1);
    int8 i = (bz * dims.y + by) * dims.x + bx;
    int8 flag = (int8)(occ[i.s0], occ[i.s1], occ[i.s2], occ[i.s3], occ[i.s4], occ[i.s5],
                       occ[i.s6], occ[i.s7]);
    return flag != 0;
}

// clamp((int)floor(q), 0, hi) in plain operations (PoCL's floor, min, max are calls).
inline int floor_clamp(float q, int hi)
{
    int i = floor_int(q);
    i = i > hi ? hi : i;
    return i < 0 ? 0 : i;
}

// Sample k0 itself where its frame block may hold a visible sample; else the last sample
// at or before the ray's exit from the empty cube of blocks around it, at least k0 + 1. The
// host flags a frame block (edge 2^SKIP_BLOCK_SHIFT frame voxels from `lo`) from the input
// blocks its corners map to, dilated by one block, and stores per block its Chebyshev
// distance D in blocks to the nearest flagged one (0: flagged; a cap where none is): the
// blocks b - (D - 1) .. b + (D - 1) are all empty, so is every point of their box (a point
// off the grid has the empty status of the edge block it clamps to, which lies in that
// range too).
LAT_HOT inline int skip_block(global const uchar *focc, int4 dims, float3 lo, float3 o, float3 d,
                              float step, float u, int k0)
{
    const float edge = (float)(1 << SKIP_BLOCK_SHIFT);
    float3 x = o + (((float)k0 + u) * step) * d;
    float3 q = (x - lo) * (1.0f / edge);  // edge 2^k: exact
    int3 b = (int3)(floor_clamp(q.x, dims.x - 1), floor_clamp(q.y, dims.y - 1),
                    floor_clamp(q.z, dims.z - 1));
    int dist = focc[(b.z * dims.y + b.y) * dims.x + b.x];
    if (dist == 0)
        return k0;
    float3 blo = lo + convert_float3(b - (dist - 1)) * edge;
    float3 bhi = lo + convert_float3(b + dist) * edge;
    // the exit in plain operations (PoCL's select, isless, fmin, floor, max are calls)
    float3 tx = ((d > 0.0f ? bhi : blo) - o) / d;
    tx = d != 0.0f ? tx : (float3)(INFINITY);
    float t_exit = tx.x < tx.y ? tx.x : tx.y;
    t_exit = t_exit < tx.z ? t_exit : tx.z;
    float ke = t_exit / step - u;
    ke = ke < 0x1p30f ? ke : 0x1p30f;
    int k = floor_int(ke);
    return k > k0 + 1 ? k : k0 + 1;
}

kernel void raycast(global const SRC_T *src, global float *dst, global uint *stats,
                    global float *depth,
                    constant const float *blk, global const float4 *table,
                    global const uchar *occ, int4 occ_dims, global const uchar *focc,
                    int4 focc_dims, float4 focc_lo, int4 src_full,
                    int2 image, float4 eye, float4 p00, float4 du, float4 dv, float4 fwd,
                    float4 rt0, float4 rt1, float4 rt2, float4 ri0, float4 ri1, float4 ri2,
                    float4 box_lo, float4 box_hi, float4 face_sign, float4 n_in,
                    float4 tf_range, float4 background, float step, float ert_alpha)
{
    int j = get_global_id(0), i = get_global_id(1);
    if (j >= image.x || i >= image.y)
        return;
    render_volume v;
    v.src = src;
    v.g = (src_geometry){src_full, (int4)(0), src_full};
    v.blk = blk;
    v.w = (warp_params){n_in.xyz, box_size(src_full), 0.0f, 1.0f};
    transfer_fn tf = {table, tf_range.x, tf_range.y, (int)tf_range.z, tf_range.w};
    ray_info r;
    // parallel: p is the ray's start; perspective: p00 is relative to the eye (the host
    // subtracts it in float64), so p is the ray's direction without cancellation
    float3 p = p00.xyz + (float)j * du.xyz + (float)i * dv.xyz;
    r.o = eye.w != 0.0f ? p : eye.xyz;
    float3 d = eye.w != 0.0f ? fwd.xyz : p;
    r.d = normalize(d);
    float3 dw = ri0.xyz * r.d.x + ri1.xyz * r.d.y + ri2.xyz * r.d.z;
    r.light = -normalize(dw);
    r.rt0 = rt0;
    r.rt1 = rt1;
    r.rt2 = rt2;
#if JITTER
    const float u = pixel_jitter(i, j, image.x);
#else
    const float u = 0.0f;
#endif
    float t_e;
    ray_forms rf;
    int2 ks = ray_samples(&v, r.o, r.d, box_lo.xyz, box_hi.xyz, face_sign.xyz, step, u, &t_e,
                          &rf);
    size_t pix = (size_t)i * image.x + j;
    uint samples = 0, early = 0;
    ray_hint hint;  // a lattice stage 0 along the ray (raycast_lattice.cl)
    ray_hint_init(&hint, blk, n_in.xyz, r.o, r.d, step, u, ks);
    float hit_t = INFINITY;  // where the opacity first reaches 1/2 (a hit: its sample)
#if RENDER_MODE == RENDER_MIP
    floatV best = (floatV)(NAN);
#elif LANE_COMPOSITE
    floatV acc_rgb[3] = {(floatV)(0.0f), (floatV)(0.0f), (floatV)(0.0f)};  // colour, lanes
    float trans = 1.0f;                 // and its transmittance, 1 - alpha
    lane_chunk pending = {.count = 0};  // sampled, composited after the next chunk
#define COMPOSITE_PENDING()                                                          \
    (samples += composite_pending(&pending, table, tf.lo, tf.scale, tf.size, ert_alpha, \
                                  acc_rgb, &trans, &hit_t, &early))
#else
    float4 acc = (float4)(0.0f);
    float t_prev = NAN;
#endif
    for (int k0 = ks.x; k0 <= ks.y && !early; k0 += VW) {
#if SKIP_EMPTY
        int k_next = skip_block(focc, focc_dims, focc_lo.xyz, r.o, r.d, step, u, k0);
        if (k_next > k0) {  // lane 0 is in an empty frame block: go to the block's exit
            k0 = k_next - VW;
#if RENDER_MODE != RENDER_MIP && !LANE_COMPOSITE
            t_prev = NAN;
#endif
            continue;
        }
#endif
        int count = ks.y - k0 + 1 < VW ? ks.y - k0 + 1 : VW;  // min, a call in PoCL
        ray_hint_chunk(&hint, k0, count);
        floatV tv = ((float)k0 + u + LANE_INDEX) * step;
        floatV fx, fy, fz, xv = r.o.x + tv * r.d.x, yv = r.o.y + tv * r.d.y;
        floatV zv = r.o.z + tv * r.d.z;
        int8 ok = to_input_ray_v(&v, &rf, tv, xv, yv, zv, convert_int8(LANE_INDEX) < count,
                                 &fx, &fy, &fz, &hint);
#if SKIP_EMPTY
        int8 busy = ok & occupied_v(occ, occ_dims, fx, fy, fz);
#else
        int8 busy = ok;
#endif
        if (!lat_any8(busy)) {
#if LANE_COMPOSITE
            COMPOSITE_PENDING();
            if (early)
                break;
#endif
            samples += count;
#if RENDER_MODE == RENDER_ISO
            // the last lane: below the iso value where it maps (its block holds none above)
            int last_ok[VW];
            float last_t[VW];
            vstore8(ok, 0, last_ok);
            vstore8(tv, 0, last_t);
            t_prev = last_ok[count - 1] ? last_t[count - 1] : NAN;
#endif
            continue;
        }
        floatV val = sample_march_v(src, &v.g, fx + (float)INPUT_PAD, fy + (float)INPUT_PAD,
                                    fz + (float)INPUT_PAD);
#if RENDER_MODE == RENDER_LABELS
        if (!lat_any8(ok & visible_v(&tf, val))) {  // all transparent: as the lane loop, unlit
            samples += count;
            continue;
        }
#endif
#if RENDER_MODE == RENDER_MIP
        // fmax(best, val) on the lanes ok, as plain operations (fmax is a call)
        best = ok && (val > best || isnan(best)) ? val : best;
        samples += count;
#elif LANE_COMPOSITE
        COMPOSITE_PENDING();
        if (early)
            break;  // this chunk lies past the ray's end
        pending = (lane_chunk){val, tv, ok, count};
#else
        float vals[VW], ts[VW], xs[VW], ys[VW], zs[VW];
        int oks[VW];
        vstore8(val, 0, vals);
        vstore8(tv, 0, ts);
        vstore8(ok, 0, oks);
        vstore8(fx, 0, xs);
        vstore8(fy, 0, ys);
        vstore8(fz, 0, zs);
        float gs[3][VW] = {{0.0f}};
#if SHADING && RENDER_MODE == RENDER_COMPOSITE
        floatV gv[3];
        frame_gradient_v(&v, xv, yv, zv, fx, fy, fz, ok, gv);
        for (int a = 0; a < 3; ++a)
            vstore8(gv[a], 0, gs[a]);
#endif
        for (int l = 0; l < count && !early; ++l) {
            ++samples;
            if (!oks[l]) {
                t_prev = NAN;
                continue;
            }
            float t = ts[l];
            float3 x = r.o + t * r.d, f = (float3)(xs[l], ys[l], zs[l]);
            float3 g = (float3)(gs[0][l], gs[1][l], gs[2][l]);
            acc = sample_step(&v, &tf, &r, x, f, t, vals[l], g, acc, &t_prev, &early,
                              ert_alpha);
            if (isinf(hit_t) && (acc.w >= 0.5f || early))
                hit_t = t;
        }
#endif
    }
#if RENDER_MODE == RENDER_MIP
    float m = fmax(fmax(fmax(best.s0, best.s1), fmax(best.s2, best.s3)),
                   fmax(fmax(best.s4, best.s5), fmax(best.s6, best.s7)));
    dst[pix] = m;
#else
#if LANE_COMPOSITE
    COMPOSITE_PENDING();
#undef COMPOSITE_PENDING
    float4 acc = (float4)(sum_v(acc_rgb[0]), sum_v(acc_rgb[1]), sum_v(acc_rgb[2]),
                          1.0f - trans);
#endif
    float4 out = acc + (1.0f - acc.w) * background;
    vstore4(out, pix, dst);
#endif
    stats[pix] = samples | (early << 31);
    depth[pix] = hit_t * length(dw);  // world distance along the ray from its start
}

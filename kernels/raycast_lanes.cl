// The ray marcher's unshaded composite on a chunk of 8 samples (lanes) at once, in plain
// vector operations (PoCL compiles vector clamp, floor, fmin/fmax as out-of-line calls):
// the transfer table read on the lanes and front-to-back compositing by a prefix product of
// the lanes' transparencies (a log-step scan) in place of raycast.cl's sample-by-sample
// loop; and the march's trilinear sampler from pair gathers (sample_march_v). Concatenated
// after interpolation.cl (floatV, indexV, the plain-operation lane helpers) and lattice.cl
// (LAT_HOT, lat_any8) and before raycast.cl, which calls them; the same sums as raycast.cl's `lookup` and `sample_step` up
// to float32 rounding (the opacity kept as its complement, the transmittance). Uses
// interpolation.cl's ORDER and CUBIC_PAIRS (AVX-512 pair gathers of float32 input).

#define ONES_V ((floatV)(1.0f))
// The march's hot helpers are LAT_HOT (lattice.cl's always_inline), inlined wherever
// called: PoCL's inliner left them as calls in the kernel's loop (A/B, the smooth 256^3
// bend at 512^2: 1.1-1.2x faster inlined).

// raycast.cl's `lookup` (composite table) on 8 lanes: RGBA c[0..3] blended between the two
// table entries around (value - lo) * scale, clamped to [0, size - 1], NaN read as 0 (numpy's
// table_lookup). Each lane's entries are two float4 loads, then transposed (A/B: 1.03-1.26x
// faster than four 64-bit gathers of channel pairs).
LAT_HOT inline void lookup_v(global const float4 *table, float lo, float scale, int size,
                             floatV value, floatV *c)
{
    floatV u = (value - lo) * scale;
    const float top = (float)(size - 1);
    u = u > 0.0f ? u : (floatV)(0.0f);  // NaN fails the test: 0
    u = u < top ? u : (floatV)(top);
    int8 i0 = convert_int8(u);  // u >= 0: the truncation is the floor
    i0 = i0 < size - 2 ? i0 : (int8)(size - 2);
    floatV w = u - convert_float8(i0);
    int8 ic = i0;
    floatV wc = w;
    private const int *is = (private const int *)&ic;
    private const float *ws = (private const float *)&wc;
    float4 e[VW];
    for (int l = 0; l < VW; ++l)
        e[l] = LERP(table[is[l]], table[is[l] + 1], ws[l]);
    c[0] = (floatV)(e[0].x, e[1].x, e[2].x, e[3].x, e[4].x, e[5].x, e[6].x, e[7].x);
    c[1] = (floatV)(e[0].y, e[1].y, e[2].y, e[3].y, e[4].y, e[5].y, e[6].y, e[7].y);
    c[2] = (floatV)(e[0].z, e[1].z, e[2].z, e[3].z, e[4].z, e[5].z, e[6].z, e[7].z);
    c[3] = (floatV)(e[0].w, e[1].w, e[2].w, e[3].w, e[4].w, e[5].w, e[6].w, e[7].w);
}

inline float sum_v(floatV v)
{
    float4 h = v.lo + v.hi;
    float2 q = h.lo + h.hi;
    return q.x + q.y;
}

// First lane set in mask m (8 where none is).
inline int first_lane(int8 m)
{
    int8 l = m ? convert_int8(LANE_INDEX) : (int8)(8);
    int4 h = l.lo < l.hi ? l.lo : l.hi;
    int2 q = h.lo < h.hi ? h.lo : h.hi;
    return q.x < q.y ? q.x : q.y;
}

// Lane l of v (a private copy: vstore8 is a call).
inline float lane_of(floatV v, int l)
{
    floatV c = v;
    return ((private float *)&c)[l];
}

// Composite the lanes `ok` of values `val` (ray parameters tv) in front of the colour so far
// (premultiplied, kept per lane: rgb[0..2], summed over the lanes at the ray's end; *trans
// its transmittance 1 - alpha): lane l adds its opacity a_l times the product of 1 - a over
// the lanes before it. The ray ends at the first lane whose
// opacity reaches ert_alpha (*early; later lanes add nothing); *hit_t is set (where still
// infinite) at the first lane where it reaches 1/2 or ends. Returns how many lanes were
// marched (`count`, or one past the last).
LAT_HOT inline int composite_v(global const float4 *table, float lo, float scale, int size,
                               floatV val, floatV tv, int8 ok, int count, float ert_alpha,
                               floatV *rgb, float *trans, float *hit_t, uint *early)
{
    floatV c[4];
    lookup_v(table, lo, scale, size, val, c);
    floatV a = ok && c[3] > 0.0f ? c[3] : (floatV)(0.0f);
    floatV ti = ONES_V - a;  // inclusive prefix products of 1 - a, lanes 0 .. l
    ti *= __builtin_shufflevector(ti, ONES_V, 8, 0, 1, 2, 3, 4, 5, 6);
    ti *= __builtin_shufflevector(ti, ONES_V, 8, 8, 0, 1, 2, 3, 4, 5);
    ti *= __builtin_shufflevector(ti, ONES_V, 8, 8, 8, 8, 0, 1, 2, 3);
    floatV te = __builtin_shufflevector(ti, ONES_V, 8, 0, 1, 2, 3, 4, 5, 6);  // lanes < l
    floatV opacity = 1.0f - *trans * ti;  // the ray's alpha after lane l
    int8 lane = convert_int8(LANE_INDEX);
    int8 live = ok && lane < count;
    int8 ends = live && opacity >= ert_alpha;
    int n = count;
    if (lat_any8(ends)) {
        int l = first_lane(ends);
        n = l + 1;
        *early = 1;
        a = lane <= l ? a : (floatV)(0.0f);
        ti = (floatV)(lane_of(ti, l));  // the transmittance through lane l
    }
    if (*hit_t == INFINITY) {
        int h = first_lane(live && (opacity >= 0.5f || ends));
        if (h < n)
            *hit_t = lane_of(tv, h);
    }
    floatV wgt = *trans * te * a;
    rgb[0] += wgt * c[0];
    rgb[1] += wgt * c[1];
    rgb[2] += wgt * c[2];
    *trans *= ti.s7;
    return n;
}

// A chunk of lanes sampled but not yet composited (count 0: none). The march composites it
// after sampling the next chunk, whose gathers are then in flight meanwhile (software
// pipelining; A/B, the smooth 256^3 bend at 512^2: 1.15x faster, the same image).
typedef struct {
    floatV val, tv;
    int8 ok;
    int count;
} lane_chunk;

// composite_v of the pending chunk *p, if there is one (returns its lanes marched, or 0);
// then there is none.
LAT_HOT inline int composite_pending(lane_chunk *p, global const float4 *table, float lo,
                                     float scale, int size, float ert_alpha, floatV *rgb,
                                     float *trans, float *hit_t, uint *early)
{
    int n = p->count ? composite_v(table, lo, scale, size, p->val, p->tv, p->ok, p->count,
                                   ert_alpha, rgb, trans, hit_t, early)
                     : 0;
    p->count = 0;
    return n;
}

// The marcher's 8-lane sampler, SAMPLE_V on the whole input (raycast.cl's geometry: no
// block offset): trilinear with AVX-512 takes each lane's x-pair of taps (x0, x0 + 1,
// adjacent) from one 64-bit gather, 4 gathers in place of 8, the same taps and sums as
// sample_linear_v; nearest in plain operations; an input one voxel wide, and order 3, as
// SAMPLE_V.
#if CUBIC_PAIRS && ORDER == 1
LAT_HOT inline floatV sample_march_v(global const SRC_T *src, const src_geometry *g, floatV fx,
                                     floatV fy, floatV fz)
{
    if (g->full.x < 2)
        return sample_linear_v(src, g, fx, fy, fz);
    int sy = g->full.x, sz = g->full.x * g->full.y;
    fx = clamp_fv(fx, (float)(g->full.x - 1));
    fy = clamp_fv(fy, (float)(g->full.y - 1));
    fz = clamp_fv(fz, (float)(g->full.z - 1));
    int8 x0 = min_v(convert_int8(fx), g->full.x - 2);  // fx >= 0: truncation is floor
    int8 y0 = min_v(convert_int8(fy), max(g->full.y - 2, 0));
    int8 z0 = min_v(convert_int8(fz), max(g->full.z - 2, 0));
    floatV wx = fx - convert_float8(x0), wy = fy - convert_float8(y0);
    floatV wz = fz - convert_float8(z0);
    indexV ly0 = CONVERT_INDEX(y0) * sy, ly1 = CONVERT_INDEX(min_v(y0 + 1, g->full.y - 1)) * sy;
    indexV lz0 = CONVERT_INDEX(z0) * sz, lz1 = CONVERT_INDEX(min_v(z0 + 1, g->full.z - 1)) * sz;
    indexV lx = CONVERT_INDEX(x0);
    floatV a, b, c[4];
    indexV rows[4] = {lz0 + ly0, lz0 + ly1, lz1 + ly0, lz1 + ly1};
    for (int r = 0; r < 4; ++r) {
        gather_pairs_v(src, rows[r] + lx, &a, &b);
        c[r] = LERP(a, b, wx);
    }
    return LERP(LERP(c[0], c[1], wy), LERP(c[2], c[3], wy), wz);
}
#elif ORDER == 0
// Nearest: sample_nearest_v's taps (the nearest voxel, clamped to the volume) in plain
// operations (PoCL's vector floor and clamp are calls; A/B, the frog's labels: faster).
LAT_HOT inline floatV sample_march_v(global const SRC_T *src, const src_geometry *g, floatV fx,
                                     floatV fy, floatV fz)
{
    int8 ix = clamp_v(floor_int_v(fx + 0.5f), g->full.x - 1);
    int8 iy = clamp_v(floor_int_v(fy + 0.5f), g->full.y - 1);
    int8 iz = clamp_v(floor_int_v(fz + 0.5f), g->full.z - 1);
    return gather_v(src, CONVERT_INDEX(ix) + CONVERT_INDEX(iy) * g->full.x
                             + CONVERT_INDEX(iz) * (g->full.x * g->full.y));
}
#else
#define sample_march_v SAMPLE_V
#endif

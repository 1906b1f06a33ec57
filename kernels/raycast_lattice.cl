// The ray marcher's lattice stage 0 along a ray. Concatenated after types.cl, closed_form.cl,
// brick.cl, interpolation.cl, lattice.cl, lattice_line.cl (lat_row_*) and warp.cl
// (lattice0_row_v), before raycast.cl, whose to_input_hint_v calls it with the ray's state (ray_hint). Same defines as raycast.cl
// (NO_DEFORM, and warp.cl's LATTICE0, LAT0_L, LAT0_M, LAT0_N), and LATTICE_HINT: how a ray
// finds its samples' cells,
//   0  lattice0_v's search at every chunk of 8 samples (to_input_hint_v);
//   1  (default) the lattice's line forms along the ray: lattice_line.cl's lat_row_*, the row
//      kernel's own code on a ray (a ray p0 + w e, w the sample's index from the ray's
//      first sample, e one step, meets every plane affinely in w); LATTICE_RAY_FORMS is derived:
//      this mode with a lattice stage 0.
// A ray's slab crossings are found once, in closed form, from its first sample; between
// crossings a chunk's planar parameters are one multiply-add per form and the ratio, and a
// chunk across a crossing takes each lane's slab from the crossings; a column lattice's
// quadric u is the kept cell's two quadratics in the sample index (LAT_U_QUADRATIC, made
// from its six line forms once per cell), the cell walked up or down the column where
// a lane leaves it (u is monotone along a column), the ray's first cell along the column
// guessed from its first sample's rest-box u. A sample within float32 rounding of a slab
// plane may take either slab (the two slabs' parameters agree on it: the lattice is C0),
// one on a quadric face the lower cell, as the numpy reference does (lat_row_column).

#ifndef NO_DEFORM
#define NO_DEFORM 0
#endif
#ifndef LATTICE_HINT
#define LATTICE_HINT 1
#endif
// A ray carries its lattice line forms.
#define LATTICE_RAY_FORMS (LATTICE0 && !NO_DEFORM && LATTICE_HINT)

#if LATTICE_RAY_FORMS
// A ray's lattice state: the ray from its first sample kb (one step per index), its
// samples' count n and first rest-box u, the lattice's forms along it (made at the first
// chunk mapped, `ready`: a ray that only skips empty space needs none), and the chunk
// being mapped (its first sample k0, count lanes).
typedef struct {
    lat_row r;
    lat_line ln;
    float rest_u;
    int kb, n, ready, k0, count;
} ray_hint;
#else
typedef int ray_hint;  // no state
#endif

// The state of the ray o + t d whose samples t_k = (k + u) * step run over ks (stage 0's
// block list blk, first stage's scale n_in).
inline void ray_hint_init(ray_hint *h, constant const float *blk, float3 n_in, float3 o,
                          float3 d, float step, float u, int2 ks)
{
#if LATTICE_RAY_FORMS
    float3 first_n = CHAIN ? (float3)(1.0f) : n_in;
    float3 p = o + (((float)ks.x + u) * step) * d;
    h->ln.p0 = p;
    h->ln.e = step * d;
    h->kb = ks.x;
    h->n = max(ks.y - ks.x + 1, 0);
    h->rest_u = PLANE_AT(STAGE_HDR(blk, 0) + 16, p.x, p.y, p.z) / first_n.z;
    h->ready = 0;
#else
    *h = 0;
#endif
}

// The next chunk: samples k0 .. k0 + count - 1.
inline void ray_hint_chunk(ray_hint *h, int k0, int count)
{
#if LATTICE_RAY_FORMS
    h->k0 = k0;
    h->count = count;
#endif
}

#if LATTICE_RAY_FORMS
// Stage 0 on the chunk of the ray that ray_hint_chunk set: warp.cl's lattice0_row_v along
// the ray (its forms made at the ray's first chunk mapped).
LAT_HOT inline int8 lattice0_ray_v(constant const float *blk, floatV x, floatV y, floatV z,
                                   float3 first_n, floatV *s, floatV *t, floatV *u, int8 *ok,
                                   ray_hint *hint)
{
    if (!hint->ready) {
        lat_row_init(&hint->r, STAGE0(blk), LATTICE0, &hint->ln, 0, hint->n, hint->rest_u);
        hint->ready = 1;
    }
    int x0 = hint->k0 - hint->kb;
    return lattice0_row_v(blk, &hint->r, &hint->ln, x0, hint->count, (float)x0 + LANE_INDEX,
                          x, y, z, first_n, s, t, u, ok);
}
#endif

// The ray marcher's lattice stage 0 along a ray. Concatenated after types.cl, closed_form.cl,
// interpolation.cl, lattice.cl and warp.cl (lat_cell, lat_quadric_u, lat_row_*,
// lattice0_params_v, lattice0_rule_v, lattice0_row_v), before raycast.cl, whose
// to_input_hint_v calls it with the ray's state (ray_hint). Same defines as raycast.cl
// (NO_DEFORM, and warp.cl's LATTICE0, LAT0_L, LAT0_M, LAT0_N; lattice.cl's LATTICE_COLUMN
// names the column kind), and LATTICE_HINT: how a ray finds its samples' cells,
//   0  lattice0_v's search at every chunk of 8 samples;
//   1  the cells of the ray's previous 8 samples as a hint, checked per lane;
//   2  (default) the lattice's line forms along the ray (lattice.cl's lat_row_*, the row
//      kernel's own code on a ray: a ray p0 + w e, w the sample's index from the ray's
//      first sample, e one step, meets every plane affinely in w); RAY_FORMS is derived:
//      this mode with a lattice stage 0.
// With 2, a ray's slab crossings are found once, in closed form, from its first sample;
// between crossings a chunk's planar parameters are one multiply-add per form and the
// ratio; a column lattice's quadric u is the kept cell's six line forms, the cell walked
// up or down the column where a lane leaves it (u is monotone along a column); the ray's
// first cell along the column is guessed from its first sample's rest-box u. A sample
// within float32 rounding of a slab plane may take either slab (the two slabs'
// parameters agree on it: the lattice is C0), one on a quadric face the lower cell, as the
// numpy reference does (lat_row_column).

#ifndef NO_DEFORM
#define NO_DEFORM 0
#endif
#ifndef LATTICE_HINT
#define LATTICE_HINT 2
#endif
// A ray carries its lattice line forms (LATTICE_HINT 2).
#define RAY_FORMS (LATTICE0 && !NO_DEFORM && LATTICE_HINT == 2)

#if RAY_FORMS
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
typedef int3 ray_hint;  // the cells of the ray's previous samples (LATTICE_HINT 1)
#endif

// The state of the ray o + t d whose samples t_k = (k + u) * step run over ks (stage 0's
// block list blk, first stage's scale n_in).
inline void ray_hint_init(ray_hint *h, constant const float *blk, float3 n_in, float3 o,
                          float3 d, float step, float u, int2 ks)
{
#if RAY_FORMS
    float3 first_n = CHAIN ? (float3)(1.0f) : n_in;
    float3 p = o + (((float)ks.x + u) * step) * d;
    h->ln.p0 = p;
    h->ln.e = step * d;
    h->kb = ks.x;
    h->n = max(ks.y - ks.x + 1, 0);
    h->rest_u = PLANE_AT(STAGE_HDR(blk, 0) + 16, p.x, p.y, p.z) / first_n.z;
    h->ready = 0;
#else
    *h = (int3)(-1);
#endif
}

// The next chunk: samples k0 .. k0 + count - 1.
inline void ray_hint_chunk(ray_hint *h, int k0, int count)
{
#if RAY_FORMS
    h->k0 = k0;
    h->count = count;
#endif
}

#if LATTICE0 && !NO_DEFORM
// Stage 0 on a chunk of the ray. LATTICE_HINT 2: the line forms (warp.cl's lattice0_row_v).
// LATTICE_HINT 1: a ray's next 8 samples mostly lie in the cells of its previous 8:
// lattice0_v (warp.cl) with the cells (a, b, c) of the previous lanes as a hint, checked on
// every lane the way
// lattice.cl's fast paths check the first lane's cell (inside both planes of the slab, the
// outer slabs also beyond their outer plane; a column's u in [0, 1], the end cells also
// beyond their ends): where every lane passes, they share that cell, the one
// lattice_inverse_v gives them (up to rounding on the cells' faces, where the two cells'
// parameters agree); else lattice0_v's cell search. The hint becomes the last lane's cells
// (from lattice parameters, before a rest lattice turns them into rest-box ones).
inline int lat_slab_hint(constant const float *cells, int axis, int count, floatV x, floatV y,
                         floatV z, int h, floatV *param)
{
    if (h < 0 || h >= count)
        return -1;
    int ia = axis == 0 ? h : 0, ib = axis == 1 ? h : 0, ic = axis == 2 ? h : 0;
    constant const float *pl = lat_cell(cells, ia, ib, ic, LAT0_M, LAT0_N)
                               + 4 * PLANES_PER_AXIS * axis;
    floatV a0 = PLANE_AT(pl + 4 * PLANE_A0, x, y, z);
    floatV a1 = PLANE_AT(pl + 4 * PLANE_A1, x, y, z);
    int8 in = ((a0 >= 0.0f) | (int8)(h == 0 ? -1 : 0))
              & ((a1 >= 0.0f) | (int8)(h == count - 1 ? -1 : 0));
    if (!all(in))
        return -1;
    *param = a0 / (a0 + a1);
    return h;
}

LAT_HOT inline int8 lattice0_ray_v(constant const float *blk, floatV x, floatV y, floatV z,
                           float3 first_n, floatV *s, floatV *t, floatV *u, int8 *ok,
                           ray_hint *hint)
{
#if RAY_FORMS
    if (!hint->ready) {
        lat_row_init(&hint->r, STAGE0(blk), LATTICE0, &hint->ln, 0, hint->n, hint->rest_u);
        hint->ready = 1;
    }
    int x0 = hint->k0 - hint->kb;
    return lattice0_row_v(blk, &hint->r, &hint->ln, x0, hint->count, (float)x0 + LANE_INDEX,
                          x, y, z, first_n, s, t, u, ok);
#else
    constant const float *cells = STAGE0(blk);
    floatV ls, lt, lu;
    int a = lat_slab_hint(cells, 0, LAT0_L, x, y, z, hint->x, &ls);
    int b = a < 0 ? -1 : lat_slab_hint(cells, 1, LAT0_M, x, y, z, hint->y, &lt);
    int c = -1;
    if (b >= 0) {
#if LATTICE0 == LATTICE_COLUMN
        c = hint->z;
        if (c >= 0 && c < LAT0_N) {
            lu = lat_quadric_u(lat_cell(cells, a, b, c, LAT0_M, LAT0_N), x, y, z);
            int8 in = ((lu >= 0.0f) | (int8)(c == 0 ? -1 : 0))
                      & ((lu <= 1.0f) | (int8)(c == LAT0_N - 1 ? -1 : 0));
            c = all(in) ? c : -1;
        } else {
            c = -1;
        }
#else
        c = lat_slab_hint(cells, 2, LAT0_N, x, y, z, hint->z, &lu);
#endif
    }
    if (c < 0) {
        lattice0_params_v(blk, x, y, z, first_n, s, t, u);
        // the cells of the last lane's lattice parameters (a guess: the next chunk checks it)
        float3 g = (float3)((*s).s7 / first_n.x, (*t).s7 / first_n.y, (*u).s7 / first_n.z);
        *hint = clamp(convert_int3_sat(floor(g * (float3)((float)LAT0_L, (float)LAT0_M, (float)LAT0_N))), (int3)(0),
                      (int3)(LAT0_L - 1, LAT0_M - 1, LAT0_N - 1));
    } else {
        *s = (convert_float8((int8)(a)) + ls) * (first_n.x / (float)LAT0_L);
        *t = (convert_float8((int8)(b)) + lt) * (first_n.y / (float)LAT0_M);
        *u = (convert_float8((int8)(c)) + lu) * (first_n.z / (float)LAT0_N);
    }
    return lattice0_rule_v(blk, x, y, z, first_n, s, t, u, ok);
#endif
}
#endif

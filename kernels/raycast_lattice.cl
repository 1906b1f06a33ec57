// The ray marcher's lattice stage 0 along a ray: lattice0_v started from the cells of the
// ray's previous samples. Concatenated after types.cl, closed_form.cl, interpolation.cl,
// lattice.cl and warp.cl (lat_cell, lat_quadric_u, lattice0_params_v, lattice0_rule_v),
// before raycast.cl, whose to_input_hint_v calls it. Same defines as
// raycast.cl (NO_DEFORM, and warp.cl's LATTICE0, LAT0_L, LAT0_M, LAT0_N; lattice.cl's
// LATTICE_COLUMN names the column kind).

#ifndef NO_DEFORM
#define NO_DEFORM 0
#endif

#if LATTICE0 && !NO_DEFORM
// A ray's next 8 samples mostly lie in the cells of its previous 8: lattice0_v (warp.cl)
// with the cells (a, b, c) of the previous lanes as a hint, checked on every lane the way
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

inline int8 lattice0_ray_v(constant const float *blk, floatV x, floatV y, floatV z,
                           float3 first_n, floatV *s, floatV *t, floatV *u, int8 *ok,
                           int3 *hint)
{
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
}
#endif

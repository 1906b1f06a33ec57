// Lattice stages: the closed-form inverse of a lattice of birational cells on 8 lanes.
// Mirrored by birffd_cl/engine/stages.py (Stage.inverse). Concatenated after closed_form.cl.
//
// A lattice stage's cells are blocks of BLOCK_SIZE floats, cell (a, b, c) at
// ((a * M + b) * N + c) * BLOCK_SIZE, each in the stage's input coordinates. A point's slab
// along an axis is the number of inner slab boundaries it lies past (the sign of A0 of the
// cell beyond each boundary); its parameter there is that slab's planar N / (N + M). A
// column lattice's u cell is the first along the point's column whose quadric u parameter
// is in [0, 1] (the two ends extrapolate). The global parameter is (slab + local) / count.
//
// A lattice whose rest positions are not the regular grid of its rest box (a finite apex's
// frustum, or rest positions given) has a rest lattice phi_rest: its header's float 6 is 1
// and its L * M * N rest cells of REST_BLOCK floats follow the cell blocks, each the 8
// homogeneous control points (w q, w) in rest-box parameters q, [i][j][k] in C order. The
// stage's output is then phi_rest of the global parameters (lattice_rest_v, after the
// stage rule: identity lanes keep the identity, nearest clamps the global parameters).
//
// The row kernel's lattice stage 0 (lat_row_*, lattice_line.cl) is built where LATTICE0 (stage
// 0's kind, a lattice: warp.cl's define, absent in the points program) is set, with
// LAT0_L, LAT0_M, LAT0_N (its cells); LAT_HOT (the attribute of its per-chunk helpers and
// of the ray marcher's hot ones, always_inline; empty: the compiler decides, for A/B
// timings).
//
// Defines, shared with the host, which passes them to every build (birffd_cl/engine/
// opencl.py, shared_defines; the fallbacks below carry the same values): the stage kinds
// LATTICE_SINGLE (one map), LATTICE_PLANE, LATTICE_COLUMN (birffd_cl/engine/stages.py),
// REST_BLOCK (floats of a rest cell, stages.REST_BLOCK), plus those of closed_form.cl
// (BLOCK_SIZE, PLANES_PER_AXIS, PLANE_*).

#ifndef LATTICE_SINGLE
#define LATTICE_SINGLE 0
#endif
#ifndef LATTICE_PLANE
#define LATTICE_PLANE 1
#endif
#ifndef LATTICE_COLUMN
#define LATTICE_COLUMN 2
#endif
#ifndef REST_BLOCK
#define REST_BLOCK 32
#endif

// The per-chunk helpers (and the marcher's, raycast_lanes.cl and raycast.cl) are inlined
// (PoCL leaves them calls otherwise, the lanes passed through memory); -DLAT_HOT= (empty)
// leaves that to the compiler, for A/B timings.
#ifndef LAT_HOT
#define LAT_HOT __attribute__((always_inline))
#endif

// any and all of a lane mask (-1 / 0) as plain operations (PoCL's are calls; the marcher's
// too).
LAT_HOT inline int lat_any8(int8 m)
{
    int4 h = m.lo | m.hi;
    int2 q = h.lo | h.hi;
    return (q.x | q.y) < 0;
}

LAT_HOT inline int lat_all8(int8 m)
{
    int4 h = m.lo & m.hi;
    int2 q = h.lo & h.hi;
    return (q.x & q.y) < 0;
}


inline constant const float *lat_cell(constant const float *cells, int a, int b, int c, int m,
                                      int n)
{
    return cells + ((a * m + b) * n + c) * BLOCK_SIZE;
}

// Smallest and largest of 8 lanes.
inline int lat_min8(int8 v)
{
    return min(min(min(v.s0, v.s1), min(v.s2, v.s3)), min(min(v.s4, v.s5), min(v.s6, v.s7)));
}

inline int lat_max8(int8 v)
{
    return max(max(max(v.s0, v.s1), max(v.s2, v.s3)), max(max(v.s4, v.s5), max(v.s6, v.s7)));
}

// Slab index (0 .. count - 1) of 8 points along `axis`.
inline int8 lat_slab(constant const float *cells, int axis, int count, int m, int n, float8 x,
                     float8 y, float8 z)
{
    int8 slab = (int8)(0);
    for (int a = 1; a < count; ++a) {
        int ia = axis == 0 ? a : 0, ib = axis == 1 ? a : 0, ic = axis == 2 ? a : 0;
        constant const float *pl = lat_cell(cells, ia, ib, ic, m, n)
                                   + 4 * (PLANES_PER_AXIS * axis + PLANE_A0);
        slab -= PLANE_AT(pl, x, y, z) >= 0.0f;  // true is -1 in vector comparisons
    }
    return slab;
}

// Planar parameter along `axis` of each point in its slab (only the slabs present are
// evaluated).
inline float8 lat_planar(constant const float *cells, int axis, int m, int n, int8 slab,
                         float8 x, float8 y, float8 z)
{
    int lo = lat_min8(slab), hi = lat_max8(slab);
    float8 out = (float8)(0.0f);
    for (int a = lo; a <= hi; ++a) {
        int ia = axis == 0 ? a : 0, ib = axis == 1 ? a : 0, ic = axis == 2 ? a : 0;
        constant const float *pl = lat_cell(cells, ia, ib, ic, m, n)
                                   + 4 * PLANES_PER_AXIS * axis;
        float8 a0 = PLANE_AT(pl + 4 * PLANE_A0, x, y, z);
        float8 a1 = PLANE_AT(pl + 4 * PLANE_A1, x, y, z);
        out = select(out, a0 / (a0 + a1), slab == a);
    }
    return out;
}

// Quadric u parameter of one cell at 8 points (the full form of axis 2).
inline float8 lat_quadric_u(constant const float *blk, float8 x, float8 y, float8 z)
{
    constant const float *pl = blk + 4 * PLANES_PER_AXIS * 2;
    float8 p = PLANE_AT(pl + 4 * PLANE_P, x, y, z), q = PLANE_AT(pl + 4 * PLANE_Q, x, y, z);
    float8 nn = p * PLANE_AT(pl + 4 * PLANE_A0, x, y, z)
                + q * PLANE_AT(pl + 4 * PLANE_B0, x, y, z);
    float8 mm = p * PLANE_AT(pl + 4 * PLANE_A1, x, y, z)
                + q * PLANE_AT(pl + 4 * PLANE_B1, x, y, z);
    return nn / (nn + mm);
}

// The same at one point.
inline float lat_quadric_u1(constant const float *blk, float x, float y, float z)
{
    constant const float *pl = blk + 4 * PLANES_PER_AXIS * 2;
    float p = PLANE_AT(pl + 4 * PLANE_P, x, y, z), q = PLANE_AT(pl + 4 * PLANE_Q, x, y, z);
    float nn = p * PLANE_AT(pl + 4 * PLANE_A0, x, y, z) + q * PLANE_AT(pl + 4 * PLANE_B0, x, y, z);
    float mm = p * PLANE_AT(pl + 4 * PLANE_A1, x, y, z) + q * PLANE_AT(pl + 4 * PLANE_B1, x, y, z);
    return nn / (nn + mm);
}

// (c, local u) along each point's column (a, b). The cells are tried from `start` (the
// cell of the first lane's rest position, where it most likely is) outwards, alternately
// up and down, until every lane has its cell.
inline float8 lat_column(constant const float *cells, int l, int m, int n, int8 sa, int8 sb,
                         float8 x, float8 y, float8 z, int start, int8 *slab_c)
{
    int alo = lat_min8(sa), ahi = lat_max8(sa), blo = lat_min8(sb), bhi = lat_max8(sb);
    float8 u = (float8)(0.0f);
    int8 c_out = (int8)(0);
    for (int a = alo; a <= ahi; ++a) {
        for (int b = blo; b <= bhi; ++b) {
            int8 mine = (sa == a) & (sb == b);
            if (!any(mine))
                continue;
            int8 found = (int8)(0);
            float8 u_first = (float8)(0.0f), u_last = (float8)(0.0f), u_hit = (float8)(0.0f);
            int8 c_hit = (int8)(0);
            for (int i = 0; i < 2 * n; ++i) {
                int c = start + ((i & 1) ? (i + 1) / 2 : -(i / 2));
                if (c < 0 || c >= n)
                    continue;
                float8 uc = lat_quadric_u(lat_cell(cells, a, b, c, m, n), x, y, z);
                if (c == 0)
                    u_first = uc;
                if (c == n - 1)
                    u_last = uc;
                int8 hit = ~found & (uc >= 0.0f) & (uc <= 1.0f);
                u_hit = select(u_hit, uc, hit);
                c_hit = select(c_hit, (int8)(c), hit);
                found |= hit;
                if (all(found | ~mine))  // every lane of this column has its cell
                    break;
            }
            int8 low = ~found & (u_first < 0.0f);
            int8 high = ~found & ~low;
            u_hit = select(select(u_hit, u_first, low), u_last, high);
            c_hit = select(select(c_hit, (int8)(0), low), (int8)(n - 1), high);
            u = select(u, u_hit, mine);
            c_out = select(c_out, c_hit, mine);
        }
    }
    *slab_c = c_out;
    return u;
}

// Slab and planar parameter along `axis` of 8 points. Fast path: the slab of the first lane
// (scalar sign count), kept when every lane is on its inner side of both of that slab's
// planes (the outer slabs also beyond their outer plane): then all lanes share it, which is
// what the slab count gives them (up to rounding on the planes themselves, where the two
// slabs' parameters agree). Otherwise each lane's own count (lat_slab, lat_planar).
inline int8 lat_axis(constant const float *cells, int axis, int count, int m, int n, float8 x,
                     float8 y, float8 z, float8 *param)
{
    int a = 0;
    for (int k = 1; k < count; ++k) {
        int ia = axis == 0 ? k : 0, ib = axis == 1 ? k : 0, ic = axis == 2 ? k : 0;
        constant const float *pl = lat_cell(cells, ia, ib, ic, m, n)
                                   + 4 * (PLANES_PER_AXIS * axis + PLANE_A0);
        a += PLANE_AT(pl, x.s0, y.s0, z.s0) >= 0.0f;
    }
    int ia = axis == 0 ? a : 0, ib = axis == 1 ? a : 0, ic = axis == 2 ? a : 0;
    constant const float *pl = lat_cell(cells, ia, ib, ic, m, n) + 4 * PLANES_PER_AXIS * axis;
    float8 a0 = PLANE_AT(pl + 4 * PLANE_A0, x, y, z);
    float8 a1 = PLANE_AT(pl + 4 * PLANE_A1, x, y, z);
    int8 in = ((a0 >= 0.0f) | (int8)(a == 0 ? -1 : 0)) & ((a1 >= 0.0f) | (int8)(a == count - 1 ? -1 : 0));
    if (all(in)) {
        *param = a0 / (a0 + a1);
        return (int8)(a);
    }
    int8 slab = lat_slab(cells, axis, count, m, n, x, y, z);
    *param = lat_planar(cells, axis, m, n, slab, x, y, z);
    return slab;
}

// (c, local u) along the column (a, b) shared by all 8 lanes, fast path: the cell of the
// first lane (scalar search from `start`), kept when every lane's u there is in [0, 1]
// (the end cells also beyond their ends). Returns 0 where that fails (the caller then
// searches lane by lane, lat_column).
inline int lat_column_uniform(constant const float *cells, int a, int b, int m, int n,
                              float8 x, float8 y, float8 z, int start, int8 *slab_c,
                              float8 *u)
{
    int c = start;
    for (int i = 0; i < n; ++i) {  // the first lane's cell: u is monotone along the column
        float u0 = lat_quadric_u1(lat_cell(cells, a, b, c, m, n), x.s0, y.s0, z.s0);
        if (u0 < 0.0f && c > 0)
            --c;
        else if (u0 > 1.0f && c < n - 1)
            ++c;
        else
            break;
    }
    float8 uc = lat_quadric_u(lat_cell(cells, a, b, c, m, n), x, y, z);
    int8 in = ((uc >= 0.0f) | (int8)(c == 0 ? -1 : 0)) & ((uc <= 1.0f) | (int8)(c == n - 1 ? -1 : 0));
    if (!all(in))
        return 0;
    *slab_c = (int8)(c);
    *u = uc;
    return 1;
}

// Global parameters (s, t, u) in [0, 1]^3 of a lattice stage at 8 points, times `scale`;
// `rest_u` (the first lane's rest-box u in [0, 1]) is where a column's search starts.
inline void lattice_inverse_v(constant const float *cells, int kind, int l, int m, int n,
                              float8 x, float8 y, float8 z, float3 scale, float rest_u,
                              float8 *s, float8 *t, float8 *u)
{
    float8 ls, lt;
    int8 sa = lat_axis(cells, 0, l, m, n, x, y, z, &ls);
    int8 sb = lat_axis(cells, 1, m, m, n, x, y, z, &lt);
    int8 sc;
    float8 lu;
    if (kind == LATTICE_COLUMN) {
        int start = clamp((int)floor(rest_u * (float)n), 0, n - 1);
        int uniform = all((sa == sa.s0) & (sb == sb.s0))
                      && lat_column_uniform(cells, sa.s0, sb.s0, m, n, x, y, z, start, &sc, &lu);
        if (!uniform)
            lu = lat_column(cells, l, m, n, sa, sb, x, y, z, start, &sc);
    } else {
        sc = lat_axis(cells, 2, n, m, n, x, y, z, &lu);
    }
    *s = (convert_float8(sa) + ls) * (scale.x / (float)l);
    *t = (convert_float8(sb) + lt) * (scale.y / (float)m);
    *u = (convert_float8(sc) + lu) * (scale.z / (float)n);
}

// A rest cell (REST_BLOCK floats) at local parameters on 8 lanes: the rest-box parameters.
inline void rest_point_v(constant const float *r, float8 s, float8 t, float8 u, float8 *qx,
                         float8 *qy, float8 *qz)
{
    float8 hx = (float8)(0.0f), hy = (float8)(0.0f), hz = (float8)(0.0f);
    float8 hw = (float8)(0.0f);
    for (int i = 0; i < 2; ++i) {
        float8 bi = i ? s : 1.0f - s;
        for (int j = 0; j < 2; ++j) {
            float8 bij = bi * (j ? t : 1.0f - t);
            for (int k = 0; k < 2; ++k) {
                float8 b = bij * (k ? u : 1.0f - u);
                constant const float *c = r + 4 * (4 * i + 2 * j + k);
                hx += b * c[0];
                hy += b * c[1];
                hz += b * c[2];
                hw += b * c[3];
            }
        }
    }
    *qx = hx / hw;
    *qy = hy / hw;
    *qz = hz / hw;
}

// Cell index of global parameters g along an axis of `count` cells (NaN: cell 0).
inline int8 rest_cell(float8 g, int count)
{
    return clamp(convert_int8_sat(floor(g * (float)count)), 0, count - 1);
}

// Rational trilinear cells (REST_BLOCK floats each, L * M * N of them from `rest`) at the
// global parameters g = p / scale of the lanes in `todo`: p becomes the cell's point times
// scale, in place, each lane through the cell floor(g * count) (clamped: off the cube the
// outer cells extrapolate; NaN: cell 0). The lanes' cells are taken one distinct cell at a
// time.
inline void lattice_cells_forward_v(constant const float *rest, int l, int m, int n, int8 todo,
                                    float3 scale, float8 *s, float8 *t, float8 *u)
{
    float8 gs = *s / scale.x, gt = *t / scale.y, gu = *u / scale.z;
    int8 ca = rest_cell(gs, l), cb = rest_cell(gt, m), cc = rest_cell(gu, n);
    float8 ls = gs * (float)l - convert_float8(ca), lt = gt * (float)m - convert_float8(cb);
    float8 lu = gu * (float)n - convert_float8(cc);
    int as[8], bs[8], cs[8], todos[8];
    vstore8(ca, 0, as);
    vstore8(cb, 0, bs);
    vstore8(cc, 0, cs);
    while (any(todo)) {  // mostly once: a row's 8 lanes share a cell
        vstore8(todo, 0, todos);
        int lane = 0;
        while (!todos[lane])
            ++lane;
        int a = as[lane], b = bs[lane], c = cs[lane];
        int8 mine = todo & (ca == a) & (cb == b) & (cc == c);
        float8 qx, qy, qz;
        rest_point_v(rest + ((a * m + b) * n + c) * REST_BLOCK, ls, lt, lu, &qx, &qy, &qz);
        *s = select(*s, qx * scale.x, mine);
        *t = select(*t, qy * scale.y, mine);
        *u = select(*u, qz * scale.z, mine);
        todo &= ~mine;
    }
}

// A stage with a rest lattice (header float 6): its lanes not mapped by the identity
// (`ident`) go from the global parameters p = g * scale to phi_rest(g) * scale, in place.
inline void lattice_rest_v(constant const float *cells, constant const float *hdr, int8 ident,
                           float3 scale, float8 *s, float8 *t, float8 *u)
{
    if (hdr[6] == 0.0f)
        return;
    int l = (int)hdr[1], m = (int)hdr[2], n = (int)hdr[3];
    lattice_cells_forward_v(cells + l * m * n * BLOCK_SIZE, l, m, n, ~ident, scale, s, t, u);
}

// det d phi_rest / d g (rest-box over global parameters) at g clamped to the cube.
inline float lattice_rest_det(constant const float *cells, int l, int m, int n, float3 g)
{
    g = clamp(g, 0.0f, 1.0f);
    int a = clamp((int)floor(g.x * (float)l), 0, l - 1);
    int b = clamp((int)floor(g.y * (float)m), 0, m - 1);
    int c = clamp((int)floor(g.z * (float)n), 0, n - 1);
    float3 p = (float3)(g.x * (float)l - (float)a, g.y * (float)m - (float)b,
                        g.z * (float)n - (float)c);
    constant const float *r = cells + l * m * n * BLOCK_SIZE + ((a * m + b) * n + c) * REST_BLOCK;
    float4 h = (float4)(0.0f), ds = (float4)(0.0f), dt = (float4)(0.0f), du = (float4)(0.0f);
    for (int i = 0; i < 2; ++i)
        for (int j = 0; j < 2; ++j)
            for (int k = 0; k < 2; ++k) {
                float bs = i ? p.x : 1.0f - p.x, bt = j ? p.y : 1.0f - p.y;
                float bu = k ? p.z : 1.0f - p.z;
                float es = i ? 1.0f : -1.0f, et = j ? 1.0f : -1.0f, eu = k ? 1.0f : -1.0f;
                float4 cv = vload4(4 * i + 2 * j + k, r);
                h += bs * bt * bu * cv;
                ds += es * bt * bu * cv;
                dt += bs * et * bu * cv;
                du += bs * bt * eu * cv;
            }
    float3 q = h.xyz / h.w;
    float3 js = (ds.xyz - ds.w * q) / h.w, jt = (dt.xyz - dt.w * q) / h.w;
    float3 ju = (du.xyz - du.w * q) / h.w;
    return dot(js, cross(jt, ju)) * (float)(l * m * n);
}

// The global parameters (unscaled) of a lattice stage at one point x of its input.
inline float3 lattice_global(constant const float *cells, constant const float *hdr, float3 x,
                             float3 scale)
{
    float8 s, t, u;
    lattice_inverse_v(cells, (int)hdr[0], (int)hdr[1], (int)hdr[2], (int)hdr[3],
                      (float8)(x.x), (float8)(x.y), (float8)(x.z), (float3)(1.0f),
                      PLANE_AT(hdr + 16, x.x, x.y, x.z) / scale.z, &s, &t, &u);
    return (float3)(s.s0, t.s0, u.s0);
}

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
// The row kernel's lattice stage 0 (lat_row_*, at the end) is built where LATTICE0 (stage
// 0's kind, a lattice: warp.cl's define, absent in the points program) is set, with
// LAT0_L, LAT0_M, LAT0_N (its cells); LAT_HOT (the attribute of its per-chunk helpers,
// always_inline; empty: the compiler decides, for A/B timings).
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

// The per-chunk helpers are inlined (PoCL leaves them calls otherwise, the lanes passed
// through memory); -DLAT_HOT= (empty) leaves that to the compiler, for A/B timings.
#ifndef LAT_HOT
#define LAT_HOT __attribute__((always_inline))
#endif

// any and all of a lane mask (-1 / 0) as plain operations (PoCL's are calls).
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


#if defined(LATTICE0) && LATTICE0
// ---- Stage 0 a lattice, along one line: a row of the row kernel (warp.cl's warp_row) or a
// ray of the marcher (raycast_lattice.cl) ------------------------------------------------
// A line p0 + w e of the output (lat_line; a row: p0 = (0, ln), e = (1, 0, 0), w the
// column x; a ray: p0 its first sample, e one step, w the sample's index from the first)
// meets every plane affinely in w: the plane's line form (value at w = 0, increment per
// unit of w). So is the slab boundary of an axis (the A0 plane of the slab beyond it): a
// point of the line at an integer w (a voxel, a sample) is past it on one side of one
// index, found per line in closed form (the crossing). Below, "row" and "column" name the
// line and its index w. A voxel's slab is the number of boundaries it is past, as in
// lat_slab; a run of chunks between crossings shares each axis's slab and that slab's two
// row forms, and a chunk with a crossing inside takes each lane's slab from the crossings.
// Where a slab's A0 + A1 is constant along the row (its planes parallel to the row, as a
// column lattice's s and t planes), its parameter is A0 times that constant's inverse.
// A column lattice's u cell, along the column (a, b): the cell of the last chunk first,
// then lanes below it walk down and lanes above walk up (u is monotone along a column),
// each cell's six u forms taken along the row; a lane that two cells hold (a face, to
// float32 rounding) takes the lower, as the numpy reference (stages.Stage._column). The
// classification depends on the voxel alone, not on the chunk it falls in, so slabbed,
// tiled and one-pass results stay bitwise identical.
//
// Defines (with LATTICE0, from warpmap.stage_defines): LAT0_L, LAT0_M, LAT0_N, stage 0's
// cells.
#define LAT0_LM (LAT0_L > LAT0_M ? LAT0_L : LAT0_M)
#define LAT0_MAX (LAT0_LM > LAT0_N ? LAT0_LM : LAT0_N)
#define LAT_LANES ((int8)(0, 1, 2, 3, 4, 5, 6, 7))
// A line: the points p0 + w e (see above).
typedef struct {
    float3 p0, e;
} lat_line;

// A lane whose u in its cell is below this also lies in the cell under it when that cell's
// u there is at most 1 (float32 rounding on the face is about 1e-7).
#define LAT_FACE_EPS 1e-5f
// ceil(v) (up = 1) or floor(v) + 1 (up = 0) of a finite v, clamped to [-2^30, 2^30], as
// plain operations (PoCL's ceil and floor are calls).
inline int lat_past(float v, int up)
{
    v = v < -0x1p30f ? -0x1p30f : v > 0x1p30f ? 0x1p30f : v;
    int i = (int)v;  // towards zero
    return up ? i + ((float)i < v) : i - ((float)i > v) + 1;
}

// Line form of plane `plane` of `axis` in block `blk` along the line `ln` (a row's:
// exactly (pl[0] + pl[2] y + pl[3] z, pl[1]), the products with 0 and 1 being exact).
inline float2 lat_form(constant const float *blk, int axis, int plane, const lat_line *ln)
{
    constant const float *pl = blk + 4 * (PLANES_PER_AXIS * axis + plane);
    return (float2)(PLANE_AT(pl, ln->p0.x, ln->p0.y, ln->p0.z),
                    pl[1] * ln->e.x + pl[2] * ln->e.y + pl[3] * ln->e.z);
}

LAT_HOT inline float8 lat_form_at(float2 f, float8 x)
{
    return f.x + f.y * x;
}

// One planar axis along a row: the crossings of its count - 1 inner boundaries (column i
// of the launch is past boundary k iff (i >= cross[k]) == after[k]), and the slab found
// at the last lookup, which holds up to column next - 1, with that slab's A0 and A1 forms
// and, where A0 + A1 is constant along the row (`flat`), its inverse.
typedef struct {
    int cross[LAT0_MAX], after[LAT0_MAX];
    int slab, next, flat;
    float2 a0, a1;
    float inv;
} lat_row_axis;

// A slab's planar parameter A0 / (A0 + A1) at the lanes x from its row forms: A0 times the
// inverse of A0 + A1 where that is constant along the row (a slab between planes parallel
// to the row, e.g. a column lattice's s and t: one division per slab and row), else the
// division. Every chunk computes it so, whichever path it takes.
LAT_HOT inline float8 lat_local(float2 a0f, float2 a1f, float8 x)
{
    float8 a0 = lat_form_at(a0f, x);
    if (a0f.y + a1f.y == 0.0f)
        return a0 * (1.0f / (a0f.x + a1f.x));
    return a0 / (a0 + lat_form_at(a1f, x));
}

// The block of slab `a` along `axis` (the other two cells 0: its planes of that axis).
inline constant const float *lat_slab_block(constant const float *cells, int axis, int a)
{
    return lat_cell(cells, axis == 0 ? a : 0, axis == 1 ? a : 0, axis == 2 ? a : 0, LAT0_M,
                    LAT0_N);
}

// The crossings of one axis (`count` slabs) along the row (ln) of a launch whose
// columns 0 .. nx - 1 are x = x_first .. x_first + nx - 1. A boundary c + d x >= 0 is
// passed at x >= ceil(-c / d) (d > 0) or x <= floor(-c / d) (d < 0); crossings are clamped
// to [-1, nx + 1] (a boundary the row does not cross).
inline void lat_row_axis_init(lat_row_axis *r, constant const float *cells, int axis,
                              int count, const lat_line *ln, int x_first, int nx)
{
    for (int k = 1; k < count; ++k) {
        float2 f = lat_form(lat_slab_block(cells, axis, k), axis, PLANE_A0, ln);
        if (f.y != 0.0f) {
            int c = lat_past(-f.x / f.y, f.y > 0.0f) - x_first;
            r->after[k] = f.y > 0.0f;
            r->cross[k] = c < -1 ? -1 : c > nx + 1 ? nx + 1 : c;
        } else {  // parallel to the row: past everywhere or nowhere
            r->after[k] = 1;
            r->cross[k] = f.x >= 0.0f ? -1 : nx + 1;
        }
    }
    r->slab = -1;
    r->next = -1;
}

// The slab of column i and the first column past i where it may change; the slab's forms.
inline void lat_row_axis_at(lat_row_axis *r, constant const float *cells, int axis,
                            int count, const lat_line *ln, int i)
{
    int slab = 0, next = INT_MAX;
    for (int k = 1; k < count; ++k) {
        int cr = r->cross[k];
        slab += (i >= cr) == r->after[k];
        if (cr > i)
            next = min(next, cr);
    }
    r->next = next;
    if (slab != r->slab) {
        constant const float *blk = lat_slab_block(cells, axis, slab);
        r->slab = slab;
        r->a0 = lat_form(blk, axis, PLANE_A0, ln);
        r->a1 = lat_form(blk, axis, PLANE_A1, ln);
        r->flat = r->a0.y + r->a1.y == 0.0f;
        r->inv = 1.0f / (r->a0.x + r->a1.x);
    }
}

// Slab and planar parameter of one axis at the chunk of lanes x (columns x0 .. last of
// the launch): the run's slab, or where a boundary is crossed inside the chunk, each lane's.
LAT_HOT inline int8 lat_row_axis_chunk(lat_row_axis *r, constant const float *cells, int axis,
                               int count, const lat_line *ln, int x0, int last, float8 x,
                               float8 *param)
{
    if (last >= r->next)
        lat_row_axis_at(r, cells, axis, count, ln, x0);
    if (last < r->next) {
        float8 a0 = lat_form_at(r->a0, x);
        *param = r->flat ? a0 * r->inv : a0 / (a0 + lat_form_at(r->a1, x));
        return (int8)(r->slab);
    }
    int8 col = (int8)(x0) + LAT_LANES;
    int8 slab = (int8)(0);
    for (int k = 1; k < count; ++k) {
        int8 ge = col >= (int8)(r->cross[k]);
        slab -= r->after[k] ? ge : ~ge;  // true is -1
    }
    int lo = lat_min8(slab), hi = lat_max8(slab);
    float8 out = (float8)(0.0f);
    for (int a = lo; a <= hi; ++a) {
        constant const float *blk = lat_slab_block(cells, axis, a);
        float2 a0f = lat_form(blk, axis, PLANE_A0, ln);
        float2 a1f = lat_form(blk, axis, PLANE_A1, ln);
        out = select(out, lat_local(a0f, a1f, x), slab == a);
    }
    *param = out;
    return slab;
}

// A column lattice's u along the row: the six u forms of one cell (`cell`, flat; -1 none)
// and the cell along the column to start from (the last chunk's).
typedef struct {
    int cell, c;
    float2 p, q, a0, b0, a1, b1;
} lat_row_u;

// Quadric u at the lanes x of the row of the cell whose forms `w` holds.
LAT_HOT inline float8 lat_row_u_kept(const lat_row_u *w, float8 x)
{
    float8 p = lat_form_at(w->p, x), q = lat_form_at(w->q, x);
    float8 nn = p * lat_form_at(w->a0, x) + q * lat_form_at(w->b0, x);
    float8 mm = p * lat_form_at(w->a1, x) + q * lat_form_at(w->b1, x);
    return nn / (nn + mm);
}

// Quadric u of cell (a, b, c) at the lanes x of the row, its forms kept in `w`.
inline float8 lat_row_u_at(lat_row_u *w, constant const float *cells, int a, int b, int c,
                           const lat_line *ln, float8 x)
{
    int cell = (a * LAT0_M + b) * LAT0_N + c;
    if (cell != w->cell) {
        constant const float *blk = cells + cell * BLOCK_SIZE;
        w->cell = cell;
        w->p = lat_form(blk, 2, PLANE_P, ln);
        w->q = lat_form(blk, 2, PLANE_Q, ln);
        w->a0 = lat_form(blk, 2, PLANE_A0, ln);
        w->b0 = lat_form(blk, 2, PLANE_B0, ln);
        w->a1 = lat_form(blk, 2, PLANE_A1, ln);
        w->b1 = lat_form(blk, 2, PLANE_B1, ln);
    }
    return lat_row_u_kept(w, x);
}

// (c, local u) of the lanes `mine` along column (a, b) (the other lanes: anything). From
// the kept cell, lanes below it walk down to the first cell where u >= 0, lanes above walk
// up to the first where u <= 1 (the end cells extrapolate); a lane in a cell near its
// bottom (u < LAT_FACE_EPS) that the cell under it holds too takes that one.
inline float8 lat_row_column(lat_row_u *w, constant const float *cells, int a, int b,
                             const lat_line *ln, float8 x, int8 mine, int8 *c_out)
{
    int c = w->c;
    float8 u = lat_row_u_at(w, cells, a, b, c, ln, x);
    int8 cc = (int8)(c);
    int8 down = mine & (u < 0.0f) & (int8)(c > 0 ? -1 : 0);
    int8 up = mine & (u > 1.0f) & (int8)(c < LAT0_N - 1 ? -1 : 0);
    for (int k = c - 1; k >= 0 && lat_any8(down); --k) {
        float8 uk = lat_row_u_at(w, cells, a, b, k, ln, x);
        int8 take = down & ((uk >= 0.0f) | (int8)(k == 0 ? -1 : 0));
        u = select(u, uk, take);
        cc = select(cc, (int8)(k), take);
        down &= ~take;
    }
    for (int k = c + 1; k < LAT0_N && lat_any8(up); ++k) {
        float8 uk = lat_row_u_at(w, cells, a, b, k, ln, x);
        int8 take = up & ((uk <= 1.0f) | (int8)(k == LAT0_N - 1 ? -1 : 0));
        u = select(u, uk, take);
        cc = select(cc, (int8)(k), take);
        up &= ~take;
    }
    int8 low = mine & (cc > 0) & (u < LAT_FACE_EPS) & (u >= 0.0f);
    while (lat_any8(low)) {  // rare: lanes on a face, by cell
        int cs[8], lows[8];
        vstore8(cc, 0, cs);
        vstore8(low, 0, lows);
        int lane = 0;
        while (!lows[lane])
            ++lane;
        int k = cs[lane] - 1;
        int8 sel = low & (cc == k + 1);
        float8 uk = lat_row_u_at(w, cells, a, b, k, ln, x);
        int8 take = sel & (uk >= 0.0f) & (uk <= 1.0f);
        u = select(u, uk, take);
        cc = select(cc, (int8)(k), take);
        low &= ~sel;
    }
    int8 moved = mine & (cc != (int8)(c));
    if (lat_any8(moved)) {  // start the next chunk from the cell of the last lane
        int cs[8], mines[8];
        vstore8(cc, 0, cs);
        vstore8(mine, 0, mines);
        int lane = 7;
        while (lane > 0 && !mines[lane])
            --lane;
        w->c = cs[lane];
    }
    *c_out = cc;
    return u;
}

// Stage 0's lattice along one row: its axes (s, t and, for a plane lattice, u) and u forms.
typedef struct {
    lat_row_axis ax[3];
    lat_row_u u;
} lat_row;

// The row (ln) of a launch of nx columns from x_first; `rest_u` (the row's first
// voxel's rest-box u in [0, 1]) picks the first column cell to try.
inline void lat_row_init(lat_row *r, constant const float *cells, int kind, const lat_line *ln,
                         int x_first, int nx, float rest_u)
{
    lat_row_axis_init(&r->ax[0], cells, 0, LAT0_L, ln, x_first, nx);
    lat_row_axis_init(&r->ax[1], cells, 1, LAT0_M, ln, x_first, nx);
    if (kind != LATTICE_COLUMN)
        lat_row_axis_init(&r->ax[2], cells, 2, LAT0_N, ln, x_first, nx);
    r->u.cell = -1;
    int c = lat_past(rest_u * (float)LAT0_N, 0) - 1;  // floor
    r->u.c = c < 0 ? 0 : c > LAT0_N - 1 ? LAT0_N - 1 : c;
}

// Global parameters (s, t, u) in [0, 1]^3 of stage 0 at the chunk of lanes x (columns
// x0 .. x0 + count - 1 of the launch) of the row, times `scale` (lattice_inverse_v's).
LAT_HOT inline void lat_row_inverse(lat_row *r, constant const float *cells, int kind, const lat_line *ln,
                            int x0, int count, float8 x, float3 scale, float8 *s,
                            float8 *t, float8 *u)
{
    int last = x0 + count - 1;
    float8 ls, lt, lu;
    int8 sa = lat_row_axis_chunk(&r->ax[0], cells, 0, LAT0_L, ln, x0, last, x, &ls);
    int8 sb = lat_row_axis_chunk(&r->ax[1], cells, 1, LAT0_M, ln, x0, last, x, &lt);
    int8 sc;
    if (kind == LATTICE_COLUMN) {
        int8 lanes = LAT_LANES < count;
        if (lat_all8((sa == sa.s0) & (sb == sb.s0) | ~lanes)) {
            // Most chunks: every lane in the kept cell and none near its bottom face
            // (where lat_row_column keeps them too).
            int c = r->u.c, done = 0;
            if (r->u.cell == (sa.s0 * LAT0_M + sb.s0) * LAT0_N + c) {
                lu = lat_row_u_kept(&r->u, x);
                float lo = c > 0 ? LAT_FACE_EPS : -INFINITY;
                float hi = c < LAT0_N - 1 ? 1.0f : INFINITY;
                sc = (int8)(c);
                done = lat_all8((lu >= lo) & (lu <= hi) | ~lanes);
            }
            if (!done)
                lu = lat_row_column(&r->u, cells, sa.s0, sb.s0, ln, x, lanes, &sc);
        } else {  // a chunk across columns: one column at a time
            lu = (float8)(0.0f);
            sc = (int8)(0);
            int8 todo = lanes;
            while (lat_any8(todo)) {
                int as[8], bs[8], todos[8];
                vstore8(sa, 0, as);
                vstore8(sb, 0, bs);
                vstore8(todo, 0, todos);
                int lane = 0;
                while (!todos[lane])
                    ++lane;
                int8 mine = todo & (sa == as[lane]) & (sb == bs[lane]);
                int8 ck;
                float8 uk = lat_row_column(&r->u, cells, as[lane], bs[lane], ln, x, mine, &ck);
                lu = select(lu, uk, mine);
                sc = select(sc, ck, mine);
                todo &= ~mine;
            }
        }
    } else {
        sc = lat_row_axis_chunk(&r->ax[2], cells, 2, LAT0_N, ln, x0, last, x, &lu);
    }
    *s = (convert_float8(sa) + ls) * (scale.x / (float)LAT0_L);
    *t = (convert_float8(sb) + lt) * (scale.y / (float)LAT0_M);
    *u = (convert_float8(sc) + lu) * (scale.z / (float)LAT0_N);
}
#endif

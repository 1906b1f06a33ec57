// Lattice stage 0 along one line (lat_row_*): the row kernel's and the ray marcher's line
// forms. Concatenated after lattice.cl (lat_cell, lat_min8, lat_any8, LAT_HOT, the stage
// kinds) and before warp.cl; built where LATTICE0 is set (warp.cl's define: stage 0's kind,
// a lattice). LAT_U_QUADRATIC (set by the marcher's build, raycast.py kernel_defines): a
// column cell's u along the line from two quadratics (below).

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
// LAT_U_QUADRATIC (the marcher's build sets it): a cell's quadric u along the line as the
// ratio of two quadratics in w - w_c, w_c the first lane of the chunk that took the cell
// (its six forms' products there: values of the cell's size, not the line start's, whose
// cancellation would cost float32 digits), two Horner steps each per chunk; 0 (the row
// kernel, bitwise as before): the six forms and their products per chunk.
#ifndef LAT_U_QUADRATIC
#define LAT_U_QUADRATIC 0
#endif
// ceil(v) (up = 1) or floor(v) + 1 (up = 0) of a finite v, clamped to [-2^30, 2^30], as
// plain operations (PoCL's ceil and floor are calls).
inline int lat_past(float v, int up)
{
    v = v < -0x1p30f ? -0x1p30f : v > 0x1p30f ? 0x1p30f : v;
    int i = (int)v;  // towards zero
    return up ? i + ((float)i < v) : floor_int(v) + 1;
}

// Line form of plane `plane` of `axis` in block `blk` along the line `ln` (a row's:
// exactly (pl[0] + pl[2] y + pl[3] z, pl[1]), the products with 0 and 1 being exact).
inline float2 lat_form(constant const float *blk, int axis, int plane, const lat_line *ln)
{
    return plane_along(blk + 4 * (PLANES_PER_AXIS * axis + plane), ln->p0, ln->e);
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
#if LAT_U_QUADRATIC
    float3 nq, dq;  // u's numerator and denominator: quadratics in w - wc
    float wc;
#endif
} lat_row_u;

// Quadric u at the lanes x of the row of the cell whose forms `w` holds.
LAT_HOT inline float8 lat_row_u_kept(const lat_row_u *w, float8 x)
{
#if LAT_U_QUADRATIC
    float8 dx = x - w->wc;
    return (w->nq.x + dx * (w->nq.y + dx * w->nq.z))
           / (w->dq.x + dx * (w->dq.y + dx * w->dq.z));
#else
    float8 p = lat_form_at(w->p, x), q = lat_form_at(w->q, x);
    float8 nn = p * lat_form_at(w->a0, x) + q * lat_form_at(w->b0, x);
    float8 mm = p * lat_form_at(w->a1, x) + q * lat_form_at(w->b1, x);
    return nn / (nn + mm);
#endif
}

#if LAT_U_QUADRATIC
// A line form from w = wc: (value at wc, slope).
inline float2 lat_rebase(float2 f, float wc)
{
    return (float2)(f.x + f.y * wc, f.y);
}

// p a + q b along the line from wc (forms from w = 0): (value, slope, curvature) in w - wc.
inline float3 lat_quadratic(float2 p, float2 q, float2 a, float2 b, float wc)
{
    p = lat_rebase(p, wc);
    q = lat_rebase(q, wc);
    a = lat_rebase(a, wc);
    b = lat_rebase(b, wc);
    return (float3)(p.x * a.x + q.x * b.x, p.x * a.y + p.y * a.x + q.x * b.y + q.y * b.x,
                    p.y * a.y + q.y * b.y);
}
#endif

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
#if LAT_U_QUADRATIC
        w->wc = x.s0;
        w->nq = lat_quadratic(w->p, w->q, w->a0, w->b0, x.s0);
        w->dq = w->nq + lat_quadratic(w->p, w->q, w->a1, w->b1, x.s0);
#endif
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

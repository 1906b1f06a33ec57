// Point kernels: phi and phi^-1 on (n, 3) float arrays (meshes, landmarks), of one map or
// of a lattice of cells. Concatenated after closed_form.cl and lattice.cl. Points are in a
// frame chosen by the host (the net's or lattice's normalised frame) so float32 keeps its
// relative precision.
//
// Defines: those of closed_form.cl (QUADRIC_AXIS; inverse_points) and lattice.cl.

kernel void inverse_points(global const float *xyz, global float *stu,
                           constant const float *blk, int n)
{
    int i = get_global_id(0);
    if (i >= n)
        return;
    vstore3(inverse_map(blk, vload3(i, xyz)), i, stu);
}

// fwd: 32 floats, for each [i, j, k] in C order (w p_x, w p_y, w p_z, w).
kernel void forward_points(global const float *stu, global float *xyz,
                           constant const float *fwd, int n)
{
    int i = get_global_id(0);
    if (i >= n)
        return;
    float3 p = vload3(i, stu);
    float b[2][3] = {{1.0f - p.x, 1.0f - p.y, 1.0f - p.z}, {p.x, p.y, p.z}};
    float4 acc = (float4)(0.0f);
    for (int a = 0; a < 2; ++a)
        for (int bb = 0; bb < 2; ++bb)
            for (int c = 0; c < 2; ++c)
                acc += b[a][0] * b[bb][1] * b[c][2] * vload4(4 * a + 2 * bb + c, fwd);
    vstore3(acc.xyz / acc.w, i, xyz);
}

// 8 of the (n, 3) points from i0 (the last repeated past n) as lanes.
inline void load_points8(global const float *p, int i0, int n, float8 *x, float8 *y, float8 *z)
{
    float xs[8], ys[8], zs[8];
    for (int k = 0; k < 8; ++k) {
        int i = min(i0 + k, n - 1);
        xs[k] = p[3 * i];
        ys[k] = p[3 * i + 1];
        zs[k] = p[3 * i + 2];
    }
    *x = vload8(0, xs);
    *y = vload8(0, ys);
    *z = vload8(0, zs);
}

inline void store_points8(global float *p, int i0, int n, float8 x, float8 y, float8 z)
{
    float xs[8], ys[8], zs[8];
    vstore8(x, 0, xs);
    vstore8(y, 0, ys);
    vstore8(z, 0, zs);
    for (int k = 0; k < 8 && i0 + k < n; ++k)
        vstore3((float3)(xs[k], ys[k], zs[k]), i0 + k, p);
}

// A lattice's global parameters (s, t, u) in [0, 1]^3 of 8 points per work-item
// (lattice.cl's lattice_inverse_v; `cells`: its L * M * N blocks in the points' frame).
kernel void lattice_inverse_points(global const float *xyz, global float *stu,
                                   constant const float *cells, int kind, int l, int m, int n,
                                   int count)
{
    int i0 = 8 * get_global_id(0);
    if (i0 >= count)
        return;
    float8 x, y, z, s, t, u;
    load_points8(xyz, i0, count, &x, &y, &z);
    lattice_inverse_v(cells, kind, l, m, n, x, y, z, (float3)(1.0f), 0.5f, &s, &t, &u);
    store_points8(stu, i0, count, s, t, u);
}

// A lattice's phi of global parameters, 8 per work-item (`fwd`: its L * M * N cells as
// REST_BLOCK homogeneous control points in the points' frame).
kernel void lattice_forward_points(global const float *stu, global float *xyz,
                                   constant const float *fwd, int l, int m, int n, int count)
{
    int i0 = 8 * get_global_id(0);
    if (i0 >= count)
        return;
    float8 s, t, u;
    load_points8(stu, i0, count, &s, &t, &u);
    lattice_cells_forward_v(fwd, l, m, n, (int8)(-1), (float3)(1.0f), &s, &t, &u);
    store_points8(xyz, i0, count, s, t, u);
}

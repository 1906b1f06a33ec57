// Point kernels: phi and phi^-1 on (n, 3) float arrays (meshes, landmarks).
// Concatenated after closed_form.cl. Points are in a frame chosen by the host (the net's
// normalised frame) so float32 keeps its relative precision.
//
// Defines: those of closed_form.cl (QUADRIC_AXIS; inverse_points).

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

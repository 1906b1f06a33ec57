// Gather-throughput probe for benchmarks (birffd_cl.bench.limits): what the trilinear
// gathers alone cost at a given input locality, without the closed-form inverse.
//
// One work-item per output row (y, z) of an n^3 float32 volume (n = 1 << n_log2), 8 voxels
// per step: the input position of voxel (x, y, z) is origin + x dx + y dy + z dz (m.s012,
// m.s456, m.s89a; origin m.scde), wrapped into the volume, and the output is the trilinear
// interpolation there (8 gathers). dx = (1, 0, 0), dy = (0, 1, 0), dz = (0, 0, 1) is the
// identity; a rotation crosses input rows and planes every voxel or two, as a bend does.
// With scatter != 0 each voxel's position is a hash of its index instead: every gather
// misses the cache (the latency-bound limit). brick_log2 > 0 reads the input stored in
// bricks of edge 1 << brick_log2 (offset_part): what a bricked copy of the input would
// give the gathers. Defines: none (__AVX2__, set by the compiler on x86 targets with AVX2,
// selects the warp's gather).

#define LERP(a, b, w) ((1.0f - (w)) * (a) + (w) * (b))
// The warp's gather (interpolation.cl, gather_v): AVX2's where the compiler targets it.
#ifdef __AVX2__
#define GATHER8(p, i) __builtin_ia32_gatherd_ps256((float8)(0.0f), (p), (i), (float8)(-1.0f), 4)
#else
#define GATHER8(p, i) ((float8)((p)[(i).s0], (p)[(i).s1], (p)[(i).s2], (p)[(i).s3], \
    (p)[(i).s4], (p)[(i).s5], (p)[(i).s6], (p)[(i).s7]))
#endif

// The part of a wrapped index along one axis (i & mask) in the element offset: with
// bricks of edge 1 << b the volume is stored brick after brick (x fastest, then y, z) and
// each brick C-order inside; b = 0 is plain C order. axis 0 = x, 1 = y, 2 = z.
inline int8 offset_part(int8 i, int mask, int n_log2, int b, int axis)
{
    i &= mask;
    int8 brick = i >> b, inner = i & ((1 << b) - 1);
    return (brick << (3 * b + axis * (n_log2 - b))) | (inner << (axis * b));
}

kernel void gather_probe(global const float *src, global float *dst, int n_log2, float16 m,
                         int scatter, int brick_log2)
{
    int y = get_global_id(0), z = get_global_id(1), n = 1 << n_log2, mask = n - 1;
    if (y >= n || z >= n)
        return;
    float3 o = m.scde + (float)y * m.s456 + (float)z * m.s89a;
    size_t row = ((size_t)z * n + y) * n;
    for (int x0 = 0; x0 < n; x0 += 8) {
        float8 xs = (float8)(0.0f, 1.0f, 2.0f, 3.0f, 4.0f, 5.0f, 6.0f, 7.0f) + (float)x0;
        float8 px = o.x + xs * m.s0, py = o.y + xs * m.s1, pz = o.z + xs * m.s2;
        if (scatter) {
            uint8 h = (convert_uint8(xs) + (uint)row) * 2654435761u;
            px = convert_float8(h & (uint)mask) + 0.5f;
            py = convert_float8((h >> n_log2) & (uint)mask) + 0.5f;
            pz = convert_float8((h >> (2 * n_log2)) & (uint)mask) + 0.5f;
        }
        int8 ix = convert_int8(px), iy = convert_int8(py), iz = convert_int8(pz);
        float8 wx = px - convert_float8(ix), wy = py - convert_float8(iy);
        float8 wz = pz - convert_float8(iz);
        int b = brick_log2;
        int8 x0i = offset_part(ix, mask, n_log2, b, 0), x1i = offset_part(ix + 1, mask, n_log2, b, 0);
        int8 y0i = offset_part(iy, mask, n_log2, b, 1), y1i = offset_part(iy + 1, mask, n_log2, b, 1);
        int8 z0i = offset_part(iz, mask, n_log2, b, 2), z1i = offset_part(iz + 1, mask, n_log2, b, 2);
        float8 c00 = LERP(GATHER8(src, z0i + y0i + x0i), GATHER8(src, z0i + y0i + x1i), wx);
        float8 c10 = LERP(GATHER8(src, z0i + y1i + x0i), GATHER8(src, z0i + y1i + x1i), wx);
        float8 c01 = LERP(GATHER8(src, z1i + y0i + x0i), GATHER8(src, z1i + y0i + x1i), wx);
        float8 c11 = LERP(GATHER8(src, z1i + y1i + x0i), GATHER8(src, z1i + y1i + x1i), wx);
        float8 v = LERP(LERP(c00, c10, wy), LERP(c01, c11, wy), wz);
        global float *d = dst + row + x0;
        d[0] = v.s0; d[1] = v.s1; d[2] = v.s2; d[3] = v.s3;
        d[4] = v.s4; d[5] = v.s5; d[6] = v.s6; d[7] = v.s7;
    }
}

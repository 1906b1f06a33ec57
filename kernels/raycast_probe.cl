// The marcher's map along given rays, for tests (tests/test_raycast_lattice.py): what
// raycast.cl's loop hands its samples, chunk by chunk, with the ray's state (ray_hint:
// a lattice stage 0's line forms along the ray, raycast_lattice.cl). Concatenated after the
// raycast program's files, with its defines (program "raycast_probe", engine/opencl.py).
//
// Ray r starts at rays[2 r].xyz, direction rays[2 r + 1].xyz, step rays[2 r].w, jitter u
// rays[2 r + 1].w; its samples t_k = (k + u) step run over ks[r], at most `width` (a
// multiple of 8) of them. Chunk j of 8 samples (k0 = ks.x + 8 j) is skipped where bit
// j % 32 of `skip` is set, as empty-space skipping jumps over it. Plane a of `out` (a = 0,
// 1, 2: the input index f's x, y, z; 3: 1 where the sample samples the input, else 0) holds
// sample k of ray r at a * n_rays * width + r * width + k - ks.x (NaN where skipped; past
// ks.y: what the lanes there map).
kernel void ray_probe(constant const float *blk, int4 src_full, float4 n_in,
                      global const float4 *rays, global const int2 *ks, uint skip, int width,
                      global float *out)
{
    int r = get_global_id(0);
    size_t plane = get_global_size(0) * (size_t)width;
    render_volume v;
    v.blk = blk;
    v.w = (warp_params){n_in.xyz, box_size(src_full), 0.0f, 1.0f};
    float4 oa = rays[2 * r], da = rays[2 * r + 1];
    float3 o = oa.xyz, d = da.xyz;
    float step = oa.w, u = da.w;
    int2 k = ks[r];
    ray_hint hint;
    ray_hint_init(&hint, blk, n_in.xyz, o, d, step, u, k);
    global float *row = out + (size_t)r * width;
    for (int k0 = k.x, j = 0; k0 <= k.y && k0 - k.x < width; k0 += VW, ++j) {
        size_t at = k0 - k.x;
        if ((skip >> (j % 32)) & 1u) {
            for (int a = 0; a < 4; ++a)
                vstore8((floatV)(NAN), 0, row + a * plane + at);
            continue;
        }
        int count = min(VW, k.y - k0 + 1);
        ray_hint_chunk(&hint, k0, count);
        floatV tv = ((float)k0 + u + LANE_INDEX) * step;
        floatV fx, fy, fz;
        int8 ok = to_input_hint_v(&v, o.x + tv * d.x, o.y + tv * d.y, o.z + tv * d.z,
                                  convert_int8(LANE_INDEX) < count, &fx, &fy, &fz, &hint);
        vstore8(fx, 0, row + at);
        vstore8(fy, 0, row + plane + at);
        vstore8(fz, 0, row + 2 * plane + at);
        vstore8(select((floatV)(0.0f), (floatV)(1.0f), ok), 0, row + 3 * plane + at);
    }
}

// The marcher's map along given rays, for tests (tests/test_raycast_lattice.py): what
// raycast.cl's loop hands its samples, chunk by chunk, with the ray's state (ray_hint:
// a lattice stage 0's line forms along the ray, raycast_lattice.cl). Concatenated after the
// raycast program's files, with its defines (program "raycast_probe", engine/opencl.py).
//
// Ray r starts at rays[2 r].xyz, direction rays[2 r + 1].xyz, step rays[2 r].w, jitter u
// rays[2 r + 1].w; its samples t_k = (k + u) step run over ks[r]. Chunk j of 8 samples
// (k0 = ks.x + 8 j) is skipped where bit j % 32 of `skip` is set, as empty-space skipping
// jumps over it. out[r * width + k - ks.x] is (input index f, 1) where sample k samples the
// input, (f, 0) where it does not, NaN where skipped.
kernel void ray_probe(constant const float *blk, int4 src_full, float4 n_in,
                      global const float4 *rays, global const int2 *ks, uint skip, int width,
                      global float4 *out)
{
    int r = get_global_id(0);
    render_volume v;
    v.blk = blk;
    v.w = (warp_params){n_in.xyz, box_size(src_full), 0.0f, 1.0f};
    float4 oa = rays[2 * r], da = rays[2 * r + 1];
    float3 o = oa.xyz, d = da.xyz;
    float step = oa.w, u = da.w;
    int2 k = ks[r];
    ray_hint hint;
    ray_hint_init(&hint, blk, n_in.xyz, o, d, step, u, k);
    global float4 *row = out + (size_t)r * width;
    for (int k0 = k.x, j = 0; k0 <= k.y; k0 += VW, ++j) {
        int count = min(VW, k.y - k0 + 1);
        if ((skip >> (j % 32)) & 1u) {
            for (int l = 0; l < count; ++l)
                row[k0 - k.x + l] = (float4)(NAN);
            continue;
        }
        ray_hint_chunk(&hint, k0, count);
        floatV tv = ((float)k0 + u + LANE_INDEX) * step;
        floatV fx, fy, fz;
        int8 ok = to_input_hint_v(&v, o.x + tv * d.x, o.y + tv * d.y, o.z + tv * d.z,
                                  convert_int8(LANE_INDEX) < count, &fx, &fy, &fz, &hint);
        float xs[VW], ys[VW], zs[VW];
        int oks[VW];
        vstore8(fx, 0, xs);
        vstore8(fy, 0, ys);
        vstore8(fz, 0, zs);
        vstore8(ok, 0, oks);
        for (int l = 0; l < count; ++l)
            row[k0 - k.x + l] = (float4)(xs[l], ys[l], zs[l], oks[l] ? 1.0f : 0.0f);
    }
}

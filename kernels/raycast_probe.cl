// The marcher's map along given rays, for tests (tests/test_raycast_lattice.py): what
// raycast.cl's loop hands its samples, chunk by chunk, with the ray's state (ray_hint:
// a lattice stage 0's line forms along the ray, raycast_lattice.cl). Concatenated after the
// raycast program's files, with its defines (program "raycast_probe", engine/opencl.py).
//
// Ray r starts at rays[2 r].xyz, direction rays[2 r + 1].xyz, step rays[2 r].w, jitter u
// rays[2 r + 1].w; its samples t_k = (k + u) step run over ks[r], at most `width` of them.
// Chunk j (the j-th step of the loop, from k0 = ks.x) is jumped over where bit j % 32 of
// `skip` is set, as empty-space skipping jumps to a block's exit: the next chunk starts
// `jump` samples later (any jump >= 1, so chunks start off the multiples of 8 after ks.x
// as the marcher's do), else it maps 8 samples and the next starts 8 later. Plane a of
// `out` (a = 0, 1, 2: the input index f's x, y, z; 3: 1 where the sample samples the input,
// else 0) holds sample k of ray r at a * n_rays * width + r * width + k - ks.x (NaN where
// jumped over; past ks.y: what the lanes there map; nothing past `width`).

// The first n (<= 8) lanes of v at p.
inline void store_lanes(global float *p, floatV v, int n)
{
    if (n >= VW) {
        vstore8(v, 0, p);
        return;
    }
    float lanes[VW];
    vstore8(v, 0, lanes);
    for (int l = 0; l < n; ++l)
        p[l] = lanes[l];
}

kernel void ray_probe(constant const float *blk, int4 src_full, float4 n_in,
                      global const float4 *rays, global const int2 *ks, uint skip, int jump,
                      int width, global float *out)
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
    for (int k0 = k.x, j = 0; k0 <= k.y && k0 - k.x < width; ++j) {
        size_t at = k0 - k.x;
        int room = width - (int)at;
        if ((skip >> (j % 32)) & 1u) {
            for (int a = 0; a < 4; ++a)
                for (int l = 0; l < min(jump, room); ++l)
                    row[a * plane + at + l] = NAN;
            k0 += jump;
            continue;
        }
        int count = min(VW, k.y - k0 + 1);
        ray_hint_chunk(&hint, k0, count);
        floatV tv = ((float)k0 + u + LANE_INDEX) * step;
        floatV fx, fy, fz;
        int8 ok = to_input_hint_v(&v, o.x + tv * d.x, o.y + tv * d.y, o.z + tv * d.z,
                                  convert_int8(LANE_INDEX) < count, &fx, &fy, &fz, &hint);
        store_lanes(row + at, fx, room);
        store_lanes(row + plane + at, fy, room);
        store_lanes(row + 2 * plane + at, fz, room);
        store_lanes(row + 3 * plane + at, select((floatV)(0.0f), (floatV)(1.0f), ok), room);
        k0 += VW;
    }
}

// The ray marcher's empty-space tables, built on the device: value ranges of the input's
// blocks (raycast.occupancy) and input indices of the frame blocks' corners
// (raycast.frame_occupancy). Concatenated after raycast.cl (render_volume, to_input); the
// same build and defines (types.cl's SRC_HALF: half input, loaded 8 at a time).

#if SRC_HALF
#define LOAD8(p, i) vload_half8(0, (p) + (i))
#else
#define LOAD8(p, i) convert_float8(vload8(0, (p) + (i)))
#endif

// Value range (min, max) of each empty-space block of the sampled array (edge
// 2^SKIP_BLOCK_SHIFT voxels, ragged at the far ends), one block per work-item; NaN for both
// where the block holds a NaN (numpy's minimum/maximum.reduceat in raycast.occupancy).
kernel void block_ranges(global const SRC_T *src, int4 shape, int4 blocks, global float2 *out)
{
    int bx = get_global_id(0), by = get_global_id(1), bz = get_global_id(2);
    if (bx >= blocks.x || by >= blocks.y || bz >= blocks.z)
        return;
    const int e = 1 << SKIP_BLOCK_SHIFT;
    int x0 = bx * e, y0 = by * e, z0 = bz * e;
    int x1 = min(x0 + e, shape.x), y1 = min(y0 + e, shape.y), z1 = min(z0 + e, shape.z);
    float lo = INFINITY, hi = -INFINITY;
    int nan = 0;
    if (x1 - x0 == 8) {  // rows of 8: one vector load each
        floatV lo8 = (floatV)(INFINITY), hi8 = (floatV)(-INFINITY);
        int8 nan8 = (int8)(0);
        for (int z = z0; z < z1; ++z)
            for (int y = y0; y < y1; ++y) {
                floatV v = LOAD8(src, ((size_t)z * shape.y + y) * shape.x + x0);
                nan8 |= isnan(v);
                lo8 = fmin(lo8, v);
                hi8 = fmax(hi8, v);
            }
        nan = any(nan8);
        lo = fmin(fmin(fmin(lo8.s0, lo8.s1), fmin(lo8.s2, lo8.s3)),
                  fmin(fmin(lo8.s4, lo8.s5), fmin(lo8.s6, lo8.s7)));
        hi = fmax(fmax(fmax(hi8.s0, hi8.s1), fmax(hi8.s2, hi8.s3)),
                  fmax(fmax(hi8.s4, hi8.s5), fmax(hi8.s6, hi8.s7)));
    } else {
        for (int z = z0; z < z1; ++z)
            for (int y = y0; y < y1; ++y) {
                size_t row = ((size_t)z * shape.y + y) * shape.x;
                for (int x = x0; x < x1; ++x) {
                    float v = LOAD(src, row + x);
                    nan |= isnan(v);
                    lo = fmin(lo, v);
                    hi = fmax(hi, v);
                }
            }
    }
    out[((size_t)bz * blocks.y + by) * blocks.x + bx] = nan ? (float2)(NAN) : (float2)(lo, hi);
}

// Continuous input index (x, y, z, 1) of the frame points lo + edge * (i, j, k), NaN where
// nothing is sampled there (to_input, the marcher's own map): the corners of the frame's
// empty-space blocks (raycast.frame_occupancy).
kernel void frame_corners(constant const float *blk, int4 src_full, float4 n_in, float4 lo,
                          int4 points, float edge, global float4 *out)
{
    int i = get_global_id(0), j = get_global_id(1), k = get_global_id(2);
    if (i >= points.x || j >= points.y || k >= points.z)
        return;
    render_volume v;
    v.blk = blk;
    v.w = (warp_params){n_in.xyz, box_size(src_full), 0.0f, 1.0f};
    float3 x = lo.xyz + edge * (float3)((float)i, (float)j, (float)k), f;
    int ok = to_input(&v, x, &f);
    out[((size_t)k * points.y + j) * points.x + i] = ok ? (float4)(f, 1.0f) : (float4)(NAN);
}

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
//
// The prefilter's floors (prefilter_z_floor, prefilter_yx_floor; birffd_cl.bench.limits,
// prefilter_floors): its two passes' data flow without the recursions, what moving the
// data alone costs. The program is types.cl and prefilter.cl, then this file, so the floors
// use the passes' own loads, stores, transposes and prefetches (built with the prefilter's
// defines, prefilter.cl's header: SRC_T, USE_FP64, PREFILTER_PREFETCH, PREFILTER_PREFETCH_W,
// PREFILTER_OUT_PREFETCH, PREFILTER_NT_STORES, PREFILTER_RUN, PREFILTER_LANES).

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

// --- the prefilter's floors ------------------------------------------------------------------

// The z pass's floor: prefilter_z's work-items and arguments (a run of PREFILTER_RUN
// columns at one y), every plane's input run read as the pass's causal steps read it
// (src_lanes, edge padding by clamps) and stored into the work volume (store_lanes), with
// its prefetches; no recursion. With back != 0, then the anticausal sweep's round trip:
// planes nzp - 1 down to zlo read and stored negated. The work volume's columns x in
// [cols.x, cols.y), y in [cols.z, cols.w) get the edge-padded input (negated from zlo up
// with back).
kernel void prefilter_z_floor(global const SRC_T *src, global ACC_T *work, int4 src_shape,
                              int4 pad_shape, int4 pad, int4 cols, int zlo, int back)
{
    int nc = pad_shape.w, row = pad_shape.x * nc, nzp = pad_shape.z;
    int x_end = cols.y * nc, xc0 = cols.x * nc + get_global_id(0) * PREFILTER_RUN;
    int yp = cols.z + get_global_id(1);
    if (xc0 >= x_end || yp >= cols.w)
        return;
    int width = IMIN(PREFILTER_RUN, x_end - xc0);
    size_t stride = (size_t)row * pad_shape.y, plane = (size_t)src_shape.y * src_shape.x * nc;
    global ACC_T *p = work + (size_t)yp * row + xc0;
    // the run's columns [inner, outer) read contiguous input, the others the edge's
    int inner, outer;
    run_input_columns(xc0, width, nc, pad.x, src_shape.x, &inner, &outer);
    size_t first = (size_t)ICLAMP(yp - pad.y, 0, src_shape.y - 1) * src_shape.x * nc;
    size_t last = first + (size_t)(src_shape.x - 1) * nc;
    size_t row0 = first - (size_t)pad.x * nc + xc0;
    for (int zp = 0; zp < nzp; ++zp) {
        size_t base = (size_t)ICLAMP(zp - pad.z, 0, src_shape.z - 1) * plane;
        global ACC_T *q = p + (size_t)zp * stride;
        z_prefetch_ahead(src, p, zp, src_shape.z, nzp, pad.z, stride, plane, row0, width);
#pragma unroll
        for (int v = 0; v < RUN_VECS; ++v) {
            int j = v * LANES, nl = IMIN(LANES, width - j);
            if (j < width)
                store_lanes(q + j, 1, nl,
                            src_lanes(src, base, row0, first, last, xc0, nc, j, inner, outer, nl));
        }
    }
    for (int zp = nzp - 1; back && zp >= zlo; --zp) {
        global ACC_T *q = p + (size_t)zp * stride;
#pragma unroll
        for (int v = 0; v < RUN_VECS; ++v) {
            int j = v * LANES, nl = IMIN(LANES, width - j);
            if (j < width)
                store_lanes(q + j, 1, nl, -load_lanes(q + j, 1, nl));
        }
    }
}

// The y pass's round trip (filter_run's two sweeps, the recursion left out): rows 0 .. n - 1
// of `width` values at p (rows `stride` apart) read and stored negated, then rows n - 1 down
// to lo read and stored halved.
inline void y_round_trip(global ACC_T *p, int n, size_t stride, int width, int lo)
{
    if (n < 2)
        return;  // filter_run's identity
    for (int k = 0; k < n; ++k)
        for (int j = 0; j < width; j += LANES) {
            global ACC_T *q = p + (size_t)k * stride + j;
            int nl = IMIN(LANES, width - j);
            store_lanes(q, 1, nl, -load_lanes(q, 1, nl));
        }
    for (int k = n - 1; k >= lo; --k)
        for (int j = 0; j < width; j += LANES) {
            global ACC_T *q = p + (size_t)k * stride + j;
            int nl = IMIN(LANES, width - j);
            store_lanes(q, 1, nl, (ACC_T)0.5 * load_lanes(q, 1, nl));
        }
}

// n contiguous values from p to out as float32, 16 at a time; non-zero when one is not
// finite.
inline int convert_values(global const ACC_T *p, global float *out, size_t n)
{
    int16 bad = 0;
    size_t i = 0;
#if PREFILTER_NT_STORES
    // streamed as the yx pass's output: the ends one value at a time, whole lines between
    for (; i < n && !IS_ALIGNED(out + i, 64); ++i) {
        float f = (float)p[i];
        NT_STORE(out + i, f);
        bad.s0 |= (as_int(f) & EXPONENT_MASK) == EXPONENT_MASK;
    }
#endif
    for (; i + LANES <= n; i += LANES) {
        float16 f = convert_float16(GVEC(accV_u, p + i));
#if PREFILTER_NT_STORES
        NT_STORE((global float16 *)(out + i), f);
#else
        GVEC(float16_u, out + i) = f;
#endif
        bad |= (as_int16(f) & EXPONENT_MASK) == EXPONENT_MASK;
    }
    for (; i < n; ++i) {
        float f = (float)p[i];
#if PREFILTER_NT_STORES
        NT_STORE(out + i, f);
#else
        out[i] = f;
#endif
        bad.s0 |= (as_int(f) & EXPONENT_MASK) == EXPONENT_MASK;
    }
    return any8(bad.lo | bad.hi);
}

// The x pass's transposes: filter_rows' data flow on LANES (16) rows of n > HORIZON values
// at p (rows `rows` apart) into out, with the recursion a pass-through. Each 16 x 8 tile is
// loaded and transposed (transpose8), its columns stored back into the tile's place (column
// j's rows 0-7 where row j was, rows 8-15 where row 8 + j was; the last tile's kept in
// registers); then from the last tile back, each tile's columns are loaded, transposed
// back and stored to out as float32 (STORE_TILE, STAGE_FLUSH), with filter_rows' prefetch
// of out. out gets the rows' values; non-zero when one is not finite.
inline int transpose_rows(global ACC_T *p, global float *out, int n, size_t rows)
{
    accV8 lo[8], hi[8];
    accV tail[8];
    int last = (n - 1) / 8 * 8;  // first column of the last (maybe partial) tile
    for (int x0 = 0; x0 < n; x0 += 8) {
        int w = IMIN(8, n - x0);
        global ACC_T *q = p + x0;
        load_block(q, rows, w, lo);
        load_block(q + 8 * rows, rows, w, hi);
        transpose8(lo);
        transpose8(hi);
        for (int j = 0; j < w; ++j) {
            if (x0 == last) {
                tail[j] = (accV)(lo[j], hi[j]);
            } else {
                GVEC(accV8_u, q + j * rows) = lo[j];
                GVEC(accV8_u, q + (8 + j) * rows) = hi[j];
            }
        }
    }
    int8 bad = 0;
    TILE_STAGE(n, rows);
    for (int x0 = last; x0 >= 0; x0 -= 8) {
        int w = IMIN(8, n - x0);
        global ACC_T *q = p + x0;
        PREFETCH_OUT(out, x0, rows);
        for (int j = 7; j >= 0; --j) {
            accV c = j >= w       ? (accV)(0.0)
                     : x0 == last ? tail[j]
                                  : (accV)(GVEC(accV8_u, q + j * rows),
                                           GVEC(accV8_u, q + (8 + j) * rows));
            lo[j] = c.lo;
            hi[j] = c.hi;
        }
        transpose8(lo);
        transpose8(hi);
        STORE_TILE(out, x0, rows, w, lo, hi, bad);
    }
    STAGE_FLUSH(out, n);
    return any8(bad);
}

// The yx pass's floors: prefilter_yx's work-items and arguments, its zeroed planes and
// rows and its edge copies; then stage 0 converts the needed rows to float32 (8 + 4 bytes
// a voxel), stage 1 runs the y pass's round trip first (y_round_trip in filter_run's
// place), stage 2 also takes the full 16-row groups through the x pass's transposes
// (transpose_rows in filter_rows' place; the other rows converted). dst gets the work
// plane's values (after the round trip) in the needed rows, zero elsewhere; status[0] is
// set to 1 when one is not finite.
kernel void prefilter_yx_floor(global ACC_T *work, global float *dst, int4 pad_shape,
                               global int *status, int4 cols, int4 need, int stage)
{
    int zp = get_global_id(0);
    int nc = pad_shape.w, nxp = pad_shape.x, nyp = pad_shape.y, row = nxp * nc;
    if (zp >= pad_shape.z)
        return;
    size_t first = (size_t)zp * nyp * row;
    global ACC_T *plane = work + first;
    global float *out = dst + first;
    if (zp < need.z || zp >= need.w) {
        zero_values(out, (size_t)nyp * row);
        return;
    }
    // the rows and columns outside the z pass's, copies of its edge's (as prefilter_yx)
    int x0 = cols.x * nc, xw = (cols.y - cols.x) * nc;
    global const ACC_T *top = plane + (size_t)cols.z * row + x0;
    global const ACC_T *bottom = plane + (size_t)(cols.w - 1) * row + x0;
    for (int yp = 0; yp < cols.z; ++yp)
        copy_values(plane + (size_t)yp * row + x0, top, xw);
    for (int yp = cols.w; yp < nyp; ++yp)
        copy_values(plane + (size_t)yp * row + x0, bottom, xw);
    if (stage >= 1)
        y_round_trip(plane + x0, nyp, (size_t)row, xw, need.x);
    copy_edge_columns(plane, nxp, nc, cols, need);
    zero_values(out, (size_t)need.x * row);
    zero_values(out + (size_t)need.y * row, (size_t)(nyp - need.y) * row);
    int bad = 0;
    for (int yp0 = need.x; yp0 < need.y; yp0 += LANES) {
        int nl = IMIN(LANES, need.y - yp0);
        size_t at = (size_t)yp0 * row;
        if (stage >= 2 && nc == 1 && nl == LANES && nxp > HORIZON)
            bad |= transpose_rows(plane + at, out + at, nxp, (size_t)row);
        else
            bad |= convert_values(plane + at, out + at, (size_t)nl * row);
    }
    if (bad)
        status[0] = 1;
}

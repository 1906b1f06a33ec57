// Cubic B-spline prefilter (interpolating coefficients) on the device: the recursive filter
// of Unser et al. with the pole z = sqrt(3) - 2 and mirror boundaries, as
// scipy.ndimage.spline_filter1d(order=3, mode="mirror"), whose float64 result
// birffd_cl.warp.cubic_coefficients mirrors on the host.
//
// The coefficients are the input padded with its edge voxels (what
// map_coordinates(mode="nearest") extends with; pad = voxels before the input along x, y,
// z), C-order (z, y, x, c) of shape pad_shape = (nxp, nyp, nzp, c). prefilter_z fills the
// work volume from the input and filters along z, prefilter_y filters it along y in place,
// prefilter_x along x into the float32 output. Work and arithmetic are ACC_T (double where
// the device has it), so the output is rounded to float32 once, as the host's float64
// coefficients are.
//
// Defines: SRC_T/LOAD (types.cl), USE_FP64 (double work volume and arithmetic). Shared with
// the host, which passes it to every build (birffd_cl/engine/opencl.py, shared_defines; the
// fallback below carries the same value, tests/test_kernel_constants.py holds them equal):
// PREFILTER_LANES (lines per work-item, LANES here; launch.PREFILTER_LANES).

#if USE_FP64
typedef double ACC_T;
typedef double16 accV;
#else
typedef float ACC_T;
typedef float16 accV;
#endif

#define POLE ((ACC_T)-0.26794919243112270647)  // sqrt(3) - 2
#define GAIN ((ACC_T)6.0)                      // (1 - z)(1 - 1/z)
// Terms of the causal initial sum: |z|^HORIZON < 2e-14.
#define HORIZON 24
// Lines per work-item: independent recursions side by side hide one chain's latency.
#ifndef PREFILTER_LANES
#define PREFILTER_LANES 16
#endif
#if PREFILTER_LANES != 16
#error "the prefilter's lanes are 16-wide vectors"
#endif
#define LANES PREFILTER_LANES

// Lane l of a line element at p is p[l * lane]; only the first nl lanes are real (the
// others repeat the last one and are not stored).
#define LANE_VALUES(p, d) (p)[0], (p)[d], (p)[2 * (d)], (p)[3 * (d)], (p)[4 * (d)], \
    (p)[5 * (d)], (p)[6 * (d)], (p)[7 * (d)], (p)[8 * (d)], (p)[9 * (d)], (p)[10 * (d)], \
    (p)[11 * (d)], (p)[12 * (d)], (p)[13 * (d)], (p)[14 * (d)], (p)[15 * (d)]
#define SCATTER_LANES(p, d, v) do { \
        (p)[0] = (v).s0; (p)[d] = (v).s1; (p)[2 * (d)] = (v).s2; (p)[3 * (d)] = (v).s3; \
        (p)[4 * (d)] = (v).s4; (p)[5 * (d)] = (v).s5; (p)[6 * (d)] = (v).s6; \
        (p)[7 * (d)] = (v).s7; (p)[8 * (d)] = (v).s8; (p)[9 * (d)] = (v).s9; \
        (p)[10 * (d)] = (v).sa; (p)[11 * (d)] = (v).sb; (p)[12 * (d)] = (v).sc; \
        (p)[13 * (d)] = (v).sd; (p)[14 * (d)] = (v).se; (p)[15 * (d)] = (v).sf; \
    } while (0)

inline accV load_lanes(global const ACC_T *p, size_t lane, int nl)
{
    if (nl == LANES)
        return lane == 1 ? vload16(0, p) : (accV)(LANE_VALUES(p, lane));
    ACC_T v[LANES];
    for (int l = 0; l < LANES; ++l)
        v[l] = p[(size_t)min(l, nl - 1) * lane];
    return vload16(0, v);
}

// Store lanes v (element type T) at p: one vector store, a scatter, or the first nl lanes.
#define STORE_LANES(T, p, lane, nl, v) do { \
        if ((nl) == LANES && (lane) == 1) { \
            vstore16((v), 0, (p)); \
        } else if ((nl) == LANES) { \
            SCATTER_LANES(p, lane, v); \
        } else { \
            T t_[LANES]; \
            vstore16((v), 0, t_); \
            for (int l_ = 0; l_ < (nl); ++l_) \
                (p)[(size_t)l_ * (lane)] = t_[l_]; \
        } \
    } while (0)

inline void store_lanes(global ACC_T *p, size_t lane, int nl, accV v)
{
    STORE_LANES(ACC_T, p, lane, nl, v);
}

// Stores float32 lanes; returns non-zero when one is not finite (NaN or inf input, or a
// coefficient beyond the float32 range).
inline int store_lanes_float(global float *p, size_t lane, int nl, accV v)
{
    float16 f = convert_float16(v);
    STORE_LANES(float, p, lane, nl, f);
    return any(isinf(f) | isnan(f));
}

// Filter n elements (stride apart) of nl lines in place in p; with out, the final values
// go to out (float32, same layout) instead, and the result is non-zero when one of them
// is not finite.
inline int filter_lines(global ACC_T *p, global float *out, int n, size_t stride,
                        size_t lane, int nl)
{
    const ACC_T z = POLE;
    int bad = 0;
#define AT(k) (p + (size_t)(k) * stride)
#define STORE_FINAL(k, v) do { \
        if (out) \
            bad |= store_lanes_float(out + (size_t)(k) * stride, lane, nl, (v)); \
        else \
            store_lanes(AT(k), lane, nl, (v)); \
    } while (0)
    if (n < 2) {
        if (n == 1) {
            accV only = load_lanes(AT(0), lane, nl);
            STORE_FINAL(0, only);
        }
        return bad;
    }
    // Causal initial value for a mirror-symmetric extension: exact (scipy's sum) for short
    // lines, the truncated geometric sum for long ones.
    accV c0;
    if (n <= HORIZON) {
        ACC_T zn1 = pown(z, n - 1), zi = z;
        c0 = load_lanes(AT(0), lane, nl) + zn1 * load_lanes(AT(n - 1), lane, nl);
        for (int i = 1; i < n - 1; ++i) {
            c0 += zi * (load_lanes(AT(i), lane, nl) + zn1 * load_lanes(AT(n - 1 - i), lane, nl));
            zi *= z;
        }
        c0 /= (ACC_T)1.0 - zn1 * zn1;
    } else {
        ACC_T zi = (ACC_T)1.0;
        c0 = (accV)(0.0);
        for (int i = 0; i < HORIZON; ++i) {
            c0 += zi * load_lanes(AT(i), lane, nl);
            zi *= z;
        }
    }
    accV prev = GAIN * c0, before_last = prev;
    store_lanes(AT(0), lane, nl, prev);
    for (int k = 1; k < n; ++k) {
        before_last = prev;
        prev = GAIN * load_lanes(AT(k), lane, nl) + z * prev;
        store_lanes(AT(k), lane, nl, prev);
    }
    // Anticausal pass, mirror initial value from the last two causal values.
    accV next = (z / (z * z - (ACC_T)1.0)) * (z * before_last + prev);
    STORE_FINAL(n - 1, next);
    for (int k = n - 2; k >= 0; --k) {
        next = z * (next - load_lanes(AT(k), lane, nl));
        STORE_FINAL(k, next);
    }
#undef STORE_FINAL
#undef AT
    return bad;
}

// One work-item per LANES adjacent (x*c + ch) columns at one y of the padded volume: copy
// the edge-padded input columns into the work volume, then filter along z.
kernel void prefilter_z(global const SRC_T *src, global ACC_T *work, int4 src_shape,
                        int4 pad_shape, int4 pad)
{
    int xc0 = get_global_id(0) * LANES, yp = get_global_id(1);
    int nc = pad_shape.w, row = pad_shape.x * nc, nyp = pad_shape.y, nzp = pad_shape.z;
    if (xc0 >= row || yp >= nyp)
        return;
    int nl = min(LANES, row - xc0);
    int y = clamp(yp - pad.y, 0, src_shape.y - 1);
    size_t stride = (size_t)row * nyp, plane = (size_t)src_shape.y * src_shape.x * nc;
    global ACC_T *p = work + (size_t)yp * row + xc0;
    size_t from[LANES];
    for (int l = 0; l < nl; ++l) {
        int xp = (xc0 + l) / nc, ch = xc0 + l - xp * nc;
        from[l] = ((size_t)y * src_shape.x + clamp(xp - pad.x, 0, src_shape.x - 1)) * nc + ch;
    }
    for (int zp = 0; zp < nzp; ++zp) {
        size_t base = (size_t)clamp(zp - pad.z, 0, src_shape.z - 1) * plane;
        for (int l = 0; l < nl; ++l)
            p[(size_t)zp * stride + l] = (ACC_T)LOAD(src, base + from[l]);
    }
    filter_lines(p, 0, nzp, stride, 1, nl);
}

// One work-item per LANES adjacent (x*c + ch) columns at one z: filter along y in place.
kernel void prefilter_y(global ACC_T *work, int4 pad_shape)
{
    int xc0 = get_global_id(0) * LANES, zp = get_global_id(1);
    int row = pad_shape.x * pad_shape.w, nyp = pad_shape.y;
    if (xc0 >= row || zp >= pad_shape.z)
        return;
    filter_lines(work + (size_t)zp * nyp * row + xc0, 0, nyp, (size_t)row, 1,
                 min(LANES, row - xc0));
}

// One work-item per LANES adjacent rows (y) of one channel at one z: filter along x into
// the output; status[0] is set to 1 when an output value is not finite (the input held
// NaN or inf, which the linear passes carry to every line through it, or a coefficient
// overflowed float32).
kernel void prefilter_x(global ACC_T *work, global float *dst, int4 pad_shape,
                        global int *status)
{
    int ch = get_global_id(0), yp0 = get_global_id(1) * LANES, zp = get_global_id(2);
    int nc = pad_shape.w, nxp = pad_shape.x, nyp = pad_shape.y;
    if (ch >= nc || yp0 >= nyp || zp >= pad_shape.z)
        return;
    size_t first = (((size_t)zp * nyp + yp0) * nxp) * nc + ch;
    if (filter_lines(work + first, dst + first, nxp, (size_t)nc, (size_t)nxp * nc,
                     min(LANES, nyp - yp0)))
        status[0] = 1;
}

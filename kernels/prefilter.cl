// Cubic B-spline prefilter (interpolating coefficients) on the device: the recursive filter
// of Unser et al. with the pole z = sqrt(3) - 2 and mirror boundaries, as
// scipy.ndimage.spline_filter1d(order=3, mode="mirror"), whose float64 result
// birffd_cl.warp.cubic_coefficients mirrors on the host.
//
// The coefficients are the input padded with its edge voxels (what
// map_coordinates(mode="nearest") extends with; pad = voxels before the input along x, y,
// z), C-order (z, y, x, c) of shape pad_shape = (nxp, nyp, nzp, c). prefilter_z fills the
// work volume from the input and filters along z, in runs of PREFILTER_RUN adjacent
// columns (the run's recursion state in registers, the input read as it is filtered);
// prefilter_yx takes one plane per work-item, filters it along y in place, then
// along x into the float32 output (16 rows at a time in vector lanes, 16 x 8 tiles
// transposed in registers). Every line gets the same arithmetic in the same order in
// every path (filter_lines, filter_run, filter_rows, prefilter_z), so the layout of the
// work changes no bit of the result. Work and arithmetic are ACC_T (double where the
// device has it), so the output is rounded to float32 once, as the host's float64
// coefficients are. Against their data flow without the recursions (kernels/probe.cl's
// floors, `birffd bench --methods limits --orders 3`: prefilter_floors), at 256^3 on the
// 2-core Xeon VM (issue 15): the z pass (input 4 bytes and work volume 8 per voxel, the
// run's causal values kept in the cache for its anticausal sweep) takes 1.05-1.07x its
// floor; the yx pass 1.10x the conversion to float32 (0.58 of it; streamed stores, as the
// pass's, PREFILTER_NT_STORES), plus the y pass's in-place round trip (0.76) and the x
// pass's transposes (0.91): what is left is moving the data.
//
// Defines: SRC_T/LOAD (types.cl), USE_FP64 (double work volume and arithmetic),
// PREFILTER_PREFETCH, PREFILTER_PREFETCH_W, PREFILTER_OUT_PREFETCH (software prefetch
// distances, below; 0: none), PREFILTER_NT_STORES (streaming output stores, below; 0:
// plain stores). Shared with
// the host, which passes them to every build (birffd_cl/engine/opencl.py, shared_defines;
// the fallbacks below carry the same values, tests/test_kernel_constants.py holds them
// equal): PREFILTER_LANES (lines per vector, LANES here; launch.PREFILTER_LANES),
// PREFILTER_RUN (columns per z-pass work-item; launch.PREFILTER_RUN).

#if USE_FP64
typedef double ACC_T;
typedef double16 accV;
typedef double8 accV8;
#else
typedef float ACC_T;
typedef float16 accV;
typedef float8 accV8;
#endif

// Element-aligned vector views: PoCL's vloadn/vstoren are out-of-line calls, which cost
// more than the filter itself; a dereference of these is one vector load or store.
typedef accV __attribute__((aligned(sizeof(ACC_T)))) accV_u;
typedef accV8 __attribute__((aligned(sizeof(ACC_T)))) accV8_u;
typedef float16 __attribute__((aligned(4))) float16_u;
typedef float8 __attribute__((aligned(4))) float8_u;
#define GVEC(T, p) (*(global T *)(p))
#define PVEC(T, p) (*(T *)(p))
// Integer min and clamp as plain comparisons (PoCL's min, max, clamp are calls too).
#define IMIN(a, b) ((a) < (b) ? (a) : (b))
#define ICLAMP(v, lo, hi) ((v) < (lo) ? (lo) : (v) > (hi) ? (hi) : (v))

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
// Adjacent lines per work-item of the z pass.
#ifndef PREFILTER_RUN
#define PREFILTER_RUN 128
#endif
#if PREFILTER_RUN % PREFILTER_LANES
#error "a z-pass run is whole vectors"
#endif
#define RUN_VECS (PREFILTER_RUN / LANES)
// Input planes the z pass prefetches ahead (0: none): the planes are a whole input plane
// apart, too far for the hardware prefetcher (measured A/B: 1.1x for the prefilter at 4
// to 16 planes ahead).
#ifndef PREFILTER_PREFETCH
#define PREFILTER_PREFETCH 16
#endif
// Work-volume planes the z pass prefetches for writing ahead of its causal stores (0:
// none), for the same reason: each store to a new line otherwise waits for the line
// (measured A/B at 256^3: the z pass 1.3x at 8 to 16 planes ahead, 1.0x at 128^3).
#ifndef PREFILTER_PREFETCH_W
#define PREFILTER_PREFETCH_W 8
#endif
// Tiles (8 columns) the x pass prefetches its 16 output rows for writing ahead of the
// anticausal stores (0: none; measured A/B at 256^3: the yx pass 1.13-1.15x at 2 to 8).
#ifndef PREFILTER_OUT_PREFETCH
#define PREFILTER_OUT_PREFETCH 4
#endif
// Streaming (non-temporal) stores of the yx pass's output (0: plain stores): the sampler
// reads the coefficients later, not this pass, so their lines need not be read for
// ownership first (write-allocate). A streamed line must be whole (a part-written one
// costs a read-modify-write in memory), so filter_rows stages its 16 rows' output in a
// private array (rows of up to NT_STAGE_MAX values) and streams them out as 64-byte lines
// (its out prefetch then off); the zeroed rows and planes are streamed too; filter_lines'
// rows (channels, short rows) keep plain stores. The host sets it for large volumes only
// (launch.PREFILTER_STREAM_BYTES: small ones stay in the cache for the sampler). Measured
// A/B (interleaved, the 2-core VM): the yx pass 1.12-1.15x at 256^3, 1.05-1.12x at 128^3
// (the zeros alone 1.03x; streaming the 16 x 8 tiles without staging 0.6-0.93x, or the z
// pass's anticausal values 0.73x).
#ifndef PREFILTER_NT_STORES
#define PREFILTER_NT_STORES 1
#endif
#define NT_STAGE_MAX 1024
#define IS_ALIGNED(p, a) (((size_t)(p) & ((a) - 1)) == 0)
#define NT_STORE(p, v) __builtin_nontemporal_store((v), (p))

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
        return lane == 1 ? GVEC(accV_u, p) : (accV)(LANE_VALUES(p, lane));
    ACC_T v[LANES];
    for (int l = 0; l < LANES; ++l)
        v[l] = p[(size_t)IMIN(l, nl - 1) * lane];
    return PVEC(accV_u, v);
}

// Store lanes v (element type T, vector view VT) at p: one vector store, a scatter, or
// the first nl lanes.
#define STORE_LANES(T, VT, p, lane, nl, v) do { \
        if ((nl) == LANES && (lane) == 1) { \
            GVEC(VT, p) = (v); \
        } else if ((nl) == LANES) { \
            SCATTER_LANES(p, lane, v); \
        } else { \
            T t_[LANES]; \
            PVEC(VT, t_) = (v); \
            for (int l_ = 0; l_ < (nl); ++l_) \
                (p)[(size_t)l_ * (lane)] = t_[l_]; \
        } \
    } while (0)

inline void store_lanes(global ACC_T *p, size_t lane, int nl, accV v)
{
    STORE_LANES(ACC_T, accV_u, p, lane, nl, v);
}

// All-ones exponent field: inf or NaN (an integer test; PoCL's vector isinf, isnan and
// any are out-of-line calls).
#define EXPONENT_MASK 0x7f800000


// Non-zero when a lane of e (a comparison's 0 / -1 lanes, OR-ed) is set.
inline int any8(int8 e)
{
    int4 m = e.lo | e.hi;
    int2 n = m.lo | m.hi;
    return n.x | n.y;
}

// Stores float32 lanes; returns non-zero when one is not finite (NaN or inf input, or a
// coefficient beyond the float32 range).
inline int store_lanes_float(global float *p, size_t lane, int nl, accV v)
{
    float16 f = convert_float16(v);
    STORE_LANES(float, float16_u, p, lane, nl, f);
    int16 e = as_int16(f) & EXPONENT_MASK;
    return any8((e.lo == EXPONENT_MASK) | (e.hi == EXPONENT_MASK));
}

// Causal initial value of nl lines (n elements stride apart, lanes `lane` apart) for a
// mirror-symmetric extension: exact (scipy's sum) for short lines, the truncated
// geometric sum for long ones.
inline accV causal_start(global const ACC_T *p, int n, size_t stride, size_t lane, int nl)
{
    const ACC_T z = POLE;
    accV c0;
#define AT(k) (p + (size_t)(k) * stride)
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
#undef AT
    return c0;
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
    accV c0 = causal_start(p, n, stride, lane, nl);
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

// Filtering `width` adjacent lines in place, line j's element k at p[k * stride + j]:
// the same arithmetic per line as filter_lines, with every recursion step swept over the
// whole run before the next one, so that each step reads and writes contiguous memory
// (a plane's rows for the z and y passes) and the recursion state stays in the volume.
// filter_run is run_start, run_causal for k = 1 .. n - 1, then run_anticausal (n >= 2);
// prefilter_z fills each plane just before its causal step.
#define AT(k, j) (p + (size_t)(k) * stride + (j))
#define NL(j) IMIN(LANES, width - (j))

// The causal initial values (into element 0); reads elements 0 .. min(n, HORIZON) - 1.
inline void run_start(global ACC_T *p, int n, size_t stride, int width)
{
    for (int j = 0; j < width; j += LANES) {
        int nl = NL(j);
        store_lanes(AT(0, j), 1, nl, GAIN * causal_start(p + j, n, stride, 1, nl));
    }
}

inline void run_causal(global ACC_T *p, int k, size_t stride, int width)
{
    const ACC_T z = POLE;
    for (int j = 0; j < width; j += LANES) {
        int nl = NL(j);
        accV prev = load_lanes(AT(k - 1, j), 1, nl);
        prev = GAIN * load_lanes(AT(k, j), 1, nl) + z * prev;
        store_lanes(AT(k, j), 1, nl, prev);
    }
}

// Elements lo .. n - 1 (the ones below lo are never read: left causal).
inline void run_anticausal(global ACC_T *p, int n, size_t stride, int width, int lo)
{
    const ACC_T z = POLE;
    for (int j = 0; j < width; j += LANES) {
        int nl = NL(j);
        accV before_last = load_lanes(AT(n - 2, j), 1, nl), prev = load_lanes(AT(n - 1, j), 1, nl);
        accV next = (z / (z * z - (ACC_T)1.0)) * (z * before_last + prev);
        store_lanes(AT(n - 1, j), 1, nl, next);
    }
    for (int k = n - 2; k >= lo; --k)
        for (int j = 0; j < width; j += LANES) {
            int nl = NL(j);
            accV next = load_lanes(AT(k + 1, j), 1, nl);
            next = z * (next - load_lanes(AT(k, j), 1, nl));
            store_lanes(AT(k, j), 1, nl, next);
        }
}
#undef NL
#undef AT

// Final values for elements lo .. n - 1 (those below lo are left causal).
inline void filter_run(global ACC_T *p, int n, size_t stride, int width, int lo)
{
    if (n < 2)
        return;  // one element: the filter is the identity
    run_start(p, n, stride, width);
    for (int k = 1; k < n; ++k)
        run_causal(p, k, stride, width);
    run_anticausal(p, n, stride, width, lo);
}

// Transpose the 8 x 8 block a[0..7] (a[r] is row r) in place: three stages of lane
// shuffles (unpack pairs, then pairs of pairs, then halves).
#define SHUF __builtin_shufflevector
inline void transpose8(accV8 *a)
{
    accV8 t0 = SHUF(a[0], a[1], 0, 8, 2, 10, 4, 12, 6, 14);
    accV8 t1 = SHUF(a[0], a[1], 1, 9, 3, 11, 5, 13, 7, 15);
    accV8 t2 = SHUF(a[2], a[3], 0, 8, 2, 10, 4, 12, 6, 14);
    accV8 t3 = SHUF(a[2], a[3], 1, 9, 3, 11, 5, 13, 7, 15);
    accV8 t4 = SHUF(a[4], a[5], 0, 8, 2, 10, 4, 12, 6, 14);
    accV8 t5 = SHUF(a[4], a[5], 1, 9, 3, 11, 5, 13, 7, 15);
    accV8 t6 = SHUF(a[6], a[7], 0, 8, 2, 10, 4, 12, 6, 14);
    accV8 t7 = SHUF(a[6], a[7], 1, 9, 3, 11, 5, 13, 7, 15);
    accV8 u0 = SHUF(t0, t2, 0, 1, 8, 9, 4, 5, 12, 13);
    accV8 u2 = SHUF(t0, t2, 2, 3, 10, 11, 6, 7, 14, 15);
    accV8 u1 = SHUF(t1, t3, 0, 1, 8, 9, 4, 5, 12, 13);
    accV8 u3 = SHUF(t1, t3, 2, 3, 10, 11, 6, 7, 14, 15);
    accV8 u4 = SHUF(t4, t6, 0, 1, 8, 9, 4, 5, 12, 13);
    accV8 u6 = SHUF(t4, t6, 2, 3, 10, 11, 6, 7, 14, 15);
    accV8 u5 = SHUF(t5, t7, 0, 1, 8, 9, 4, 5, 12, 13);
    accV8 u7 = SHUF(t5, t7, 2, 3, 10, 11, 6, 7, 14, 15);
    a[0] = SHUF(u0, u4, 0, 1, 2, 3, 8, 9, 10, 11);
    a[4] = SHUF(u0, u4, 4, 5, 6, 7, 12, 13, 14, 15);
    a[1] = SHUF(u1, u5, 0, 1, 2, 3, 8, 9, 10, 11);
    a[5] = SHUF(u1, u5, 4, 5, 6, 7, 12, 13, 14, 15);
    a[2] = SHUF(u2, u6, 0, 1, 2, 3, 8, 9, 10, 11);
    a[6] = SHUF(u2, u6, 4, 5, 6, 7, 12, 13, 14, 15);
    a[3] = SHUF(u3, u7, 0, 1, 2, 3, 8, 9, 10, 11);
    a[7] = SHUF(u3, u7, 4, 5, 6, 7, 12, 13, 14, 15);
}
#undef SHUF

// The first w (<= 8) values of 8 rows `rows` apart from p into a[0..7] (zeros beyond w).
inline void load_block(global const ACC_T *p, size_t rows, int w, accV8 *a)
{
    for (int r = 0; r < 8; ++r) {
        if (w == 8) {
            a[r] = GVEC(accV8_u, p + r * rows);
        } else {
            ACC_T v[8] = {0};
            for (int j = 0; j < w; ++j)
                v[j] = p[r * rows + j];
            a[r] = PVEC(accV8_u, v);
        }
    }
}

// Rows a[0..7] rounded to float32, their first w values to out (rows `rows` apart; the
// lanes beyond w are zero); returns bad with the lanes of a non-finite value set.
#define STORE_BLOCK(NAME, SPACE) \
inline int8 NAME(SPACE float *out, size_t rows, int w, const accV8 *a, int8 bad) \
{ \
    for (int r = 0; r < 8; ++r) { \
        float8 f = convert_float8(a[r]); \
        if (w == 8) { \
            *(SPACE float8_u *)(out + r * rows) = f; \
        } else { \
            float v[8]; \
            PVEC(float8_u, v) = f; \
            for (int j = 0; j < w; ++j) \
                out[r * rows + j] = v[j]; \
        } \
        bad |= (as_int8(f) & EXPONENT_MASK) == EXPONENT_MASK; \
    } \
    return bad; \
}
STORE_BLOCK(store_block, global)
#if PREFILTER_NT_STORES
STORE_BLOCK(stage_block, )  // into filter_rows's private staging rows
#endif
#undef STORE_BLOCK

// Streaming stores of n float32 values to p: VALUE(i) one at a time up to the first 64-byte
// line boundary, whole lines VEC16(i) (values i .. i + 15), the tail one at a time.
#define STREAM_VALUES(p, n, VALUE, VEC16) do { \
        size_t i_ = 0; \
        for (; i_ < (n) && !IS_ALIGNED((p) + i_, 64); ++i_) \
            NT_STORE((p) + i_, VALUE(i_)); \
        for (; i_ + 16 <= (n); i_ += 16) \
            NT_STORE((global float16 *)((p) + i_), VEC16(i_)); \
        for (; i_ < (n); ++i_) \
            NT_STORE((p) + i_, VALUE(i_)); \
    } while (0)

// The anticausal output of filter_rows (and of probe.cl's transpose_rows) for LANES rows
// of n values, rows `rows` apart: TILE_STAGE declares the staging rows (used where the
// rows are contiguous and short enough), STORE_TILE stores one 16 x 8 tile there or to
// out, STAGE_FLUSH streams the staged rows to out.
#if PREFILTER_NT_STORES
#define TILE_STAGE(n, rows) \
    float stage_[LANES * NT_STAGE_MAX]; \
    const int staged_ = (n) <= NT_STAGE_MAX && (rows) == (size_t)(n)
#define STAGED_AT(i) stage_[i]
#define STAGED16_AT(i) PVEC(float16_u, stage_ + (i))
#define STORE_TILE(out, x0, rows, w, lo, hi, bad) do { \
        if (staged_) { \
            bad = stage_block(stage_ + (x0), rows, w, lo, bad); \
            bad = stage_block(stage_ + (x0) + 8 * (rows), rows, w, hi, bad); \
        } else { \
            bad = store_block((out) + (x0), rows, w, lo, bad); \
            bad = store_block((out) + (x0) + 8 * (rows), rows, w, hi, bad); \
        } \
    } while (0)
#define STAGE_FLUSH(out, n) do { \
        if (staged_) \
            STREAM_VALUES(out, (size_t)LANES * (n), STAGED_AT, STAGED16_AT); \
    } while (0)
#else
#define TILE_STAGE(n, rows) const int staged_ = 0
#define STORE_TILE(out, x0, rows, w, lo, hi, bad) do { \
        bad = store_block((out) + (x0), rows, w, lo, bad); \
        bad = store_block((out) + (x0) + 8 * (rows), rows, w, hi, bad); \
    } while (0)
#define STAGE_FLUSH(out, n) do { } while (0)
#endif

// The x pass's prefetch of its output rows PREFILTER_OUT_PREFETCH tiles ahead of the tile at
// x0 (LANES rows `rows` apart), for writing; none where the rows are staged (TILE_STAGE).
#if PREFILTER_OUT_PREFETCH
#define PREFETCH_OUT(out, x0, rows) do { \
        if (!staged_ && (x0) >= 8 * PREFILTER_OUT_PREFETCH) \
            for (int r_ = 0; r_ < LANES; ++r_) \
                __builtin_prefetch((out) + (x0) - 8 * PREFILTER_OUT_PREFETCH + r_ * (rows), \
                                   1, 3); \
    } while (0)
#else
#define PREFETCH_OUT(out, x0, rows) do { } while (0)
#endif

// Filter LANES (16) full rows of n > HORIZON elements (one channel, rows `rows` apart)
// along x into out, 8 columns at a time: each 16 x 8 tile is transposed in registers
// (transpose8), so that the recursion runs on the 16 rows in vector lanes, and the causal
// values go back into the tile's place in p, transposed (column j's rows 0-7 where row j
// was, rows 8-15 where row 8 + j was). The same arithmetic per line as filter_lines.
// Returns non-zero when an output value is not finite.
inline int filter_rows(global ACC_T *p, global float *out, int n, size_t rows)
{
    const ACC_T z = POLE;
    accV8 lo[8], hi[8];
    accV tail[8];
    accV c0 = causal_start(p, n, 1, rows, LANES);
    accV prev = GAIN * c0, before_last = prev;
    int last = (n - 1) / 8 * 8;  // first column of the last (maybe partial) tile
    tail[0] = prev;
    for (int x0 = 0; x0 < n; x0 += 8) {
        int w = IMIN(8, n - x0);
        global ACC_T *q = p + x0;
        load_block(q, rows, w, lo);
        load_block(q + 8 * rows, rows, w, hi);
        transpose8(lo);
        transpose8(hi);
        for (int j = 0; j < w; ++j) {
            if (x0 + j > 0) {
                before_last = prev;
                prev = GAIN * (accV)(lo[j], hi[j]) + z * prev;
            }
            if (x0 == last) {
                tail[j] = prev;
            } else {
                GVEC(accV8_u, q + j * rows) = prev.lo;
                GVEC(accV8_u, q + (8 + j) * rows) = prev.hi;
            }
        }
    }
    accV next = (z / (z * z - (ACC_T)1.0)) * (z * before_last + prev);
    int8 bad = 0;
    TILE_STAGE(n, rows);
    for (int x0 = last; x0 >= 0; x0 -= 8) {
        int w = IMIN(8, n - x0);
        global ACC_T *q = p + x0;
        PREFETCH_OUT(out, x0, rows);
        for (int j = 7; j >= 0; --j) {
            if (j < w && x0 + j != n - 1) {
                accV c = x0 == last ? tail[j]
                                    : (accV)(GVEC(accV8_u, q + j * rows),
                                              GVEC(accV8_u, q + (8 + j) * rows));
                next = z * (next - c);
            }
            lo[j] = j < w ? next.lo : (accV8)(0.0);
            hi[j] = j < w ? next.hi : (accV8)(0.0);
        }
        transpose8(lo);
        transpose8(hi);
        STORE_TILE(out, x0, rows, w, lo, hi, bad);
    }
    STAGE_FLUSH(out, n);
    return any8(bad);
}

// Lanes of one z plane's input (plane offset base) for run columns j .. j + 15 (the first
// nl real): one contiguous read where the 16 columns are inside the input's x range
// [lo, hi) of the run, else each column's edge-clamped element, as prefilter_z fills them.
#define SRC_AT(k) (ACC_T)LOAD(src, at + (k))
inline accV src_lanes(global const SRC_T *src, size_t base, size_t row0, size_t left,
                      size_t right, int xc0, int nc, int j, int lo, int hi, int nl)
{
    if (j >= lo && j + LANES <= hi) {
        size_t at = base + row0 + j;
        return (accV)(SRC_AT(0), SRC_AT(1), SRC_AT(2), SRC_AT(3), SRC_AT(4), SRC_AT(5),
                      SRC_AT(6), SRC_AT(7), SRC_AT(8), SRC_AT(9), SRC_AT(10), SRC_AT(11),
                      SRC_AT(12), SRC_AT(13), SRC_AT(14), SRC_AT(15));
    }
    ACC_T v[LANES];
    for (int l = 0; l < LANES; ++l) {
        int c = j + IMIN(l, nl - 1);
        size_t at = base + (c < lo ? left + (xc0 + c) % nc
                            : c < hi ? row0 + c : right + (xc0 + c) % nc);
        v[l] = SRC_AT(0);
    }
    return PVEC(accV_u, v);
}
#undef SRC_AT

// A z-pass run of `width` values from value column xc0 (nc values a voxel): its columns
// [*lo, *hi) lie in the input's x range (pad_x voxels of padding before the input's nx),
// the others in the padding, which take the edge's values.
inline void run_input_columns(int xc0, int width, int nc, int pad_x, int nx, int *lo,
                              int *hi)
{
    int l = 0, h = width;
    while (l < width && (xc0 + l) / nc < pad_x)
        ++l;
    while (h > l && (xc0 + h - 1) / nc >= pad_x + nx)
        --h;
    *lo = l;
    *hi = h;
}

// At plane zp, the z pass's prefetches: plane zp + PREFILTER_PREFETCH's input run (row0 in
// the plane, `plane` values a plane, zpad planes of padding) and plane
// zp + PREFILTER_PREFETCH_W's run of the work volume p (planes `stride` apart), for writing:
// its lines are in the cache, owned, when the stores come.
inline void z_prefetch_ahead(global const SRC_T *src, global ACC_T *p, int zp, int nz,
                             int nzp, int zpad, size_t stride, size_t plane, size_t row0,
                             int width)
{
#if PREFILTER_PREFETCH
    size_t ahead = (size_t)ICLAMP(zp + PREFILTER_PREFETCH - zpad, 0, nz - 1) * plane + row0;
    for (int l = 0; l < width + 16; l += 16)
        __builtin_prefetch(src + ahead + IMIN(l, width - 1));
#endif
#if PREFILTER_PREFETCH_W
    if (zp + PREFILTER_PREFETCH_W < nzp) {
        global ACC_T *w = p + (size_t)(zp + PREFILTER_PREFETCH_W) * stride;
        for (int l = 0; l < width + 8; l += 8)
            __builtin_prefetch(w + IMIN(l, width - 1), 1, 3);
    }
#endif
}

// One work-item per PREFILTER_RUN adjacent (x*c + ch) columns at one y of the padded
// volume: copy the edge-padded input columns into the work volume, then filter along z.
// Only the columns x in [cols.x, cols.y), y in [cols.z, cols.w) (all of them, or the
// input's: the padding's columns are copies of the edge's, prefilter_yx makes them), and
// the anticausal values of planes zlo .. nzp - 1 (the planes below are never read).
kernel void prefilter_z(global const SRC_T *src, global ACC_T *work, int4 src_shape,
                        int4 pad_shape, int4 pad, int4 cols, int zlo)
{
    int nc = pad_shape.w, row = pad_shape.x * nc, nyp = pad_shape.y, nzp = pad_shape.z;
    int xend = cols.y * nc, xc0 = cols.x * nc + get_global_id(0) * PREFILTER_RUN;
    int yp = cols.z + get_global_id(1);
    if (xc0 >= xend || yp >= cols.w)
        return;
    int width = IMIN(PREFILTER_RUN, xend - xc0);
    int y = ICLAMP(yp - pad.y, 0, src_shape.y - 1);
    size_t stride = (size_t)row * nyp, plane = (size_t)src_shape.y * src_shape.x * nc;
    global ACC_T *p = work + (size_t)yp * row + xc0;
    // the run's inner columns read contiguous input; columns in the x padding, the edge's
    int lo, hi;
    run_input_columns(xc0, width, nc, pad.x, src_shape.x, &lo, &hi);
    size_t row0 = (size_t)y * src_shape.x * nc - (size_t)pad.x * nc + xc0;
    size_t left = (size_t)y * src_shape.x * nc, right = left + (size_t)(src_shape.x - 1) * nc;
    // fill plane zp (edge padding in z by the clamp)
#define FILL(zp) do { \
        size_t base_ = (size_t)ICLAMP((zp) - pad.z, 0, src_shape.z - 1) * plane; \
        global ACC_T *q_ = p + (size_t)(zp) * stride; \
        for (int l = 0; l < lo; ++l) \
            q_[l] = (ACC_T)LOAD(src, base_ + left + (xc0 + l) % nc); \
        for (int l = lo; l < hi; ++l) \
            q_[l] = (ACC_T)LOAD(src, base_ + row0 + l); \
        for (int l = hi; l < width; ++l) \
            q_[l] = (ACC_T)LOAD(src, base_ + right + (xc0 + l) % nc); \
    } while (0)
    if (nzp < 2) {
        if (nzp == 1)
            FILL(0);
        return;
    }
#define AHEAD(zp) \
    z_prefetch_ahead(src, p, zp, src_shape.z, nzp, pad.z, stride, plane, row0, width)
    // the planes the initial values read first; then the causal and anticausal steps with
    // the run's recursion state in registers (RUN_VECS vectors), the later planes' input
    // read straight from src (no store and reload of the raw values)
    int filled = nzp <= HORIZON ? nzp : HORIZON;
    for (int zp = 0; zp < filled; ++zp) {
        AHEAD(zp);
        FILL(zp);
    }
#undef FILL
    run_start(p, nzp, stride, width);
    const ACC_T z = POLE;
    accV state[RUN_VECS];
#pragma unroll
    for (int v = 0; v < RUN_VECS; ++v)
        if (v * LANES < width)
            state[v] = load_lanes(p + v * LANES, 1, IMIN(LANES, width - v * LANES));
    for (int zp = 1; zp < nzp; ++zp) {
        global ACC_T *q = p + (size_t)zp * stride;
        size_t base = (size_t)ICLAMP(zp - pad.z, 0, src_shape.z - 1) * plane;
        AHEAD(zp);
#pragma unroll
        for (int v = 0; v < RUN_VECS; ++v) {
            int j = v * LANES, nl = IMIN(LANES, width - j);
            if (j < width) {
                accV x = zp < filled ? load_lanes(q + j, 1, nl)
                                     : src_lanes(src, base, row0, left, right, xc0, nc, j, lo,
                                                 hi, nl);
                state[v] = GAIN * x + z * state[v];
                store_lanes(q + j, 1, nl, state[v]);
            }
        }
    }
#undef AHEAD
    // anticausal: mirror initial value from the last two causal values, then back to 0
    global ACC_T *q = p + (size_t)(nzp - 2) * stride;
#pragma unroll
    for (int v = 0; v < RUN_VECS; ++v) {
        int j = v * LANES, nl = IMIN(LANES, width - j);
        if (j < width) {
            accV before_last = load_lanes(q + j, 1, nl);
            state[v] = (z / (z * z - (ACC_T)1.0)) * (z * before_last + state[v]);
            store_lanes(q + stride + j, 1, nl, state[v]);
        }
    }
    for (int zp = nzp - 2; zp >= zlo; --zp) {
        q = p + (size_t)zp * stride;
#pragma unroll
        for (int v = 0; v < RUN_VECS; ++v) {
            int j = v * LANES, nl = IMIN(LANES, width - j);
            if (j < width) {
                state[v] = z * (state[v] - load_lanes(q + j, 1, nl));
                store_lanes(q + j, 1, nl, state[v]);
            }
        }
    }
}

// Copy n values from q to p (n >= 0).
inline void copy_values(global ACC_T *p, global const ACC_T *q, int n)
{
    for (int i = 0; i < n; ++i)
        p[i] = q[i];
}

// Zero n float32 values at p.
inline void zero_values(global float *p, size_t n)
{
#if PREFILTER_NT_STORES
#define ZERO(i) 0.0f
#define ZERO16(i) (float16)(0.0f)
    STREAM_VALUES(p, n, ZERO, ZERO16);
#undef ZERO
#undef ZERO16
#else
    for (size_t i = 0; i < n; ++i)
        p[i] = 0.0f;
#endif
}

// The needed rows y in [need.x, need.y) of a plane (nxp voxels of nc values a row): the
// voxels outside the z pass's columns [cols.x, cols.y), copies of its edge voxels.
inline void copy_edge_columns(global ACC_T *plane, int nxp, int nc, int4 cols, int4 need)
{
    size_t row = (size_t)nxp * nc;
    for (int yp = need.x; yp < need.y; ++yp) {
        global ACC_T *r = plane + yp * row;
        for (int xp = 0; xp < cols.x; ++xp)
            copy_values(r + xp * nc, r + cols.x * nc, nc);
        for (int xp = cols.y; xp < nxp; ++xp)
            copy_values(r + xp * nc, r + (cols.y - 1) * nc, nc);
    }
}

// One work-item per z plane: filter it along y in place, then along x into the output,
// while the plane is in the cache. status[0] is set to 1 when an output value is not
// finite (the input held NaN or inf, which the linear passes carry to every line through
// it, or a coefficient overflowed float32). Only the output rows y in [need.x, need.y) of
// the planes z in [need.z, need.w) are filtered (the others are zero): those the cubic
// sampler can read. prefilter_z computed the columns x in [cols.x, cols.y), y in
// [cols.z, cols.w) of the work volume; the others are the edge's copies, made here before
// the pass that reads them (bitwise what prefilter_z gives a column of the padding).
kernel void prefilter_yx(global ACC_T *work, global float *dst, int4 pad_shape,
                         global int *status, int4 cols, int4 need)
{
    int zp = get_global_id(0);
    int nc = pad_shape.w, nxp = pad_shape.x, nyp = pad_shape.y, row = nxp * nc;
    if (zp >= pad_shape.z)
        return;
    size_t first = (size_t)zp * nyp * row;
    global ACC_T *plane = work + first;
    if (zp < need.z || zp >= need.w) {
        zero_values(dst + first, (size_t)nyp * row);
        return;
    }
    int x0 = cols.x * nc, xw = (cols.y - cols.x) * nc;
    for (int yp = 0; yp < cols.z; ++yp)
        copy_values(plane + (size_t)yp * row + x0, plane + (size_t)cols.z * row + x0, xw);
    for (int yp = cols.w; yp < nyp; ++yp)
        copy_values(plane + (size_t)yp * row + x0, plane + (size_t)(cols.w - 1) * row + x0, xw);
    filter_run(plane + x0, nyp, (size_t)row, xw, need.x);
    copy_edge_columns(plane, nxp, nc, cols, need);
    zero_values(dst + first, (size_t)need.x * row);
    zero_values(dst + first + (size_t)need.y * row, (size_t)(nyp - need.y) * row);
    int bad = 0;
    for (int yp0 = need.x; yp0 < need.y; yp0 += LANES) {
        int nl = IMIN(LANES, need.y - yp0);
        size_t at = (size_t)yp0 * row;
        if (nc == 1 && nl == LANES && nxp > HORIZON)
            bad |= filter_rows(plane + at, dst + first + at, nxp, (size_t)row);
        else
            for (int ch = 0; ch < nc; ++ch)
                bad |= filter_lines(plane + at + ch, dst + first + at + ch, nxp, (size_t)nc,
                                    (size_t)row, nl);
    }
    if (bad)
        status[0] = 1;
}

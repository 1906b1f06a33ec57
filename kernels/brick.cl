// Bricked storage of an input block (birffd_cl/engine/layout.py): the block of shape
// (nx, ny, nz) voxels is stored brick after brick (x fastest, then y, then z), each brick of
// (1 << BRICK_X, 1 << BRICK_Y, 1 << BRICK_Z) voxels in C order inside, CHANNELS values per
// voxel. The block is rounded up to whole bricks; the samplers clamp every index to the block,
// so the rounding's voxels are never read. A voxel's offset is a sum of one part per axis:
// (i >> B) * (bricks before it along that axis, in voxels) + ((i & (2^B - 1)) << inner).
//
// Defines: BRICK_X, BRICK_Y, BRICK_Z (log2 of the brick's edges; none: C order, nothing here
// is defined), CHANNELS; for the copy kernel BRICK_COPY and ELEM_T (an unsigned integer type
// of the element's size: the copy moves bits, half included). Defined here: BRICKED (1 with
// BRICK_X, else 0; interpolation.cl's switch), BRICK_LOG2 (log2 of a brick's voxels).

#ifdef BRICK_X
#define BRICKED 1
#define BRICK_LOG2 (BRICK_X + BRICK_Y + BRICK_Z)

// Voxels before brick (1, 0, 0), (0, 1, 0) and (0, 0, 1) of a block of `shape` voxels.
inline long4 brick_strides(int4 shape)
{
    long nbx = (shape.x + (1 << BRICK_X) - 1) >> BRICK_X;
    long nby = (shape.y + (1 << BRICK_Y) - 1) >> BRICK_Y;
    return (long4)(1L, nbx, nbx * nby, 0L) << BRICK_LOG2;
}

// Offset in voxels of block-local voxel (x, y, z), each in [0, shape).
inline size_t brick_offset(long4 strides, int x, int y, int z)
{
    return (size_t)((x >> BRICK_X) * strides.x + (y >> BRICK_Y) * strides.y
                    + (z >> BRICK_Z) * strides.z)
           + (size_t)((x & ((1 << BRICK_X) - 1)) | ((y & ((1 << BRICK_Y) - 1)) << BRICK_X)
                      | ((z & ((1 << BRICK_Z) - 1)) << (BRICK_X + BRICK_Y)));
}
#else
#define BRICKED 0
#endif

#if defined(BRICK_COPY) && BRICKED
// The C-order block src (shape voxels of CHANNELS elements) into its bricked copy dst: one
// work-item per row (y, z), read in order, written brick-wide run by brick-wide run (each
// contiguous in the copy).
#define RUN ((1 << BRICK_X) * CHANNELS)
kernel void brick_copy(global const ELEM_T *src, global ELEM_T *dst, int4 shape)
{
    int y = get_global_id(0), z = get_global_id(1);
    if (y >= shape.y || z >= shape.z)
        return;
    long4 strides = brick_strides(shape);
    global const ELEM_T *s = src + ((size_t)z * shape.y + y) * shape.x * CHANNELS;
    global ELEM_T *d = dst + brick_offset(strides, 0, y, z) * CHANNELS;
    size_t step = (size_t)strides.x * CHANNELS;
    int full = shape.x >> BRICK_X;
    for (int b = 0; b < full; ++b, s += RUN, d += step)
        for (int i = 0; i < RUN; ++i)
            d[i] = s[i];
    for (int i = 0; i < (shape.x - (full << BRICK_X)) * CHANNELS; ++i)
        d[i] = s[i];
}
#endif

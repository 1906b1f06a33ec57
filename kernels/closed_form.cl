// Closed-form inverse of a birational FFD: the OpenCL mirror of birffd_cl/closed_form.py.
//
// The coefficient block (BLOCK_SIZE = 72 floats) holds, for each parameter axis a in (s,t,u),
// six planes P, Q, A0, B0, A1, B1 of 4 floats (c, x, y, z) at offset 24*a:
//     N_a = P(x) A0(x) + Q(x) B0(x),   M_a = P(x) A1(x) + Q(x) B1(x),   param_a = N_a / (N_a + M_a)
// A planar axis has P = 1, Q = 0, so N_a = A0(x), M_a = A1(x). QUADRIC_AXIS (-1, 0, 1 or 2) names
// the one axis that needs the full quadric form; every other axis compiles to the planar form.
//
// Defines: QUADRIC_AXIS (-1, 0, 1 or 2: the axis in the full quadric form), AFFINE_MASK (bit a:
// axis a is affine, below). Shared with the host, which passes them to every build
// (birffd_cl/engine/opencl.py, shared_defines: birffd_cl/core/closed_form.py's constants;
// the fallbacks below carry the same values, tests/test_kernel_constants.py holds them
// equal): PLANES_PER_AXIS (planes per axis), BLOCK_SIZE (floats per block), PLANE_P,
// PLANE_Q, PLANE_A0, PLANE_B0, PLANE_A1, PLANE_B1 (each plane's index within its axis).

#ifndef QUADRIC_AXIS
#define QUADRIC_AXIS -1
#endif
// Bit a set: axis a is affine and the host normalised it so that N_a + M_a = n_a, the input
// size along that axis; then param_a * n_a = N_a exactly, without a division (this keeps
// voxel-aligned maps such as the identity exact in float32).
#ifndef AFFINE_MASK
#define AFFINE_MASK 0
#endif
#define IS_AFFINE(axis) ((AFFINE_MASK >> (axis)) & 1)

#ifndef PLANES_PER_AXIS
#define PLANES_PER_AXIS 6
#endif
#ifndef BLOCK_SIZE
#define BLOCK_SIZE 72
#endif
#ifndef PLANE_P
#define PLANE_P 0
#endif
#ifndef PLANE_Q
#define PLANE_Q 1
#endif
#ifndef PLANE_A0
#define PLANE_A0 2
#endif
#ifndef PLANE_B0
#define PLANE_B0 3
#endif
#ifndef PLANE_A1
#define PLANE_A1 4
#endif
#ifndef PLANE_B1
#define PLANE_B1 5
#endif
#if BLOCK_SIZE != 3 * 4 * PLANES_PER_AXIS
#error "a block is 3 axes of PLANES_PER_AXIS planes of 4 floats"
#endif

// Value of plane pl (4 floats) at (x, y, z): one point (float) or lanes (float8).
#define PLANE_AT(pl, x, y, z) ((pl)[0] + (pl)[1] * (x) + (pl)[2] * (y) + (pl)[3] * (z))

// The full form's (N_a, M_a) of the axis whose planes start at pl, at (x, y, z), for T float
// (numerators_q) or float8 (the row kernel's later chain stages).
#define FULL_FORM(T, pl, x, y, z, n, m) do { \
        T p_ = PLANE_AT((pl) + 4 * PLANE_P, x, y, z); \
        T q_ = PLANE_AT((pl) + 4 * PLANE_Q, x, y, z); \
        (n) = p_ * PLANE_AT((pl) + 4 * PLANE_A0, x, y, z) \
              + q_ * PLANE_AT((pl) + 4 * PLANE_B0, x, y, z); \
        (m) = p_ * PLANE_AT((pl) + 4 * PLANE_A1, x, y, z) \
              + q_ * PLANE_AT((pl) + 4 * PLANE_B1, x, y, z); \
    } while (0)

// (value at o, slope per unit t) of plane pl along the line o + t d: the marcher's ray
// forms (raycast_forms.cl) and a lattice's line forms (lattice_line.cl's lat_form).
inline float2 plane_along(constant const float *pl, float3 o, float3 d)
{
    return (float2)(PLANE_AT(pl, o.x, o.y, o.z), pl[1] * d.x + pl[2] * d.y + pl[3] * d.z);
}

inline float plane_value(constant const float *blk, int axis, int plane, float3 x)
{
    return PLANE_AT(blk + 4 * (PLANES_PER_AXIS * axis + plane), x.x, x.y, x.z);
}

// (N_a, M_a) of one axis at point x; quadric: the full form (a planar axis gives the same
// values in it, P = 1 and Q = B0 = B1 = 0, as later chain stages use it).
inline float2 numerators_q(constant const float *blk, int axis, float3 x, int quadric)
{
    if (!quadric)
        return (float2)(plane_value(blk, axis, PLANE_A0, x), plane_value(blk, axis, PLANE_A1, x));
    float n, m;
    FULL_FORM(float, blk + 4 * PLANES_PER_AXIS * axis, x.x, x.y, x.z, n, m);
    return (float2)(n, m);
}

inline float2 numerators(constant const float *blk, int axis, float3 x)
{
    return numerators_q(blk, axis, x, axis == QUADRIC_AXIS);
}

inline float axis_param(float2 nm)
{
    return nm.x / (nm.x + nm.y);
}

// param_a * n: the parameter in input voxels (0 and n are the two faces of the input box).
inline float scaled_param(float2 nm, int axis, float n)
{
    return IS_AFFINE(axis) ? nm.x : n * (nm.x / (nm.x + nm.y));
}

// phi^-1 at x: (s, t, u).
inline float3 inverse_map(constant const float *blk, float3 x)
{
    return (float3)(axis_param(numerators(blk, 0, x)),
                    axis_param(numerators(blk, 1, x)),
                    axis_param(numerators(blk, 2, x)));
}

// phi^-1 of a later chain stage (full form on every axis) at x, times scale n.
inline float3 stage_inverse(constant const float *blk, float3 x, float3 n)
{
    return n * (float3)(axis_param(numerators_q(blk, 0, x, 1)),
                        axis_param(numerators_q(blk, 1, x, 1)),
                        axis_param(numerators_q(blk, 2, x, 1)));
}

// Gradient of param_a = N/(N+M): (M grad N - N grad M) / (N+M)^2.
inline float3 param_gradient_q(constant const float *blk, int axis, float3 x, int quadric)
{
    constant const float *pl = blk + 4 * PLANES_PER_AXIS * axis;
    float3 ga0 = vload3(0, pl + 4 * PLANE_A0 + 1);
    float3 ga1 = vload3(0, pl + 4 * PLANE_A1 + 1);
    float a0 = plane_value(blk, axis, PLANE_A0, x);
    float a1 = plane_value(blk, axis, PLANE_A1, x);
    float n, m;
    float3 gn, gm;
    if (!quadric) {
        n = a0; m = a1; gn = ga0; gm = ga1;
    } else {
        float3 gp = vload3(0, pl + 4 * PLANE_P + 1);
        float3 gq = vload3(0, pl + 4 * PLANE_Q + 1);
        float3 gb0 = vload3(0, pl + 4 * PLANE_B0 + 1);
        float3 gb1 = vload3(0, pl + 4 * PLANE_B1 + 1);
        float p = plane_value(blk, axis, PLANE_P, x);
        float q = plane_value(blk, axis, PLANE_Q, x);
        float b0 = plane_value(blk, axis, PLANE_B0, x);
        float b1 = plane_value(blk, axis, PLANE_B1, x);
        n = p * a0 + q * b0;
        m = p * a1 + q * b1;
        gn = gp * a0 + p * ga0 + gq * b0 + q * gb0;
        gm = gp * a1 + p * ga1 + gq * b1 + q * gb1;
    }
    float d = n + m;
    return (m * gn - n * gm) / (d * d);
}

// det d(s,t,u)/d(x,y,z) at x; quadric_all: every axis in the full form (later stages).
inline float inverse_jacobian_det_q(constant const float *blk, float3 x, int quadric_all)
{
    float3 gs = param_gradient_q(blk, 0, x, quadric_all | (QUADRIC_AXIS == 0));
    float3 gt = param_gradient_q(blk, 1, x, quadric_all | (QUADRIC_AXIS == 1));
    float3 gu = param_gradient_q(blk, 2, x, quadric_all | (QUADRIC_AXIS == 2));
    return dot(gs, cross(gt, gu));
}

inline float inverse_jacobian_det(constant const float *blk, float3 x)
{
    return inverse_jacobian_det_q(blk, x, 0);
}

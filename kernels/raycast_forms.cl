// The ray marcher's stage 0 on per-ray forms: for one map at stage 0 (not a lattice, a
// deformation bound: RAY_FORMS) every plane of its closed form is affine along a ray
// p(t) = o + t d, so each is kept per ray as (value at the ray's box entry t_e, slope per
// unit t) and a sample's parameters are warp.cl's row_param at x = t - t_e: one multiply-add
// per plane and the ratio, the arithmetic of the warp's row kernel along an output row.
// Concatenated after warp.cl (axis_row, row_param, STAGE_RULE) and before raycast.cl, which
// clips with `along` and marches with ray_stage0_v; later chain stages and the index map
// stay per sample (warp.cl's chain_to_index_v). Same defines as raycast.cl (NO_DEFORM) and
// warp.cl (LATTICE0, CHAIN).

#ifndef NO_DEFORM
#define NO_DEFORM 0
#endif
#define RAY_FORMS (!NO_DEFORM && !LATTICE0)

// (value, slope) along the ray of plane pl, from the point o.
inline float2 along(constant const float *pl, float3 o, float3 d)
{
    return (float2)(PLANE_AT(pl, o.x, o.y, o.z), pl[1] * d.x + pl[2] * d.y + pl[3] * d.z);
}

typedef struct {
    axis_row axis[3];  // stage 0's planes per axis: (value at t_e, slope per unit t)
    float t_e;         // the ray parameter they start from
} ray_forms;

// The forms of stage 0's block `blk` along o + t d from t = t_e (the point e = o + t_e d).
inline void ray_forms_init(ray_forms *f, constant const float *blk, float3 e, float3 d,
                           float t_e)
{
    for (int axis = 0; axis < 3; ++axis) {
        constant const float *pl = blk + 4 * PLANES_PER_AXIS * axis;
        axis_row *r = &f->axis[axis];
        r->a0 = along(pl + 4 * PLANE_A0, e, d);
        r->a1 = along(pl + 4 * PLANE_A1, e, d);
        r->p = r->q = r->b0 = r->b1 = (float2)(0.0f);
        if (axis == QUADRIC_AXIS) {
            r->p = along(pl + 4 * PLANE_P, e, d);
            r->q = along(pl + 4 * PLANE_Q, e, d);
            r->b0 = along(pl + 4 * PLANE_B0, e, d);
            r->b1 = along(pl + 4 * PLANE_B1, e, d);
        }
    }
    f->t_e = t_e;
}

// Stage 0's parameters (scaled by n) of 8 samples at ray parameters tv, and its rule in ok.
inline void ray_stage0_v(const ray_forms *f, floatV tv, float3 n, int8 *ok, floatV *s,
                         floatV *t, floatV *u)
{
    floatV x = tv - f->t_e;
    *s = row_param(&f->axis[0], 0, x, n.x);
    *t = row_param(&f->axis[1], 1, x, n.y);
    *u = row_param(&f->axis[2], 2, x, n.z);
    int8 k = *ok;
    STAGE_RULE(k, *s, *t, *u, n);
    *ok = k;
}

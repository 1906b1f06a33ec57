// The ray marcher's per-ray forms: along a ray p(t) = o + t d every plane of one map is
// affine in t. The clip (the frame's box by slabs; with FACE_CLIP one map's faces: planes
// linear along the ray, warp.cl's clip_form, the quadric axis's quadratic, clip_quadratic),
// and stage 0 of one map (not a lattice, a deformation bound: RAY_FORMS) on the lanes: each
// plane kept per ray as (value at the ray's box entry t_e, slope per unit t), a sample's
// parameters warp.cl's row_param at x = t - t_e, one multiply-add per plane and the ratio
// (the arithmetic of the warp's row kernel along an output row; each form closed_form.cl's
// plane_along, the clip's faces from the same forms). Concatenated after warp.cl
// (axis_row, row_param, clip_form, STAGE_RULE) and before raycast.cl, which calls them;
// later chain stages and the index map stay per sample (warp.cl's chain_to_index_v). Same
// defines as raycast.cl (NO_DEFORM, FACE_CLIP) and warp.cl (LATTICE0, QUADRIC_AXIS).

#ifndef NO_DEFORM
#define NO_DEFORM 0
#endif
#ifndef FACE_CLIP
#define FACE_CLIP 0
#endif
#define RAY_FORMS (!NO_DEFORM && !LATTICE0)

// Shrink [lo, hi] to the hull of where a t^2 + b t + c >= 0 (a conservative clip: a
// quadric face cuts a ray at most twice).
inline void clip_quadratic(float a, float b, float c, float *lo, float *hi)
{
    float scale = fabs(b) + fabs(c) + 1e-30f;
    if (fabs(a) * (1.0f + fabs(*lo) + fabs(*hi)) <= 1e-6f * scale) {
        clip_form((float2)(c, b), lo, hi);
        return;
    }
    float disc = b * b - 4.0f * a * c;
    if (disc < 0.0f) {
        if (a < 0.0f)
            *lo = INFINITY;
        return;
    }
    float sq = sqrt(disc);
    float qq = -0.5f * (b + copysign(sq, b));
    float r0 = qq / a, r1 = qq != 0.0f ? c / qq : r0;
    float t0 = fmin(r0, r1), t1 = fmax(r0, r1);
    if (a < 0.0f) {
        *lo = fmax(*lo, t0);
        *hi = fmin(*hi, t1);
    } else if (*lo > t0 && *lo < t1) {
        *lo = *hi <= t1 ? INFINITY : t1;
    } else if (*hi > t0 && *hi < t1) {
        *hi = t0;
    }
}

// Clip the ray o + t d to the box [lo, hi] (slabs).
inline void clip_box(float3 o, float3 d, float3 lo, float3 hi, float *t0, float *t1)
{
    float oo[3] = {o.x, o.y, o.z}, dd[3] = {d.x, d.y, d.z};
    float ll[3] = {lo.x, lo.y, lo.z}, hh[3] = {hi.x, hi.y, hi.z};
    for (int a = 0; a < 3; ++a) {
        if (dd[a] != 0.0f) {
            float ta = (ll[a] - oo[a]) / dd[a], tb = (hh[a] - oo[a]) / dd[a];
            *t0 = fmax(*t0, fmin(ta, tb));
            *t1 = fmin(*t1, fmax(ta, tb));
        } else if (oo[a] < ll[a] || oo[a] > hh[a]) {
            *t0 = INFINITY;
        }
    }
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
        r->a0 = plane_along(pl + 4 * PLANE_A0, e, d);
        r->a1 = plane_along(pl + 4 * PLANE_A1, e, d);
        r->p = r->q = r->b0 = r->b1 = (float2)(0.0f);
        if (axis == QUADRIC_AXIS) {
            r->p = plane_along(pl + 4 * PLANE_P, e, d);
            r->q = plane_along(pl + 4 * PLANE_Q, e, d);
            r->b0 = plane_along(pl + 4 * PLANE_B0, e, d);
            r->b1 = plane_along(pl + 4 * PLANE_B1, e, d);
        }
    }
    f->t_e = t_e;
}

#if FACE_CLIP
#if !RAY_FORMS
#error "FACE_CLIP clips with stage 0's ray forms (one map: RAY_FORMS)"
#endif
// Clip [t0, t1] (parameters from the forms' t_e) to stage 0's deformed region: N_a >= 0 and
// M_a >= 0 after the host's sign per axis (the sign of N + M inside), from its ray forms.
inline void clip_faces(const ray_forms *f, float3 sign, float *t0, float *t1)
{
    float sg[3] = {sign.x, sign.y, sign.z};
    for (int axis = 0; axis < 3; ++axis) {
        const axis_row *r = &f->axis[axis];
        float2 a0 = r->a0 * sg[axis];
        float2 a1 = r->a1 * sg[axis];
        if (axis != QUADRIC_AXIS) {
            clip_form(a0, t0, t1);
            clip_form(a1, t0, t1);
            continue;
        }
        float2 p = r->p, q = r->q;
        float2 b0 = r->b0 * sg[axis];
        float2 b1 = r->b1 * sg[axis];
        clip_quadratic(p.y * a0.y + q.y * b0.y, p.x * a0.y + p.y * a0.x + q.x * b0.y + q.y * b0.x,
                       p.x * a0.x + q.x * b0.x, t0, t1);
        clip_quadratic(p.y * a1.y + q.y * b1.y, p.x * a1.y + p.y * a1.x + q.x * b1.y + q.y * b1.x,
                       p.x * a1.x + q.x * b1.x, t0, t1);
    }
}
#endif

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

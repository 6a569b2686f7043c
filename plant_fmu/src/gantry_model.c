/*
 * gantry_model.c - physics of the biaxial gantry plant, FMI-agnostic.
 * See gantry_model.h for the equations and the value references.
 */
#include <math.h>
#include "gantry_model.h"

#define GM_TWO_PI 6.283185307179586476925286766559
#define GM_EXP_ZERO_BELOW (-745.2)

GmKind gm_kind(unsigned int vr)
{
    if (vr == VR_time) return GM_KIND_TIME;
    if (vr >= VR_u_x && vr <= VR_d_y) return GM_KIND_INPUT;
    if (vr >= VR_M_x && vr <= VR_vy0) return GM_KIND_PARAMETER;
    if (vr == VR_enc_x || vr == VR_enc_y) return GM_KIND_OUTPUT_INT;
    if (vr >= VR_x && vr <= VR_acc_y) return GM_KIND_OUTPUT_REAL;
    return GM_KIND_NONE;
}

void gm_init(GantryModel *m)
{
    int i;
    for (i = 0; i < GM_N_VR; i++) m->v[i] = 0.0;
    m->v[VR_M_x] = 0.115;
    m->v[VR_M_y] = 0.5;
    m->v[VR_B_x] = 0.26;
    m->v[VR_B_y] = 0.4;
    m->v[VR_A_x] = 0.1;
    m->v[VR_A_y] = 0.15;
    m->v[VR_payload_kg] = 0.0;
    m->v[VR_force_constant] = 100.0;
    m->v[VR_stribeck_x] = 0.03;
    m->v[VR_stribeck_y] = 0.045;
    m->v[VR_stribeck_vel_x] = 0.005;
    m->v[VR_stribeck_vel_y] = 0.005;
    m->v[VR_friction_v_eps] = 1e-4;
    m->v[VR_cog_pitch] = 0.03;
    m->v[VR_cog1_x] = 0.02;
    m->v[VR_cog1_y] = 0.03;
    m->v[VR_cog2_x] = 0.006;
    m->v[VR_cog2_y] = 0.009;
    m->v[VR_cog_phase_x] = 0.0;
    m->v[VR_cog_phase_y] = 1.0;
    m->v[VR_cog2_phase_x] = 0.0;
    m->v[VR_cog2_phase_y] = 0.0;
    m->v[VR_u_max] = 10.0;
    m->v[VR_encoder_resolution] = 0.5e-6;
    m->v[VR_max_step] = 1e-5;
    m->v[VR_x0] = 0.0;
    m->v[VR_y0] = 0.0;
    m->v[VR_vx0] = 0.0;
    m->v[VR_vy0] = 0.0;
    m->time = 0.0;
    gm_reset_state(m);
}

void gm_reset_state(GantryModel *m)
{
    m->q[0] = m->v[VR_x0];
    m->q[1] = m->v[VR_y0];
    m->qd[0] = m->v[VR_vx0];
    m->qd[1] = m->v[VR_vy0];
    gm_update_outputs(m);
}

const char *gm_check_parameter(unsigned int vr, double value)
{
    if (!isfinite(value)) return "value must be finite";
    switch (vr) {
    case VR_M_x: case VR_M_y:
        if (value <= 0.0) return "mass parameter must be > 0";
        break;
    case VR_force_constant:
        if (value <= 0.0) return "force_constant must be > 0";
        break;
    case VR_payload_kg: case VR_u_max:
    case VR_stribeck_vel_x: case VR_stribeck_vel_y: case VR_friction_v_eps:
        if (value < 0.0) return "parameter must be >= 0";
        break;
    case VR_cog_pitch: case VR_encoder_resolution:
        if (value <= 0.0) return "parameter must be > 0";
        break;
    case VR_max_step:
        if (value <= 0.0 || value > GM_MAX_STEP_LIMIT)
            return "max_step must be in (0, 2e-5] s";
        break;
    default:
        break;
    }
    return NULL;
}

/* per-axis constants, evaluated once per doStep */
typedef struct {
    double inv_m, b, a, s, inv_vs, inv_veps, c1, c2, ph1, k, force; /* force = sat(u)+d [V] */
    double cd, sd;  /* cos/sin of (phi2 - 2 phi1): 2nd harmonic from the fundamental's sin/cos */
} AxisCoef;

static void axis_coef(const GantryModel *m, int ax, AxisCoef *c)
{
    const double *v = m->v;
    const double fc = v[VR_force_constant];
    const double umax = v[VR_u_max];
    double u = v[ax ? VR_u_y : VR_u_x];
    const double mass = v[ax ? VR_M_y : VR_M_x] + v[VR_payload_kg] / fc;
    const double vs = v[ax ? VR_stribeck_vel_y : VR_stribeck_vel_x];
    const double veps = v[VR_friction_v_eps];

    if (u > umax) u = umax;
    if (u < -umax) u = -umax;
    c->inv_m = 1.0 / mass;
    c->b = v[ax ? VR_B_y : VR_B_x];
    c->a = v[ax ? VR_A_y : VR_A_x];
    c->s = v[ax ? VR_stribeck_y : VR_stribeck_x];
    c->inv_vs = vs > 0.0 ? 1.0 / vs : 0.0;
    if (vs <= 0.0) c->s = 0.0;
    c->inv_veps = veps > 0.0 ? 1.0 / veps : 0.0;   /* 0 => sign() friction */
    c->c1 = v[ax ? VR_cog1_y : VR_cog1_x];
    c->c2 = v[ax ? VR_cog2_y : VR_cog2_x];
    c->ph1 = v[ax ? VR_cog_phase_y : VR_cog_phase_x];
    {
        const double delta = v[ax ? VR_cog2_phase_y : VR_cog2_phase_x] - 2.0 * c->ph1;
        c->cd = cos(delta);
        c->sd = sin(delta);
    }
    c->k = GM_TWO_PI / v[VR_cog_pitch];
    c->force = u + v[ax ? VR_d_y : VR_d_x];
}

/* acceleration of one axis at position q, velocity qd */
static double axis_acc(const AxisCoef *c, double q, double qd)
{
    double f = c->force - c->b * qd;
    if (c->a != 0.0 || c->s != 0.0) {
        double level = c->a;
        double sm;
        if (c->s != 0.0) {
            /* exp(x) rounds to +0 below ln(2^-1075) = -745.133...: the same 0 without libm's
             * underflow path (errno, a slow call), which fast axes would take at every stage */
            const double r = qd * c->inv_vs, x = -r * r;
            level += c->s * (x < GM_EXP_ZERO_BELOW ? 0.0 : exp(x));
        }
        if (c->inv_veps > 0.0) sm = tanh(qd * c->inv_veps);
        else sm = (qd > 0.0) ? 1.0 : ((qd < 0.0) ? -1.0 : 0.0);
        f -= level * sm;
    }
    if (c->c1 != 0.0 || c->c2 != 0.0) {
        /* cog = C1 sin(th) + C2 sin(2 th + delta), th = k q + phi1, delta = phi2 - 2 phi1
         * (= C1 sin(k q + phi1) + C2 sin(2 k q + phi2)); one sin/cos pair per call */
        const double th = c->k * q + c->ph1;
        const double sn = sin(th), cs = cos(th);
        const double s2 = 2.0 * sn * cs, c2 = (cs - sn) * (cs + sn);
        f -= c->c1 * sn + c->c2 * (s2 * c->cd + c2 * c->sd);
    }
    return f * c->inv_m;
}

long gm_step(GantryModel *m, double dt)
{
    AxisCoef c[2];
    long n, i;
    int ax;
    double h;

    if (!(dt > 0.0)) return 0;
    n = (long)ceil(dt / m->v[VR_max_step] - 1e-9);
    if (n < 1) n = 1;
    h = dt / (double)n;
    axis_coef(m, 0, &c[0]);
    axis_coef(m, 1, &c[1]);

    for (ax = 0; ax < 2; ax++) {
        double q = m->q[ax], qd = m->qd[ax];
        const AxisCoef *cc = &c[ax];
        for (i = 0; i < n; i++) {
            const double k1q = qd;
            const double k1v = axis_acc(cc, q, qd);
            const double k2q = qd + 0.5 * h * k1v;
            const double k2v = axis_acc(cc, q + 0.5 * h * k1q, k2q);
            const double k3q = qd + 0.5 * h * k2v;
            const double k3v = axis_acc(cc, q + 0.5 * h * k2q, k3q);
            const double k4q = qd + h * k3v;
            const double k4v = axis_acc(cc, q + h * k3q, k4q);
            q += h / 6.0 * (k1q + 2.0 * k2q + 2.0 * k3q + k4q);
            qd += h / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v);
        }
        m->q[ax] = q;
        m->qd[ax] = qd;
    }
    return n;
}

void gm_update_outputs(GantryModel *m)
{
    AxisCoef c[2];
    double umax = m->v[VR_u_max];
    double u;
    int ax;
    axis_coef(m, 0, &c[0]);
    axis_coef(m, 1, &c[1]);
    m->v[VR_x] = m->q[0];
    m->v[VR_y] = m->q[1];
    m->v[VR_vx] = m->qd[0];
    m->v[VR_vy] = m->qd[1];
    for (ax = 0; ax < 2; ax++) {
        u = m->v[ax ? VR_u_y : VR_u_x];
        if (u > umax) u = umax;
        if (u < -umax) u = -umax;
        m->v[ax ? VR_force_y : VR_force_x] = m->v[VR_force_constant] * u;
        m->v[ax ? VR_acc_y : VR_acc_x] = axis_acc(&c[ax], m->q[ax], m->qd[ax]);
    }
}

int32_t gm_encoder(const GantryModel *m, int axis)
{
    const double c = floor(m->q[axis] / m->v[VR_encoder_resolution] + 0.5);
    if (c > 2147483647.0) return INT32_MAX;
    if (c < -2147483648.0) return INT32_MIN;
    return (int32_t)c;
}

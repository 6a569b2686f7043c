/*
 * gantry_model.h - biaxial precision gantry plant (Hu, Yao & Wang 2010, eq. (5)),
 * FMI-agnostic.  Per axis i in {x, y} (x carriage mounted on top of y), in volts:
 *
 *   M_i_eff qdd_i + B_i qd_i + F_i(qd_i) + cog_i(q_i) = sat(u_i) + d_i
 *
 * The value references below are the single C-side truth for both FMI wrappers.
 * plant_fmu/build.py holds the matching Python table (VARIABLES); a test checks
 * that both agree.  Keep them in sync by hand.
 */
#ifndef GANTRY_MODEL_H
#define GANTRY_MODEL_H

#include <stddef.h>
#include <stdint.h>

/* ---- value references (BEGIN VR TABLE: parsed by tests/test_fmu.py) ---- */
#define VR_time                 0
/* inputs */
#define VR_u_x                  1
#define VR_u_y                  2
#define VR_d_x                  3
#define VR_d_y                  4
/* parameters (tunable) */
#define VR_M_x                 10
#define VR_M_y                 11
#define VR_B_x                 12
#define VR_B_y                 13
#define VR_A_x                 14
#define VR_A_y                 15
#define VR_payload_kg          16
#define VR_force_constant      17
#define VR_stribeck_x          18
#define VR_stribeck_y          19
#define VR_stribeck_vel_x      20
#define VR_stribeck_vel_y      21
#define VR_friction_v_eps      22
#define VR_cog_pitch           23
#define VR_cog1_x              24
#define VR_cog1_y              25
#define VR_cog2_x              26
#define VR_cog2_y              27
#define VR_cog_phase_x         28
#define VR_cog_phase_y         29
#define VR_cog2_phase_x        30
#define VR_cog2_phase_y        31
#define VR_u_max               32
#define VR_encoder_resolution  33
#define VR_max_step            34
#define VR_x0                  35
#define VR_y0                  36
#define VR_vx0                 37
#define VR_vy0                 38
/* outputs */
#define VR_enc_x               50
#define VR_enc_y               51
#define VR_x                   52
#define VR_y                   53
#define VR_vx                  54
#define VR_vy                  55
#define VR_force_x             56
#define VR_force_y             57
#define VR_acc_x               58
#define VR_acc_y               59
/* ---- END VR TABLE ---- */

#define GM_N_VR                60     /* size of the value array (max VR + 1) */
#define GM_MAX_STEP_LIMIT      2e-5   /* max_step must be in (0, 20 us] */

/* kind of a value reference */
typedef enum {
    GM_KIND_NONE = 0,   /* unused VR number */
    GM_KIND_TIME,
    GM_KIND_INPUT,
    GM_KIND_PARAMETER,
    GM_KIND_OUTPUT_REAL,
    GM_KIND_OUTPUT_INT
} GmKind;

typedef struct {
    /* every Real variable (time, inputs, parameters, real outputs) indexed by VR */
    double v[GM_N_VR];
    /* continuous state */
    double q[2];   /* x, y  [m] */
    double qd[2];  /* vx, vy [m/s] */
    double time;
} GantryModel;

GmKind gm_kind(unsigned int vr);

/* set defaults (parameter set 1) and reset the state to x0/y0/vx0/vy0 */
void gm_init(GantryModel *m);

/* state := initial-value parameters */
void gm_reset_state(GantryModel *m);

/* check a parameter value; returns NULL if acceptable, else a static message */
const char *gm_check_parameter(unsigned int vr, double value);

/* Advance the state by dt with classic RK4 at h = dt / ceil(dt/max_step).
 * Returns the number of substeps taken (0 if dt <= 0). */
long gm_step(GantryModel *m, double dt);

/* refresh the real outputs (x, y, vx, vy, force_*, acc_*) in m->v */
void gm_update_outputs(GantryModel *m);

/* encoder count of axis (0 = x, 1 = y): floor(q / res + 0.5) */
int32_t gm_encoder(const GantryModel *m, int axis);

#endif /* GANTRY_MODEL_H */

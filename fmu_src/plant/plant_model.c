/* The RLED plant FMU's model: eqs. (1)-(2) through the CasADi-generated code of fmu_src/model/rled.py,
 * integrated by fixed-step RK4 with inputs held over the communication step, or u_P a polynomial
 * over it when input derivatives are set (orders 1-2; a strong-coupling master's ramp). The FMI glue is in
 * fmi2_api.c and fmu_instance.c; this file only knows the plant. */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#ifndef M_PI
#define M_PI 3.14159265358979323846
#endif

#include "casadi_work.h"
#include "plant_params.h"
#include "rled_gen.h"
#include "rled_params.h"
#include "rled_plant_vars.h"

/* One doStep (fmi2DoStep, fmi3DoStep) may take at most this many RK4 sub-steps (about seconds of CPU). */
#define MAX_SUBSTEPS 10000000.0
/* RK4 is stable for |lambda h| < 2.78. With the inputs held, each motor's armature and its joint
 * form lambda^2 + (R/L) lambda + K_e K_PN / (L m) = 0 (m >= rho_Pm, the least eigenvalue of M_P
 * over q), so |lambda| <= max(R/L, sqrt(K_e K_PN / (L rho_Pm))): a sub-step never exceeds this
 * fraction of 1/|lambda| whatever h_max says (accuracy, not only stability: RK4's local error is
 * about (lambda h)^5 / 120, 1e-7 of the mode at 0.1). For the paper's arm R/L binds (385 /s
 * against 121 /s): 2.6e-4 s. */
#define RK4_STEP_PER_TAU 0.1
/* q2 points of the sweep for M_P (it depends on q2 only) */
#define MASS_SWEEP 720
/* How often the sub-step loop looks for a non-finite state, so a blow-up stops early. */
#define FINITE_CHECK_EVERY 1000
/* A state beyond these is a divergence, not a motion of this arm. */
#define RUNAWAY_Q_DOT 1e5  /* rad/s */
#define RUNAWAY_I 1e7      /* A */

/* x = [q (2), q_dot (2), I_P (2), k, the input derivatives of u_P for the next step: order 1 (2),
 * order 2 (2)]: k counts the steps taken since initialisation, the index of the communication
 * point that the current noise is drawn for; the derivatives hold for one step. Both are part of
 * the FMU state, so a rollback draws the same noise again and a master that saves a state after
 * setting derivatives steps the same polynomial after a restore */
#define U_POLY_ORDER 2
enum { X_Q = 0, X_QD = 2, X_I = 4, X_K = RLED_N_X, X_DU = RLED_N_X + 1, N_X = RLED_N_X + 1 + 2 * U_POLY_ORDER };

typedef struct {
    cas_work cw;
    plant_params pp;
} plant_work;

static int alloc_work(fmu_instance *inst) {
    static const cas_work_fn fns[] = {rled_rk4_work, rled_rk4_poly_work, rled_hold_work, rled_mass_work};
    plant_work *pw = (plant_work *)calloc(1, sizeof *pw);
    if (pw == NULL) return -1;
    inst->work = pw;
    if (plant_params_map(inst, &pw->pp, "") != 0) return -1;
    return cas_work_alloc(&pw->cw, fns, sizeof fns / sizeof fns[0]);
}

static void free_work(fmu_instance *inst) {
    plant_work *pw = (plant_work *)inst->work;
    if (pw == NULL) return;
    cas_work_free(&pw->cw);
    free(pw);
    inst->work = NULL;
}

static plant_work *load_params(fmu_instance *inst) {
    plant_work *pw = (plant_work *)inst->work;
    plant_params_load(inst, &pw->pp);
    return pw;
}

/* The least eigenvalue of M_P over a sweep of q2 (M_P depends on q2 only); *bad_q2 the first q2
 * where M_P is not positive definite (the return value is then <= 0). */
static double mass_min_eig(plant_work *pw, double *bad_q2) {
    double lo = INFINITY;
    for (int k = 0; k < MASS_SWEEP; k++) {
        double q[2] = {0.0, 2.0 * M_PI * k / MASS_SWEEP}, M[4];
        const double *in[2] = {q, pw->pp.p};
        double *out[1] = {M};
        cas_call(&pw->cw, rled_mass, in, 2, out, 1);
        if (!(M[0] > 0.0) || !(M[0] * M[3] - M[1] * M[2] > 0.0)) {
            *bad_q2 = q[1];
            return 0.0;
        }
        const double mean = 0.5 * (M[0] + M[3]), half = 0.5 * (M[0] - M[3]);
        lo = fmin(lo, mean - sqrt(half * half + M[1] * M[2]));
    }
    return lo;
}

/* A parameter that the table declares as a real but that counts something. */
static int is_integer(fmu_instance *inst, unsigned vr) {
    const double v = inst->r[vr];
    if (floor(v) == v) return 1;
    fmu_log(inst, FMU_LOGSTATUSERROR, FMU_ERROR, "%s = %.17g must be an integer", inst->model->vars[vr].name, v);
    return 0;
}

/* M_P must be positive definite for every q: the sweep checks it. */
static int check_parameters(fmu_instance *inst) {
    double bad_q2 = 0.0;
    if (!is_integer(inst, VR_encoder_bits) || !is_integer(inst, VR_noise_seed)) return -1;
    if (!(mass_min_eig(load_params(inst), &bad_q2) > 0.0)) {
        fmu_log(inst, FMU_LOGSTATUSERROR, FMU_ERROR,
                "the parameters give an inertia matrix M_P that is not positive definite at q2 = %g rad"
                " (check m1, m2, I1, I2, J)", bad_q2);
        return -1;
    }
    return 0;
}

/* h_substep: min(h_max, RK4_STEP_PER_TAU / the fastest held-input rate), see RK4_STEP_PER_TAU */
static int substep_bound(fmu_instance *inst, plant_work *pw) {
    const double *r = inst->r;
    double bad_q2 = 0.0, rate = 0.0;
    const double rho_Pm = mass_min_eig(pw, &bad_q2);
    for (int i = 0; i < 2; i++) {
        const double L = r[VR_L_1 + i], R = r[VR_R_1 + i], KK = r[VR_K_e_1 + i] * r[VR_K_PN_1 + i];
        rate = fmax(rate, fmax(R / L, sqrt(KK / (L * rho_Pm))));
    }
    inst->r[VR_h_substep] = fmin(r[VR_h_max], RK4_STEP_PER_TAU / rate);
    if (!(inst->r[VR_h_substep] > 0.0)) {
        fmu_log(inst, FMU_LOGSTATUSERROR, FMU_ERROR, "the RK4 sub-step bound is %g s (M_P's least eigenvalue %g)",
                inst->r[VR_h_substep], rho_Pm);
        return -1;
    }
    return 0;
}

/* At rest at q0, held by u_hold: q_dot = 0, K_PN I_P(0) = g_P(q0). */
static int init_state(fmu_instance *inst) {
    plant_work *pw = load_params(inst);
    double q0[2] = {inst->r[VR_q0_1], inst->r[VR_q0_2]}, I0[2], uh[2];
    const double *in[2] = {q0, pw->pp.p};
    double *out[2] = {I0, uh};
    cas_call(&pw->cw, rled_hold, in, 2, out, 2);
    if (!fmu_all_finite(inst, I0, 2, "holding current I_P(0)")) return -1;
    if (!fmu_all_finite(inst, uh, 2, "holding voltage u_hold")) return -1;
    inst->x[X_Q] = q0[0];
    inst->x[X_Q + 1] = q0[1];
    inst->x[X_QD] = inst->x[X_QD + 1] = 0.0;
    inst->x[X_I] = I0[0];
    inst->x[X_I + 1] = I0[1];
    for (int j = X_DU; j < N_X; j++) inst->x[j] = 0.0;
    inst->r[VR_u_hold_1] = uh[0];
    inst->r[VR_u_hold_2] = uh[1];
    inst->x[X_K] = 0.0;
    return substep_bound(inst, pw);
}

/* The voltage the armature sees: the amplifier saturates at +-u_max (0: no limit). */
static double applied_voltage(const fmu_instance *inst, int i) {
    const double u = inst->r[VR_u_P_1 + i], u_max = inst->r[VR_u_max];
    return u_max > 0.0 ? fmin(fmax(u, -u_max), u_max) : u;
}

/* The encoder: q rounded to the nearest of 2^encoder_bits counts per turn (0: ideal). */
static double encoder(const fmu_instance *inst, double q) {
    const double bits = inst->r[VR_encoder_bits];
    if (bits == 0.0) return q;
    const double dq = ldexp(2.0 * M_PI, -(int)bits);
    return dq * floor(q / dq + 0.5);
}

/* splitmix64's finaliser: a bijective 64-bit mix (Steele, Lea, Flood 2014). */
static uint64_t mix64(uint64_t z) {
    z += UINT64_C(0x9E3779B97F4A7C15);
    z = (z ^ (z >> 30)) * UINT64_C(0xBF58476D1CE4E5B9);
    z = (z ^ (z >> 27)) * UINT64_C(0x94D049BB133111EB);
    return z ^ (z >> 31);
}

/* A standard normal value that is a pure function of (seed, channel, k): counter-based, so no
 * generator state exists to save or to go out of step on a rollback. Box-Muller on two uniforms
 * hashed from the key; u1 in (0, 1] keeps the logarithm finite. */
static double gauss_at(uint64_t seed, uint64_t channel, uint64_t k) {
    const uint64_t key = mix64(mix64(mix64(seed) ^ channel) ^ k);
    const double u1 = (double)((mix64(key ^ 1u) >> 11) + 1u) * 0x1.0p-53;
    const double u2 = (double)(mix64(key ^ 2u) >> 11) * 0x1.0p-53;
    return sqrt(-2.0 * log(u1)) * cos(2.0 * M_PI * u2);
}

/* The current sensor: I_P plus Gaussian noise drawn for this communication point (0: ideal). */
static double current_sensor(const fmu_instance *inst, int i) {
    const double sigma = inst->r[VR_current_noise], I = inst->x[X_I + i];
    if (sigma == 0.0) return I;
    return I + sigma * gauss_at((uint64_t)inst->r[VR_noise_seed], (uint64_t)i, (uint64_t)inst->x[X_K]);
}

static int calc_outputs(fmu_instance *inst) {
    inst->r[VR_q_1] = inst->x[X_Q];
    inst->r[VR_q_2] = inst->x[X_Q + 1];
    inst->r[VR_q_dot_1] = inst->x[X_QD];
    inst->r[VR_q_dot_2] = inst->x[X_QD + 1];
    inst->r[VR_I_P_1] = inst->x[X_I];
    inst->r[VR_I_P_2] = inst->x[X_I + 1];
    for (int i = 0; i < 2; i++) {
        inst->r[VR_u_applied_1 + i] = applied_voltage(inst, i);
        inst->r[VR_q_m_1 + i] = encoder(inst, inst->x[X_Q + i]);
        inst->r[VR_I_m_1 + i] = current_sensor(inst, i);
    }
    return 0;
}

_Static_assert(VR_u_P_2 == VR_u_P_1 + 1 && VR_u_applied_2 == VR_u_applied_1 + 1 && VR_q_m_2 == VR_q_m_1 + 1 &&
                   VR_I_m_2 == VR_I_m_1 + 1, "u_P[i], u_applied[i], q_m[i], I_m[i] have contiguous value references");
/* input derivatives of u_P[i], orders 1..2, for the next step (fmi2SetRealInputDerivatives;
 * FMI 3.0: the derivative inputs der_k_u_P[i], passed on by the core before each step) */
static int set_input_derivative(fmu_instance *inst, unsigned vr, int order, double value, int apply) {
    if (vr != VR_u_P_1 && vr != VR_u_P_2) {
        fmu_log(inst, FMU_LOGSTATUSERROR, FMU_ERROR, "%s: %s takes no derivatives (only u_P[i] does)",
                fmu_function(inst), inst->model->vars[vr].name);
        return -1;
    }
    if (order < 1 || order > U_POLY_ORDER) {
        fmu_log(inst, FMU_LOGSTATUSERROR, FMU_ERROR, "%s: order %d of %s refused (1 to %d)", fmu_function(inst),
                order, inst->model->vars[vr].name, U_POLY_ORDER);
        return -1;
    }
    if (value != 0.0 && inst->r[VR_u_max] > 0.0) {
        /* the clamp would cut the polynomial inside the step, which the RK4 stages cannot follow */
        fmu_log(inst, FMU_LOGSTATUSERROR, FMU_ERROR,
                "%s: derivatives of %s are refused with a voltage limit (u_max = %g V): hold u_P over the step",
                fmu_function(inst), inst->model->vars[vr].name, inst->r[VR_u_max]);
        return -1;
    }
    if (apply) inst->x[X_DU + 2 * (order - 1) + (int)(vr - VR_u_P_1)] = value;
    return 0;
}

static int do_step(fmu_instance *inst, double t, double h) {
    plant_work *pw = load_params(inst);
    const double h_max = inst->r[VR_h_substep];
    const double n_real = ceil(h / h_max);
    const double u[2] = {applied_voltage(inst, 0), applied_voltage(inst, 1)};
    const double tau[2] = {inst->r[VR_tau_dist_1], inst->r[VR_tau_dist_2]};
    const double *d1 = &inst->x[X_DU], *d2 = &inst->x[X_DU + 2];
    /* zero derivatives take the held-input code: bit for bit the step without them */
    const int poly = d1[0] != 0.0 || d1[1] != 0.0 || d2[0] != 0.0 || d2[1] != 0.0;
    double x[RLED_N_X], xn[RLED_N_X], dt; /* the arm's state, without the step count */
    long n;
    if (n_real > MAX_SUBSTEPS) {
        fmu_log(inst, FMU_LOGSTATUSERROR, FMU_ERROR,
                "%s: a step of %g s needs %.0f RK4 sub-steps of at most h_substep = %g s; the limit is"
                " %.0f per call: use shorter communication steps or a larger h_max", fmu_function(inst), h, n_real,
                h_max, MAX_SUBSTEPS);
        return FMU_STEP_REFUSED;
    }
    n = n_real < 1.0 ? 1 : (long)n_real;
    dt = h / (double)n;
    memcpy(x, inst->x, sizeof x);
    for (long k = 0; k < n; k++) {
        double *out[1] = {xn};
        if (poly) {
            const double s = (double)k * dt; /* the sub-step's start, from t */
            const double *in[8] = {x, u, d1, d2, tau, pw->pp.p, &s, &dt};
            cas_call(&pw->cw, rled_rk4_poly, in, 8, out, 1);
        } else {
            const double *in[5] = {x, u, tau, pw->pp.p, &dt};
            cas_call(&pw->cw, rled_rk4, in, 5, out, 1);
        }
        memcpy(x, xn, sizeof x);
        if ((k + 1) % FINITE_CHECK_EVERY == 0 || k + 1 == n) {
            for (int i = 0; i < RLED_N_X; i++) {
                if (!isfinite(x[i])) {
                    fmu_log(inst, FMU_LOGSTATUSERROR, FMU_ERROR,
                            "%s: the state became non-finite in [%g, %g]; the step is refused",
                            fmu_function(inst), t, t + h);
                    return -1;
                }
            }
        }
    }
    if (fabs(x[X_QD]) > RUNAWAY_Q_DOT || fabs(x[X_QD + 1]) > RUNAWAY_Q_DOT || fabs(x[X_I]) > RUNAWAY_I ||
        fabs(x[X_I + 1]) > RUNAWAY_I) {
        fmu_log(inst, FMU_LOGSTATUSERROR, FMU_ERROR,
                "%s: the state diverges at t = %g (q_dot = [%g, %g] rad/s, I_P = [%g, %g] A);"
                " the step is refused", fmu_function(inst), t + h, x[X_QD], x[X_QD + 1], x[X_I], x[X_I + 1]);
        return -1;
    }
    memcpy(inst->x, x, sizeof x);
    inst->x[X_K] += 1.0;
    /* derivatives hold for one step: the next one starts from held inputs unless set again */
    for (int j = X_DU; j < N_X; j++) inst->x[j] = 0.0;
    return 0;
}

const fmu_model_t FMU_MODEL = {
    MODEL_IDENTIFIER_STR, MODEL_GUID, N_VARS, MODEL_VARS, N_X,
    alloc_work, free_work, check_parameters, init_state, calc_outputs, do_step, set_input_derivative,
    N_DERIVATIVE_INPUTS, MODEL_DERIVATIVE_INPUTS,
};

/* The controller FMU's model: Theorem 1's controller (oya_eqs.c) around the nominal plant model
 * (the CasADi-generated code of fmu_src/model/rled.py, evaluated with the *_hat parameters). The FMI
 * glue is in fmi2_api.c and fmu_instance.c. */
#include <float.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "casadi_work.h"
#include "plant_params.h"
#include "oya_controller_vars.h"
#include "oya_eqs.h"
#include "rled_gen.h"
#include "rled_params.h"

#ifndef M_PI
#define M_PI 3.14159265358979323846
#endif

/* x = [w (2), q_tilde at the end of the last step (2), integral of s_hat (2),
 *      latched q(0) (2), latched I_P(0) (2), g_P_hat(q(0)) (2),
 *      input derivatives for the next step: d^k q[i] / dt^k at X_DQ + 3 i + k - 1 (6),
 *      and of q_d at X_DQD (6),
 *      the output held over the current step with delay_samples = 1 (2),
 *      1 once the step-size warning was given (1)] -- the derivatives are part of the FMU
 *      state, so a master that rolls a step back finds them as they were. */
enum { X_W = 0, X_QT = 2, X_INT = 4, X_Q0 = 6, X_I0 = 8, X_GP0 = 10, X_DQ = 12, X_DQD = 18, X_UDEL = 24,
       X_WARNED = 26, N_X = 27 };

/* rho_Pm_hat: the q2 sweep and the golden-section refinement (M_P depends on q2 only) */
#define RHO_SWEEP 720
#define RHO_GOLDEN_ITERS 80

typedef struct {
    cas_work cw;
    plant_params pp; /* the nominal values: the *_hat parameters */
} ctrl_work;

static int alloc_work(fmu_instance *inst) {
    static const cas_work_fn fns[] = {rled_mass_work, rled_gravity_work};
    ctrl_work *cw = (ctrl_work *)calloc(1, sizeof *cw);
    if (cw == NULL) return -1;
    inst->work = cw;
    if (plant_params_map(inst, &cw->pp, "_hat") != 0) return -1;
    return cas_work_alloc(&cw->cw, fns, sizeof fns / sizeof fns[0]);
}

static void free_work(fmu_instance *inst) {
    ctrl_work *cw = (ctrl_work *)inst->work;
    if (cw == NULL) return;
    cas_work_free(&cw->cw);
    free(cw);
    inst->work = NULL;
}

static ctrl_work *load_params(fmu_instance *inst) {
    ctrl_work *cw = (ctrl_work *)inst->work;
    plant_params_load(inst, &cw->pp);
    return cw;
}

static void nominal_gravity(ctrl_work *cw, const double q[2], double gP[2]) {
    const double *in[2] = {q, cw->pp.p};
    double *out[1] = {gP};
    cas_call(&cw->cw, rled_gravity, in, 2, out, 1);
}

static double lambda_min(ctrl_work *cw, double q2) {
    const double q[2] = {0.0, q2};
    double M[4];
    const double *in[2] = {q, cw->pp.p};
    double *out[1] = {M};
    cas_call(&cw->cw, rled_mass, in, 2, out, 1);
    /* smallest eigenvalue of the symmetric 2x2 M_P_hat */
    return 0.5 * (M[0] + M[3]) - hypot(0.5 * (M[0] - M[3]), M[1]);
}

/* rho_Pm_hat = min over q of lambda_min(M_P_hat(q)): sweep q2 over one turn, then refine the
 * best bracket by golden section to |dq2| < 1e-12 rad; lambda_min is smooth in q2, so the
 * result is exact to round-off. */
static double nominal_rho_Pm(ctrl_work *cw) {
    const double dq = 2.0 * M_PI / RHO_SWEEP, gr = 0.5 * (sqrt(5.0) - 1.0);
    int best = 0;
    double best_val = lambda_min(cw, 0.0);
    for (int k = 1; k < RHO_SWEEP; k++) {
        double v = lambda_min(cw, k * dq);
        if (v < best_val) {
            best_val = v;
            best = k;
        }
    }
    double a = (best - 1) * dq, b = (best + 1) * dq;
    double c = b - gr * (b - a), d = a + gr * (b - a);
    double fc = lambda_min(cw, c), fd = lambda_min(cw, d);
    for (int it = 0; it < RHO_GOLDEN_ITERS && b - a > 1e-12; it++) {
        if (fc < fd) {
            b = d; d = c; fd = fc;
            c = b - gr * (b - a); fc = lambda_min(cw, c);
        } else {
            a = c; c = d; fc = fd;
            d = a + gr * (b - a); fd = lambda_min(cw, d);
        }
    }
    return fmin(best_val, fmin(fc, fd));
}

static double rho_l_used(const fmu_instance *inst) {
    const double *r = inst->r;
    /* rho_l bounds ||L||; by default the nominal ||L_hat|| (L diagonal: its largest entry) */
    return r[VR_rho_l] > 0.0 ? r[VR_rho_l] : fmax(r[VR_L_hat_1], r[VR_L_hat_2]);
}

_Static_assert(VR_Gamma_I_2 == VR_Gamma_I_1 + 1 && VR_K_e_hat_2 == VR_K_e_hat_1 + 1 && VR_u_bar_2 == VR_u_bar_1 + 1,
               "Gamma_I[i], K_e_hat[i], u_bar[i] have contiguous value references");

/* The law from the calculated parameters that compute_design stored with oya_law_init (so
 * every step does not redo its divisions; the values are the same bits). */
static void make_law(const fmu_instance *inst, oya_law *law) {
    const double *r = inst->r;
    law->beta = r[VR_beta];
    law->k.gamma_s = r[VR_gamma_s];
    law->k.gamma_e = r[VR_gamma_e];
    law->k.gamma_I = r[VR_gamma_I];
    law->rho_Pm_hat = r[VR_rho_Pm_hat];
    for (int i = 0; i < OYA_N; i++) {
        law->Gamma_I[i] = r[VR_Gamma_I_1 + i];
        law->Ke_hat[i] = r[VR_K_e_hat_1 + i];
        law->u_bar[i] = r[VR_u_bar_1 + i];
    }
}

/* The sampled current loop: the plant's armature L I' = -R I + u under the held feedback
 * -gamma_I I_k gives I_(k+1) = a I_k, a = e^(-R h/L) - (gamma_I/R)(1 - e^(-R h/L)), stable while
 * a > -1, i.e. h < (L/R) ln((gamma_I + R)/(gamma_I - R)) (no limit when gamma_I <= R). A delay of
 * one sample makes it I_(k+1) = e I_k - b I_(k-1), whose limit is about half: halved here.
 * DBL_MAX (not inf: every value of an FMU state is finite) when no motor has a limit. */
static double step_limit(const fmu_instance *inst, double gamma_I) {
    const double *r = inst->r;
    double h = DBL_MAX;
    for (int i = 0; i < 2; i++) {
        const double L = r[VR_L_hat_1 + i], R = r[VR_R_hat_1 + i];
        if (gamma_I > R) h = fmin(h, (L / R) * log((gamma_I + R) / (gamma_I - R)));
    }
    return r[VR_delay_samples] == 1.0 && h < DBL_MAX ? 0.5 * h : h;
}

/* Derived quantities, stored as calculated parameters (and so saved with the FMU state). */
static int compute_design(fmu_instance *inst) {
    double *r = inst->r;
    ctrl_work *cw = load_params(inst);
    const double gs[4] = {r[VR_gamma_s1], r[VR_gamma_s2], r[VR_gamma_s3], r[VR_gamma_s4]};
    const double ge[5] = {r[VR_gamma_e1], r[VR_gamma_e2], r[VR_gamma_e3], r[VR_gamma_e4], r[VR_gamma_e5]};
    const double gI[5] = {r[VR_gamma_I1], r[VR_gamma_I2], r[VR_gamma_I3], r[VR_gamma_I4], r[VR_gamma_I5]};
    oya_gains k = oya_gains_29(r[VR_beta], r[VR_gamma_0], gs, ge, gI, rho_l_used(inst));
    double rho = nominal_rho_Pm(cw);
    if (!(rho > 0.0) || !isfinite(rho)) {
        fmu_log(inst, FMU_LOGSTATUSERROR, FMU_ERROR,
                "the nominal parameters give an inertia matrix M_P_hat that is not positive definite"
                " (rho_Pm_hat = %g): check m1_hat, m2_hat, I1_hat, I2_hat, J_hat", rho);
        return -1;
    }
    const double gains[3] = {k.gamma_s, k.gamma_e, k.gamma_I};
    if (!fmu_all_finite(inst, gains, 3, "gains (29) gamma_s, gamma_e, gamma_I")) return -1;
    const double R_hat[2] = {r[VR_R_hat_1], r[VR_R_hat_2]};
    const double K_hat[2] = {r[VR_K_PN_hat_1], r[VR_K_PN_hat_2]};
    const double Ke_hat[2] = {r[VR_K_e_hat_1], r[VR_K_e_hat_2]};
    const double u_bar[2] = {r[VR_u_bar_1], r[VR_u_bar_2]};
    oya_law law;
    oya_law_init(&law, r[VR_beta], k, rho, R_hat, K_hat, Ke_hat, u_bar);
    if (!fmu_all_finite(inst, law.Gamma_I, 2, "Gamma_I of (30) (check K_PN_hat, R_hat and the gains)")) return -1;
    /* store only a finite design: a refused one leaves the calculated parameters as they were,
     * so that every FMU state taken afterwards is one that fmi2SetFMUstate accepts */
    r[VR_gamma_s] = k.gamma_s;
    r[VR_gamma_e] = k.gamma_e;
    r[VR_gamma_I] = k.gamma_I;
    r[VR_rho_Pm_hat] = rho;
    r[VR_Gamma_I_1] = law.Gamma_I[0];
    r[VR_Gamma_I_2] = law.Gamma_I[1];
    r[VR_h_lim_hat] = step_limit(inst, k.gamma_I);
    return 0;
}

static int check_parameters(fmu_instance *inst) {
    const double beta = inst->r[VR_beta], g0 = inst->r[VR_gamma_0];
    const unsigned flags[2] = {VR_delay_samples, VR_strict_step};
    for (int j = 0; j < 2; j++)
        if (inst->r[flags[j]] != 0.0 && inst->r[flags[j]] != 1.0) {
            fmu_log(inst, FMU_LOGSTATUSERROR, FMU_ERROR, "%s = %.17g must be 0 or 1", inst->model->vars[flags[j]].name,
                    inst->r[flags[j]]);
            return -1;
        }
    /* (39): outside it the paper's stability guarantee does not hold, but the law still runs */
    if (!(beta >= 2.0) || !(beta > sqrt(5.0 / g0)))
        fmu_log(inst, FMU_LOGSTATUSWARNING, FMU_WARNING,
                "beta = %g violates (39) (beta >= 2 and beta > sqrt(5 / gamma_0) = %g): Theorem 2's"
                " guarantee does not hold", beta, sqrt(5.0 / g0));
    return 0;
}

/* Latch q(0), I_P(0) and q_tilde(0) from the inputs (initialisation mode). */
static int init_state(fmu_instance *inst) {
    const double *r = inst->r;
    double *x = inst->x;
    ctrl_work *cw;
    if (compute_design(inst) != 0) return -1;
    cw = (ctrl_work *)inst->work; /* parameters loaded by compute_design */
    for (int i = 0; i < 2; i++) {
        x[X_Q0 + i] = r[VR_q_1 + i];
        x[X_I0 + i] = r[VR_I_P_1 + i];
        x[X_QT + i] = r[VR_q_1 + i] - r[VR_q_d_1 + i];
        x[X_W + i] = 0.0; /* s_e(0) = -(gamma_e + 1)/beta q_tilde(0), (15) */
        x[X_INT + i] = 0.0;
        x[X_UDEL + i] = r[VR_u_bar_1 + i]; /* delay_samples = 1: u_bar until the first sample is computed */
    }
    x[X_WARNED] = 0.0;
    nominal_gravity(cw, &x[X_Q0], &x[X_GP0]);
    return 0;
}

static void q_tilde(const fmu_instance *inst, double qt[2]) {
    for (int i = 0; i < 2; i++) qt[i] = inst->r[VR_q_1 + i] - inst->r[VR_q_d_1 + i];
}

/* The command (30) from the inputs now, before the output limit; s_hat as the observer sees it. */
static void command(fmu_instance *inst, const oya_law *law, double u_P[2], double s_hat[2]) {
    const double *r = inst->r, *x = inst->x;
    ctrl_work *cw = load_params(inst);
    double qt[2], w[2], gP[2], dg[2], I[2];
    const double q[2] = {r[VR_q_1], r[VR_q_2]};
    const double qdd[2] = {r[VR_q_d_dot_1], r[VR_q_d_dot_2]};
    q_tilde(inst, qt);
    oya_observer_at(law, &x[X_W], &x[X_QT], qt, w, s_hat);
    nominal_gravity(cw, q, gP);
    for (int i = 0; i < 2; i++) {
        dg[i] = gP[i] - x[X_GP0 + i];
        I[i] = r[VR_I_P_1 + i] - x[X_I0 + i];
    }
    oya_control_30(law, s_hat, &x[X_INT], I, dg, qdd, u_P);
}

/* The output limit u_max (0: none). */
static double limited(const fmu_instance *inst, double u) {
    const double u_max = inst->r[VR_u_max];
    return u_max > 0.0 ? fmin(fmax(u, -u_max), u_max) : u;
}

static int calc_outputs(fmu_instance *inst) {
    double *r = inst->r;
    const double *x = inst->x;
    oya_law law;
    double s_hat[2], u_P[2];
    make_law(inst, &law);
    command(inst, &law, u_P, s_hat);
    if (!fmu_all_finite(inst, u_P, 2, "control output u_P")) return -1;
    for (int i = 0; i < 2; i++) /* delay_samples = 1: the voltage computed at the previous sample */
        r[VR_u_P_1 + i] = r[VR_delay_samples] == 1.0 ? x[X_UDEL + i] : limited(inst, u_P[i]);
    r[VR_s_hat_1] = s_hat[0];
    r[VR_s_hat_2] = s_hat[1];
    r[VR_int_s_hat_1] = x[X_INT];
    r[VR_int_s_hat_2] = x[X_INT + 1];
    return 0;
}

_Static_assert(VR_q_2 == VR_q_1 + 1 && VR_q_d_2 == VR_q_d_1 + 1, "q[i], q_d[i] have contiguous value references");

/* input derivatives of q[i] and q_d[i], orders 1..3, for the next step (fmi2SetRealInputDerivatives;
 * FMI 3.0: the derivative inputs, passed on by the core before each step) */
static int set_input_derivative(fmu_instance *inst, unsigned vr, int order, double value, int apply) {
    int slot;
    if (vr == VR_q_1 || vr == VR_q_2)
        slot = X_DQ + OYA_POLY_ORDER * (int)(vr - VR_q_1);
    else if (vr == VR_q_d_1 || vr == VR_q_d_2)
        slot = X_DQD + OYA_POLY_ORDER * (int)(vr - VR_q_d_1);
    else {
        fmu_log(inst, FMU_LOGSTATUSERROR, FMU_ERROR,
                "%s: %s takes no derivatives (only q[i] and q_d[i] do)", fmu_function(inst),
                inst->model->vars[vr].name);
        return -1;
    }
    if (order < 1 || order > OYA_POLY_ORDER) {
        fmu_log(inst, FMU_LOGSTATUSERROR, FMU_ERROR,
                "%s: order %d of %s refused (1 to %d)", fmu_function(inst), order,
                inst->model->vars[vr].name, OYA_POLY_ORDER);
        return -1;
    }
    if (apply) inst->x[slot + order - 1] = value;
    return 0;
}

/* A step longer than h_lim_hat with held inputs (a sampled loop; a master that passes input
 * derivatives interpolates and is not one): warn once, or refuse it with strict_step. */
static int check_step(fmu_instance *inst, double h) {
    const double *r = inst->r;
    int interpolated = 0;
    for (int j = X_DQ; j < X_DQD + 2 * OYA_POLY_ORDER; j++) interpolated |= inst->x[j] != 0.0;
    if (interpolated || !(h > r[VR_h_lim_hat])) return 0;
    if (r[VR_strict_step] == 1.0) {
        fmu_log(inst, FMU_LOGSTATUSERROR, FMU_ERROR,
                "%s: the step h = %g s exceeds h_lim_hat = %g s, the longest step with which the sampled current loop"
                " of these gains is stable%s; refused (strict_step = 1): take steps below h_lim_hat, or design gains"
                " for this sample period (python -m harness design --for drive)", fmu_function(inst), h, r[VR_h_lim_hat],
                r[VR_delay_samples] == 1.0 ? " with a one-sample delay" : "");
        return FMU_STEP_REFUSED;
    }
    if (inst->x[X_WARNED] == 0.0) {
        fmu_log(inst, FMU_LOGSTATUSWARNING, FMU_WARNING,
                "%s: the step h = %g s exceeds h_lim_hat = %g s, the longest step with which the sampled current loop"
                " of these gains is stable%s: the loop will diverge, or chatter at the voltage limit. Take steps below"
                " h_lim_hat, or design gains for this sample period (python -m harness design --for drive); strict_step = 1 makes"
                " such a step an error", fmu_function(inst), h, r[VR_h_lim_hat],
                r[VR_delay_samples] == 1.0 ? " with a one-sample delay" : "");
        inst->x[X_WARNED] = 1.0;
    }
    return 0;
}

/* Anti-windup: channel i keeps its integral over the step when its command is beyond the limit
 * and the integral's change would push it further out (du/d(int s_hat) = -beta gamma_s Gamma_I
 * < 0 in (30)): the conditional integration that keeps the observer's peaking from winding up. */
static void anti_windup(const fmu_instance *inst, const double u_cmd[2], const double before[2], double integ[2]) {
    const double u_max = inst->r[VR_u_max];
    for (int i = 0; i < 2; i++) {
        const double push = -(integ[i] - before[i]); /* the sign of the change of u */
        if ((u_cmd[i] > u_max && push > 0.0) || (u_cmd[i] < -u_max && push < 0.0)) integ[i] = before[i];
    }
}

static int do_step(fmu_instance *inst, double t, double h) {
    double *x = inst->x;
    oya_law law;
    double qt[2], w[2], s_hat[2], w_next[2], integ[2] = {x[X_INT], x[X_INT + 1]}, qt_end[2];
    double a[2][OYA_POLY_ORDER], u_cmd[2] = {0.0, 0.0};
    int poly = 0;
    const int rc = check_step(inst, h);
    const int drive = inst->r[VR_delay_samples] == 1.0 || inst->r[VR_u_max] > 0.0;
    if (rc != 0) return rc;
    make_law(inst, &law);
    if (drive) { /* the command at this sample: what the delay holds next, what the limit judges */
        command(inst, &law, u_cmd, s_hat);
        if (!fmu_all_finite(inst, u_cmd, 2, "control output u_P")) return -1;
    }
    q_tilde(inst, qt);
    oya_observer_at(&law, &x[X_W], &x[X_QT], qt, w, s_hat);
    for (int i = 0; i < 2; i++)
        for (int k = 1; k <= OYA_POLY_ORDER; k++) {
            /* derivative of q_tilde = q - q_d */
            a[i][k - 1] = x[X_DQ + OYA_POLY_ORDER * i + k - 1] - x[X_DQD + OYA_POLY_ORDER * i + k - 1];
            poly |= a[i][k - 1] != 0.0;
        }
    if (poly) {
        for (int i = 0; i < 2; i++) { /* Taylor coefficients (the divisions only when needed) */
            double fact = 1.0;
            for (int k = 1; k <= OYA_POLY_ORDER; k++) {
                fact *= k;
                a[i][k - 1] /= fact;
            }
        }
        oya_advance_poly(&law, h, w, qt, a, w_next, integ, qt_end);
    } else { /* inputs held: bit for bit the held-input solution */
        oya_advance(&law, h, w, qt, w_next, integ);
        qt_end[0] = qt[0];
        qt_end[1] = qt[1];
    }
    if (!isfinite(w_next[0]) || !isfinite(w_next[1]) || !isfinite(integ[0]) || !isfinite(integ[1])) {
        fmu_log(inst, FMU_LOGSTATUSERROR, FMU_ERROR,
                "%s: the observer state became non-finite in [%g, %g]; the step is refused", fmu_function(inst),
                t, t + h);
        return -1;
    }
    if (inst->r[VR_u_max] > 0.0) anti_windup(inst, u_cmd, &x[X_INT], integ);
    for (int i = 0; i < 2; i++) {
        x[X_W + i] = w_next[i];
        x[X_QT + i] = qt_end[i];
        x[X_INT + i] = integ[i];
        if (drive) x[X_UDEL + i] = limited(inst, u_cmd[i]);
    }
    /* derivatives hold for one step: the next one starts from held inputs unless set again */
    for (int j = X_DQ; j < X_DQD + 2 * OYA_POLY_ORDER; j++) x[j] = 0.0;
    return 0;
}

const fmu_model_t FMU_MODEL = {
    MODEL_IDENTIFIER_STR, MODEL_GUID, N_VARS, MODEL_VARS, N_X,
    alloc_work, free_work, check_parameters, init_state, calc_outputs, do_step, set_input_derivative,
    N_DERIVATIVE_INPUTS, MODEL_DERIVATIVE_INPUTS,
};

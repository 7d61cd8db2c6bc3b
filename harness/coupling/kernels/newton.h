/* newton: the Newton (strong-coupling) master's loop in C (see harness/coupling/newton.py, the Python
 * reference, and harness/coupling/kernels/newton.py, the ctypes binding).
 *
 * All macro steps of a run: per macro step [t, t + H], the second-order coupling r(u) = u - C(u)
 * for u = u_P(t + H), the plant's voltage the bent ramp from u_P(t) to u (fmi2SetRealInputDerivatives
 * orders 1-2; FMI 3.0: its derivative inputs), solved by Newton with a finite-difference Jacobian
 * and rollback through fmi2GetFMUstate / fmi2SetFMUstate, the controller's inputs q and q_d given
 * as cubic Hermite curves through fmi2SetRealInputDerivatives (orders 1-3; FMI 3.0: the FMU
 * states of fmi3GetFMUState / fmi3SetFMUState, the derivatives as inputs of their own, see
 * nw_fmu); the step policy (error control by an embedded estimate: each attempt is the ramp
 * step and one evaluation of its companion from the same state, accepted when the weighted
 * difference at t + H is <= 1, resized by the controller with exponent 1/3; or fixed steps:
 * doubling up to h_max; halving on a non-convergence, at most max_halvings in a row); one row
 * (harness.results.COLUMNS) per accepted
 * macro step; the interior peak of ||q_tilde|| and the counts. The FMUs are called through their
 * own FMI functions (the pointers of the libraries fmpy loaded), in exactly the order of the
 * Python reference, with the same scalar arithmetic (compiled without floating-point
 * contraction), so that both give bitwise the same rows, peak and counts.
 *
 * The kernel keeps no global state: everything lives in the caller's nw_config and nw_state.
 */
#ifndef NEWTON_H
#define NEWTON_H

#include <stddef.h>

#include "fmi2FunctionTypes.h"  /* the FMI headers of both versions (fmpy's c-code folder) */
#include "fmi3FunctionTypes.h"

/* the reference q_d, q_d_dot at the times ref[5 i] (i < n) into ref[5 i + 1 .. 5 i + 4]; 0: done */
typedef int (*nw_ref_eval)(long long n);

/* One FMU's functions, FMI 2.0 or FMI 3.0 (fmi); the kernel branches on the version at each call.
 * FMI 3.0: get/set pass nValues = the number of value references (scalars); an fmi3DoStep that
 * returns early or asks to terminate has not reached t + h (status 2, as fmi2Discard); the input
 * derivatives are inputs of their own (FMI 3.0 co-simulation has none), set with fmi3SetFloat64
 * on vr_cder (the derivative inputs' value references; der_order unused) and set_der is NULL. */
typedef struct {
    void *comp;              /* fmi2Component / fmi3Instance */
    union { fmi2GetRealTYPE *v2; fmi3GetFloat64TYPE *v3; } get;
    union { fmi2SetRealTYPE *v2; fmi3SetFloat64TYPE *v3; } set;
    union { fmi2DoStepTYPE *v2; fmi3DoStepTYPE *v3; } step;
    union { fmi2GetFMUstateTYPE *v2; fmi3GetFMUStateTYPE *v3; } get_state;
    union { fmi2SetFMUstateTYPE *v2; fmi3SetFMUStateTYPE *v3; } set_state;
    union { fmi2FreeFMUstateTYPE *v2; fmi3FreeFMUStateTYPE *v3; } free_state;
    fmi2SetRealInputDerivativesTYPE *set_der;   /* FMI 2.0 only */
    int fmi;                 /* 2 or 3 */
} nw_fmu;

typedef struct {
    nw_fmu plant, ctrl;
    unsigned int vr_pout[6];   /* plant: q_dot[1], q_dot[2], q[1], q[2], I_P[1], I_P[2] */
    unsigned int vr_pu[2];     /* plant: u_P[1], u_P[2] */
    unsigned int vr_cin[8];    /* controller: q[1..2], I_P[1..2], q_d[1..2], q_d_dot[1..2] */
    unsigned int vr_cout[4];   /* controller: u_P[1..2], s_hat[1..2] */
    unsigned int vr_cder[12];  /* controller: q[1] x3, q[2] x3, q_d[1] x3, q_d[2] x3 (FMI 3.0: the
                                  inputs der_1_q[1], der_2_q[1], ... that carry those derivatives) */
    int der_order[12];         /* 1, 2, 3, ... */
    double T, h_max;
    double tol;                /* converged when |r_i| <= tol (1 + |u_i|), i = 1, 2 */
    double fd_rel;             /* Jacobian perturbation fd_rel (1 + |u_j|) */
    int max_iter, max_halvings;
    /* the reference table, rows of 5: t, q_d[1], q_d[2], q_d_dot[1], q_d_dot[2]; the kernel writes
     * the time of an attempt (t + H), ref_eval the values */
    double *ref;
    long long ref_cap;
    nw_ref_eval ref_eval;
    /* error control (embedded estimate; controlled 0: fixed steps, doubled after each step) */
    int controlled;
    double rtol;
    double atol[8];            /* q[1..2], q_dot[1..2], I_P[1..2], u_P[1..2] */
    double safety, fac_min, fac_max;
    int max_rejections;
    long long force_reject;    /* the attempt whose error estimate is taken as infinite (-1: none) */
    /* Jacobian reuse: a macro step starts from the last converged Jacobian of its kind
     * (only kind 0 is used), Broyden-updated; refreshed by finite differences when it has none or
     * the residual fell by less than this factor in an iteration */
    double refresh;
    /* the exponential reference of harness/system/trajectory.py (ExponentialTrajectory.point:
     * q_d = q_f + d (1 + a t) e^(-a t), q_d_dot = -d a^2 t e^(-a t), d = q_d(0) - q_f), computed
     * here with the same operations when ref_exp_a > 0: ref_eval is then not called */
    double ref_exp_a, ref_exp_qf[2], ref_exp_d[2];
    /* plant: u_P[1], u_P[2], u_P[1], u_P[2] with orders 1, 1, 2, 2 (FMI 3.0: der_1_u_P[1],
     * der_1_u_P[2], der_2_u_P[1], der_2_u_P[2]; pder_order unused) */
    unsigned int vr_pder[4];
    int pder_order[4];
    double exponent;           /* the step law's: H SAFETY / err^exponent */
    double damping;            /* the ramp's bend (newton.py's DAMPING) */
    int restart_after;         /* rejections in a row before a restart (newton.py's RESTART_AFTER) */
    double restart_h;          /* a restart's longest step (s) */
    double log_step;           /* the step after an accepted one ending at t1 is at most log_step t1 */
} nw_config;

/* nw_run's status (and nw_state.error) */
enum {
    NW_DONE = 0,          /* t reached T */
    NW_MORE = 1,          /* the row buffer is full: call nw_run again */
    NW_NO_CONVERGENCE = 2,/* more than max_halvings halvings in a row at err_t (last step err_H) */
    NW_NON_FINITE = 3,    /* a non-finite value in the row at err_t */
    NW_STATE_FAILED = 4,  /* fmi2GetFMUstate (err_call 0) / fmi2SetFMUstate (1) of err_fmu failed */
    NW_REF_FAILED = 5,    /* ref_eval returned non-zero */
    NW_TOO_MANY_REJECTIONS = 6 /* max_rejections error-test failures in a row at err_t */
};

typedef struct {
    /* the run so far; set by the caller before the first nw_run: t = 0, H = h_first, u, y, out
     * and ref at t = 0, scale, everything else 0 */
    double t, H;
    double u[2];               /* u_P at t (the next Newton start) */
    double y[6];               /* plant outputs at t (vr_pout) */
    double out[4];             /* controller outputs at t (vr_cout) */
    double ref[4];             /* q_d, q_d_dot at t */
    long long halvings;        /* in a row */
    void *state_plant, *state_ctrl;   /* the FMU states at the start of a macro step (fmi2GetFMUstate
                                         overwrites them in place) */
    void *end_plant, *end_ctrl;  /* at the end of an attempt's ramp step (error control) */
    long long attempts, rejections_in_a_row;
    int rejected_last;
    double scale[8];           /* the signals' scales (newton.py's fade); the caller sets |x(0)| */
    /* counts */
    long long plant_steps, controller_steps, rollbacks, newton_iterations, macro_steps, halvings_total,
        rejections;
    /* max ||q_tilde|| at the interior points of the steps, and its time */
    double peak, t_peak;
    /* the failure (status >= 2) */
    int error, err_fmu, err_call;   /* err_fmu: 0 plant, 1 controller */
    double err_t, err_H;
    /* the last converged Jacobians of r(u) (kind 0; kind 1 unused) and whether
     * they are there; the accepted point before t (t_prev, u_prev), for the predictor */
    double jac[2][2][2];
    int jac_valid[2];
    double jac_attempt[2][2][2];   /* the Jacobians at the start of the attempt: a rejected or failed */
    int jac_valid_attempt[2];      /* attempt leaves nothing behind */
    int have_prev;
    double t_prev, u_prev[2];
    int restart;               /* the current attempt restarts: u(t + H) held, no error test */
    long long restarts;
    /* the accepted point before (t_prev, u_prev), for the predictor's parabola */
    int have_prev2;
    double t_prev2, u_prev2[2];
} nw_state;

/* Continue the run: accepted macro steps as rows of 16 doubles (harness.results.COLUMNS) into
 * rows[0 .. cap), their number into *n_rows; at most max_steps macro steps (progress); returns
 * NW_DONE, NW_MORE (the buffer is full or max_steps were done) or an error. */
int nw_run(const nw_config *cfg, nw_state *st, double *rows, long long cap, long long max_steps,
           long long *n_rows);

/* Free the FMU states of st (fmi2FreeFMUstate); returns the first status != 0 or 0. */
int nw_release(const nw_config *cfg, nw_state *st);

/* The FMU-work floor of a run: n_macro times (save both states; then per evaluation: restore both
 * states unless it is the first, plant fmi2DoStep(t0, H), controller fmi2DoStep(t0, H); a final
 * restore), n_eval evaluations in all, spread evenly. Leaves both FMUs at their state at t0;
 * returns the first failing status or 0. */
int nw_floor(const nw_config *cfg, nw_state *st, double t0, double H, long long n_macro, long long n_eval);

#endif

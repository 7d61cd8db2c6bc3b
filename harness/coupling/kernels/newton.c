/* newton: see newton.h. The arithmetic is written exactly as in harness/coupling/newton.py (the Python
 * reference): the same operations in the same order, in double precision, never contracted into
 * fused multiply-adds (so that both give bitwise the same results; harness/coupling/kernels/newton.py
 * builds this file with harness/coupling/kernels/build.py, whose flags it cannot extend, hence the pragmas).
 *
 * One evaluation of C(u) over [t, t + H] from the saved states (rollback first unless it is the
 * first evaluation of the macro step):
 *   plant fmi2SetReal(u_P = u); plant fmi2DoStep(t, H); plant fmi2GetReal(outputs y1);
 *   controller fmi2SetRealInputDerivatives(orders 1-3 of the Hermite cubics of q and q_d);
 *   controller fmi2DoStep(t, H); controller fmi2SetReal(q, I_P of y1, q_d, q_d_dot at t + H);
 *   controller fmi2GetReal(u_P, s_hat).
 * (An FMI 3.0 FMU: the same calls of its version, the derivatives as fmi3SetFloat64 of the
 * derivative inputs; newton.h nw_fmu.)
 * A status > 1 of any of these is a non-convergence of the macro step (rolled back and halved);
 * a failing fmi2GetFMUstate / fmi2SetFMUstate stops the run (NW_STATE_FAILED). */
#if defined(__clang__)
#pragma STDC FP_CONTRACT OFF
#elif defined(__GNUC__)
#pragma GCC optimize("fp-contract=off")
#endif

#include "newton.h"

#include <math.h>
#include <string.h>

#include "layout.h"  /* generated from harness/system/layout.py: the columns of a row */
#define NW_COLS LAYOUT_COLS

/* the derivatives of orders 1-3 at the start of the cubic through (y0, v0), (y1, v1) over H */
static void hermite(double y0, double v0, double y1, double v1, double H, double d[3])
{
    const double a2 = (3.0 * (y1 - y0) / H - 2.0 * v0 - v1) / H;
    const double a3 = (2.0 * (y0 - y1) / H + v0 + v1) / (H * H);
    d[0] = v0;
    d[1] = 2.0 * a2;
    d[2] = 6.0 * a3;
}

static double norm2(double a, double b)
{
    return sqrt(a * a + b * b);
}

/* the smaller of a and b, a unless b < a (Python's min(a, b)) */
static double pmin(double a, double b)
{
    return b < a ? b : a;
}

/* the FMU's functions, of its version (nw_fmu) */
static int nw_get(const nw_fmu *f, const unsigned int *vr, size_t n, double *v)
{
    if (f->fmi == 3)
        return (int)f->get.v3(f->comp, vr, n, v, n);
    return (int)f->get.v2(f->comp, vr, n, v);
}

static int nw_set(const nw_fmu *f, const unsigned int *vr, size_t n, const double *v)
{
    if (f->fmi == 3)
        return (int)f->set.v3(f->comp, vr, n, v, n);
    return (int)f->set.v2(f->comp, vr, n, v);
}

static int nw_step(const nw_fmu *f, double t, double h)
{
    if (f->fmi == 3) {
        fmi3Boolean event = fmi3False, terminate = fmi3False, early = fmi3False;
        fmi3Float64 last = t;
        const int st = (int)f->step.v3(f->comp, t, h, fmi3False, &event, &terminate, &early, &last);
        return st <= 1 && (terminate || early) ? 2 : st;  /* not at t + h: as fmi2Discard */
    }
    return (int)f->step.v2(f->comp, t, h, fmi2False);
}

static int nw_get_state(const nw_fmu *f, void **state)
{
    if (f->fmi == 3)
        return (int)f->get_state.v3(f->comp, state);
    return (int)f->get_state.v2(f->comp, state);
}

static int nw_set_state(const nw_fmu *f, void *state)
{
    if (f->fmi == 3)
        return (int)f->set_state.v3(f->comp, state);
    return (int)f->set_state.v2(f->comp, state);
}

static int nw_free_state(const nw_fmu *f, void **state)
{
    if (f->fmi == 3)
        return (int)f->free_state.v3(f->comp, state);
    return (int)f->free_state.v2(f->comp, state);
}

/* the input derivatives of orders `order` of the inputs vr (FMI 3.0: the values of the
 * derivative inputs vr; order unused) */
static int nw_set_der(const nw_fmu *f, const unsigned int *vr, size_t n, const int *order, const double *v)
{
    if (f->fmi == 3)
        return (int)f->set.v3(f->comp, vr, n, v, n);
    return (int)f->set_der(f->comp, vr, n, order, v);
}

static int states_save(const nw_config *c, nw_state *s, void **plant, void **ctrl)
{
    if (nw_get_state(&c->plant, plant) != 0) {
        s->err_fmu = 0;
        s->err_call = 0;
        return 1;
    }
    if (nw_get_state(&c->ctrl, ctrl) != 0) {
        s->err_fmu = 1;
        s->err_call = 0;
        return 1;
    }
    return 0;
}

static int states_restore(const nw_config *c, nw_state *s, void *plant, void *ctrl)
{
    if (nw_set_state(&c->plant, plant) != 0) {
        s->err_fmu = 0;
        s->err_call = 1;
        return 1;
    }
    if (nw_set_state(&c->ctrl, ctrl) != 0) {
        s->err_fmu = 1;
        s->err_call = 1;
        return 1;
    }
    return 0;
}

static int state_save(const nw_config *c, nw_state *s)
{
    return states_save(c, s, &s->state_plant, &s->state_ctrl);
}

static int state_restore(const nw_config *c, nw_state *s)
{
    return states_restore(c, s, s->state_plant, s->state_ctrl);
}

/* the entry i of the reference table: q_d, q_d_dot */
static void ref_entry(const nw_config *c, int i, double ref[4])
{
    int k;
    for (k = 0; k < 4; k++)
        ref[k] = c->ref[5 * i + k + 1];
}

/* q_d, q_d_dot at the first n times of the table (Reference.evaluate): here for the exponential
 * reference, the operations of ExponentialTrajectory.point in its order (no contraction:
 * bitwise the Python values, libm's exp), else through the caller's ref_eval */
static int ref_eval_n(const nw_config *c, int n)
{
    int i;
    if (!(c->ref_exp_a > 0.0))
        return c->ref_eval(n);
    for (i = 0; i < n; i++) {
        double *row = c->ref + 5 * i;
        const double a = c->ref_exp_a, t = row[0];
        const double e = exp(-a * t);
        const double p = (1.0 + a * t) * e;
        const double v = (a * a) * t * e;
        row[1] = c->ref_exp_qf[0] + c->ref_exp_d[0] * p;
        row[2] = c->ref_exp_qf[1] + c->ref_exp_d[1] * p;
        row[3] = -c->ref_exp_d[0] * v;
        row[4] = -c->ref_exp_d[1] * v;
    }
    return 0;
}

/* q_d, q_d_dot at t1 (Reference.at) */
static int ref_at(const nw_config *c, double t1, double ref1[4])
{
    if (c->ref_cap < 2)
        return 1;
    c->ref[0] = t1;
    if (ref_eval_n(c, 1) != 0)
        return 1;
    ref_entry(c, 0, ref1);
    return 0;
}

enum { EV_OK = 0, EV_FMU = 1, EV_STATE = 2 };

/* one evaluation of C(u): out the controller's outputs (u_P first), y1 the plant's at t + H, with
 * the plant's voltage pu + pd[0..1] s + pd[2..3] s^2 / 2 over the step */
static int evaluate(const nw_config *c, nw_state *s, double t, double H, const double pu[2],
                    const double pd[4], const double y0[6], const double ref0[4], const double ref1[4],
                    int rollback, double out[4], double y1[6])
{
    double der[12], cin[8];
    if (rollback) {
        if (state_restore(c, s))
            return EV_STATE;
        s->rollbacks++;
    }
    if (nw_set(&c->plant, c->vr_pu, 2, pu) > 1)
        return EV_FMU;
    if (nw_set_der(&c->plant, c->vr_pder, 4, c->pder_order, pd) > 1)
        return EV_FMU;
    if (nw_step(&c->plant, t, H) > 1)
        return EV_FMU;
    s->plant_steps++;
    if (nw_get(&c->plant, c->vr_pout, 6, y1) > 1)
        return EV_FMU;
    hermite(y0[2], y0[0], y1[2], y1[0], H, der);          /* q[1] */
    hermite(y0[3], y0[1], y1[3], y1[1], H, der + 3);      /* q[2] */
    hermite(ref0[0], ref0[2], ref1[0], ref1[2], H, der + 6);  /* q_d[1] */
    hermite(ref0[1], ref0[3], ref1[1], ref1[3], H, der + 9);  /* q_d[2] */
    if (nw_set_der(&c->ctrl, c->vr_cder, 12, c->der_order, der) > 1)
        return EV_FMU;
    if (nw_step(&c->ctrl, t, H) > 1)
        return EV_FMU;
    s->controller_steps++;
    cin[0] = y1[2];
    cin[1] = y1[3];
    cin[2] = y1[4];
    cin[3] = y1[5];
    cin[4] = ref1[0];
    cin[5] = ref1[1];
    cin[6] = ref1[2];
    cin[7] = ref1[3];
    if (nw_set(&c->ctrl, c->vr_cin, 8, cin) > 1)
        return EV_FMU;
    if (nw_get(&c->ctrl, c->vr_cout, 4, out) > 1)
        return EV_FMU;
    return EV_OK;
}

/* the plant's input derivatives of its voltage over [t, t + H] from u_t to u1: the ramp, bent by
 * the step's second difference to damp the current loop's stiff mode (newton.py's ramp) */
static void ramp(const nw_config *c, const nw_state *s, double t, const double u_t[2], const double u1[2],
                 double H, double pd[4])
{
    int i;
    if (!s->have_prev) {
        pd[0] = (u1[0] - u_t[0]) / H;
        pd[1] = (u1[1] - u_t[1]) / H;
        pd[2] = 0.0;
        pd[3] = 0.0;
        return;
    }
    for (i = 0; i < 2; i++) {
        const double hp = t - s->t_prev;
        const double D1 = (u1[i] - u_t[i]) / H;
        const double D0 = (u_t[i] - s->u_prev[i]) / hp;
        const double kappa = 6.0 * c->damping * H * (D1 - D0);
        pd[i] = D1 + kappa / H;
        pd[2 + i] = -2.0 * kappa / (H * H);
    }
}

/* the plant's voltage over [t, t + H] for the iterate u1: *pu at t and pd; u1 held in an attempt
 * right after a rejection (a restart), else the bent ramp from u_t (newton.py's plant_input) */
static void plant_input(const nw_config *c, const nw_state *s, double t, const double u_t[2], const double u1[2],
                        double H, double pu[2], double pd[4])
{
    if (s->restart) {
        pu[0] = u1[0];
        pu[1] = u1[1];
        pd[0] = pd[1] = pd[2] = pd[3] = 0.0;
        return;
    }
    pu[0] = u_t[0];
    pu[1] = u_t[1];
    ramp(c, s, t, u_t, u1, H, pd);
}

enum { MS_REJECTED = 0, MS_ACCEPTED = 1, MS_STATE = 2 };

/* Newton on r(u) = u - C(u) for u = u_P(t + H) over [t, t + H] from the guess u_start, the plant's
 * voltage the ramp from u_t = u_P(t) to u, the plant's outputs y0 and the reference ref0 at t, with
 * the last converged Jacobian of its kind (Broyden-updated, refreshed by finite differences when
 * missing or when the residual fell by less than c->refresh); accepted: u, out, y1 of the
 * converged u (both FMUs at t + H); rejected: both FMUs back at t */
static int macro_step(const nw_config *c, nw_state *s, int kind, double t, double H, const double u_start[2],
                      const double u_t[2], const double y0[6], const double ref0[4], const double ref1[4],
                      double u[2], double out[4], double y1[6])
{
    int rollback = 0, it, j, ev, valid = s->jac_valid[kind], have_step = 0;
    double scratch_out[4], scratch_y[6], J[2][2], r_prev = -1.0, s0 = 0.0, s1 = 0.0, pu[2], pd[4];
    for (j = 0; j < 2; j++) {
        J[j][0] = s->jac[kind][j][0];
        J[j][1] = s->jac[kind][j][1];
    }
    u[0] = u_start[0];
    u[1] = u_start[1];
    if (state_save(c, s))
        return MS_STATE;
    for (it = 0; it < c->max_iter; it++) {
        double r[2], rn, det, st0, st1;
        int failed = 0;
        s->newton_iterations++;
        plant_input(c, s, t, u_t, u, H, pu, pd);
        ev = evaluate(c, s, t, H, pu, pd, y0, ref0, ref1, rollback, out, y1);
        if (ev == EV_STATE)
            return MS_STATE;
        if (ev == EV_FMU)
            break;
        rollback = 1;
        r[0] = u[0] - out[0];
        r[1] = u[1] - out[1];
        if (!(isfinite(r[0]) && isfinite(r[1])))
            break;
        rn = norm2(r[0], r[1]);
        if (fabs(r[0]) <= c->tol * (1.0 + fabs(u[0])) && fabs(r[1]) <= c->tol * (1.0 + fabs(u[1]))) {
            for (j = 0; j < 2; j++) {
                s->jac[kind][j][0] = J[j][0];
                s->jac[kind][j][1] = J[j][1];
            }
            s->jac_valid[kind] = valid;
            return MS_ACCEPTED;
        }
        if (valid && have_step && s0 * s0 + s1 * s1 > 0.0) {  /* Broyden: J += r s^T / (s^T s), s the last step */
            const double ss = s0 * s0 + s1 * s1;
            J[0][0] = J[0][0] + r[0] * s0 / ss;
            J[0][1] = J[0][1] + r[0] * s1 / ss;
            J[1][0] = J[1][0] + r[1] * s0 / ss;
            J[1][1] = J[1][1] + r[1] * s1 / ss;
        }
        if (!valid || (r_prev >= 0.0 && rn > c->refresh * r_prev)) {
            for (j = 0; j < 2; j++) {
                const double du = c->fd_rel * (1.0 + fabs(u[j]));
                double up[2];
                up[0] = u[0];
                up[1] = u[1];
                up[j] = up[j] + du;
                plant_input(c, s, t, u_t, up, H, pu, pd);
                ev = evaluate(c, s, t, H, pu, pd, y0, ref0, ref1, 1, scratch_out, scratch_y);
                if (ev == EV_STATE)
                    return MS_STATE;
                if (ev == EV_FMU) {
                    failed = 1;
                    break;
                }
                J[0][j] = ((up[0] - scratch_out[0]) - r[0]) / du;
                J[1][j] = ((up[1] - scratch_out[1]) - r[1]) / du;
            }
            if (failed)
                break;
            valid = 1;
        }
        r_prev = rn;
        det = J[0][0] * J[1][1] - J[0][1] * J[1][0];
        if (det == 0.0)
            break;
        st0 = (J[1][1] * r[0] - J[0][1] * r[1]) / det;
        st1 = (J[0][0] * r[1] - J[1][0] * r[0]) / det;
        if (!(isfinite(st0) && isfinite(st1)))
            break;
        s0 = -st0;
        s1 = -st1;
        have_step = 1;
        u[0] = u[0] - st0;
        u[1] = u[1] - st1;
    }
    s->jac_valid[kind] = 0;
    if (state_restore(c, s))
        return MS_STATE;
    s->rollbacks++;
    return MS_REJECTED;
}

/* max ||q_tilde|| at the 8 interior points k/9 of [t, t + H], on the Hermite cubics of q and q_d
 * the controller saw; a larger (peak, time) than st's replaces it */
static void interior_peak(nw_state *s, const double y0[6], const double y1[6], const double ref0[4],
                          const double ref1[4], double t, double H)
{
    double e0[2], c1[2], c2[2], c3[2], best = 0.0, t_best = 0.0;
    int i, k;
    for (i = 0; i < 2; i++) {
        double dq[3], dd[3];
        hermite(y0[2 + i], y0[i], y1[2 + i], y1[i], H, dq);
        hermite(ref0[i], ref0[2 + i], ref1[i], ref1[2 + i], H, dd);
        e0[i] = y0[2 + i] - ref0[i];
        c1[i] = dq[0] - dd[0];
        c2[i] = dq[1] - dd[1];
        c3[i] = dq[2] - dd[2];
    }
    for (k = 1; k <= 8; k++) {
        const double tau = (double)k / 9.0 * H;
        const double p2 = tau * tau / 2.0, p3 = tau * tau * tau / 6.0;
        const double qt0 = e0[0] + ((c1[0] * tau + c2[0] * p2) + c3[0] * p3);
        const double qt1 = e0[1] + ((c1[1] * tau + c2[1] * p2) + c3[1] * p3);
        const double n = norm2(qt0, qt1);
        if (k == 1 || n > best) {
            best = n;
            t_best = t + tau;
        }
    }
    if (best > s->peak || (best == s->peak && t_best > s->t_peak)) {
        s->peak = best;
        s->t_peak = t_best;
    }
}

/* |x| of each signal (newton.py's magnitudes) */
static void magnitudes(const double y[6], const double out[4], const double ref[4], double m[8])
{
    m[0] = fabs(y[2] - ref[0]);
    m[1] = fabs(y[3] - ref[1]);
    m[2] = fabs(y[0]);
    m[3] = fabs(y[1]);
    m[4] = fabs(y[4]);
    m[5] = fabs(y[5]);
    m[6] = fabs(out[0]);
    m[7] = fabs(out[1]);
}

/* the signals' scales after an accepted step [t0, t1] (newton.py's fade) */
static void fade(nw_state *s, const double y1[6], const double out1[4], const double ref1[4], double t0,
                 double t1)
{
    const double f1 = t0 / t1;
    const double f = f1 * f1;
    double m[8];
    int i;
    magnitudes(y1, out1, ref1, m);
    for (i = 0; i < 8; i++) {
        const double d = s->scale[i] * f;
        s->scale[i] = d > m[i] ? d : m[i];
    }
}

/* the weighted max norm of the difference of two results at t + H (newton.py's error_norm) */
static double error_norm(const nw_config *c, const nw_state *s, const double y_big[6],
                         const double out_big[4], const double y1[6], const double out1[4],
                         const double ref1[4])
{
    const double big[8] = {y_big[2], y_big[3], y_big[0], y_big[1], y_big[4], y_big[5], out_big[0], out_big[1]};
    const double end[8] = {y1[2], y1[3], y1[0], y1[1], y1[4], y1[5], out1[0], out1[1]};
    double m1[8], e = 0.0;
    int i;
    magnitudes(y1, out1, ref1, m1);
    for (i = 0; i < 8; i++) {
        const double m = s->scale[i] > m1[i] ? s->scale[i] : m1[i];
        const double r = fabs(end[i] - big[i]) / (c->rtol * m + c->atol[i]);
        if (!(r <= e))
            e = r;
    }
    return e;
}

/* the step-size controller (newton.py's StepControl.propose): 1 when accepted; *H_next */
static int control(const nw_config *c, nw_state *s, double H, double err, double *H_next)
{
    double f = err == 0.0 ? c->fac_max : c->safety / pow(err, c->exponent);
    const int accepted = err <= 1.0;
    double Hn;
    if (!(f >= c->fac_min))
        f = c->fac_min;
    if (f > c->fac_max)
        f = c->fac_max;
    if (accepted && s->rejected_last && f > 1.0)
        f = 1.0;
    Hn = H * f;
    if (Hn > c->h_max)
        Hn = c->h_max;
    *H_next = Hn;
    s->rejected_last = !accepted;
    s->rejections_in_a_row = accepted ? 0 : s->rejections_in_a_row + 1;
    return accepted;
}

enum { AT_FAILED = 0, AT_DONE = 1, AT_STATE = 2, AT_REF = 3 };

/* the Jacobians back to the start of the attempt (a rejected or failed attempt leaves none of
 * its own behind: the redone step is that of a run that never tried it) */
static void forget_attempt(nw_state *s)
{
    memcpy(s->jac, s->jac_attempt, sizeof s->jac);
    memcpy(s->jac_valid, s->jac_valid_attempt, sizeof s->jac_valid);
}

/* the plant's voltage of the error estimate's companion over [t, t + H] (newton.py's
 * companion_input): *pu at t and the derivatives pd; the parabola through the accepted point
 * before t, u_t and u1, or u1 held when there is none */
static void companion_input(const nw_state *s, double t, const double u_t[2], const double u1[2], double H,
                            double pu[2], double pd[4])
{
    int i;
    if (!s->have_prev) {
        pu[0] = u1[0];
        pu[1] = u1[1];
        pd[0] = pd[1] = pd[2] = pd[3] = 0.0;
        return;
    }
    for (i = 0; i < 2; i++) {
        const double hp = t - s->t_prev;
        const double D1 = (u1[i] - u_t[i]) / H;
        const double D0 = (u_t[i] - s->u_prev[i]) / hp;
        const double b = (D1 - D0) / (H + hp);
        pd[i] = D1 - b * H;
        pd[2 + i] = 2.0 * b;
        pu[i] = u_t[i];
    }
}

/* the companion's outputs oc with u_P replaced by one Newton step of u = C_c(u) from u1 with the
 * ramp step's Jacobian (newton.py's consistent); unchanged without a usable one */
static void consistent(const nw_state *s, const double u1[2], double oc[4])
{
    const double r0 = u1[0] - oc[0], r1 = u1[1] - oc[1];
    double det, st0, st1;
    if (!s->jac_valid[0])
        return;
    det = s->jac[0][0][0] * s->jac[0][1][1] - s->jac[0][0][1] * s->jac[0][1][0];
    if (det == 0.0)
        return;
    st0 = (s->jac[0][1][1] * r0 - s->jac[0][0][1] * r1) / det;
    st1 = (s->jac[0][0][0] * r1 - s->jac[0][1][0] * r0) / det;
    if (!(isfinite(st0) && isfinite(st1)))
        return;
    oc[0] = u1[0] - st0;
    oc[1] = u1[1] - st1;
}

/* Newton's start for u(t + H) (newton.py's predict()): the parabola through the last three
 * accepted points, else the line through the last two, else u(t) */
static void predict(const nw_state *s, double t, double H, double g[2])
{
    for (int i = 0; i < 2; i++) {
        g[i] = s->u[i];
        if (s->have_prev2) {
            const double D1 = (s->u[i] - s->u_prev[i]) / (t - s->t_prev);
            const double D0 = (s->u_prev[i] - s->u_prev2[i]) / (s->t_prev - s->t_prev2);
            const double b = (D1 - D0) / (t - s->t_prev2);
            g[i] = s->u[i] + H * (D1 + b * (H + (t - s->t_prev)));
        } else if (s->have_prev) {
            g[i] = s->u[i] + H * ((s->u[i] - s->u_prev[i]) / (t - s->t_prev));
        }
    }
}

/* one error-controlled attempt over [t, t + H] (NewtonMaster.attempt): the ramp step solved by
 * Newton (its end u1, o1, y1, r1), then from t again the companion; *err the weighted difference
 * at t + H; the FMUs at the companion's end, the ramp's end in end_plant, end_ctrl */
static int attempt(const nw_config *c, nw_state *s, double t, double H, double *err,
                   double u1[2], double o1[4], double y1[6], double r1[4])
{
    const double t1 = t + H;
    double g[2], pu[2], pd[4], oc[4], yc[6];
    int rc, ev;
    if (ref_at(c, t1, r1))
        return AT_REF;
    memcpy(s->jac_attempt, s->jac, sizeof s->jac);
    memcpy(s->jac_valid_attempt, s->jac_valid, sizeof s->jac_valid);
    predict(s, t, H, g);
    rc = macro_step(c, s, 0, t, H, g, s->u, s->y, s->ref, r1, u1, o1, y1);
    if (rc == MS_STATE)
        return AT_STATE;
    if (rc == MS_REJECTED) {
        forget_attempt(s);
        return AT_FAILED;
    }
    if (states_save(c, s, &s->end_plant, &s->end_ctrl))
        return AT_STATE;
    if (s->restart) { /* no error test */
        *err = 0.0;
        return AT_DONE;
    }
    if (state_restore(c, s))
        return AT_STATE;
    s->rollbacks++;
    companion_input(s, t, s->u, u1, H, pu, pd);
    ev = evaluate(c, s, t, H, pu, pd, s->y, s->ref, r1, 0, oc, yc);
    if (ev == EV_STATE)
        return AT_STATE;
    /* a companion the FMUs refuse gives no estimate: the step is too long */
    if (ev == EV_FMU) {
        *err = INFINITY;
        return AT_DONE;
    }
    consistent(s, u1, oc);
    *err = error_norm(c, s, yc, oc, y1, o1, r1);
    return AT_DONE;
}

/* an accepted macro step [t0, t0 + H] ending at t1: its interior peak, the new state, its row;
 * 1 when the row holds a non-finite value */
static int accept(nw_state *s, double t0, double H, double t1, const double u[2], const double out[4],
                  const double y1[6], const double ref1[4], double *row)
{
    int i;
    interior_peak(s, s->y, y1, s->ref, ref1, t0, H);
    s->macro_steps++;
    s->t = t1;
    for (i = 0; i < 2; i++)
        s->u[i] = u[i];
    for (i = 0; i < 6; i++)
        s->y[i] = y1[i];
    for (i = 0; i < 4; i++) {
        s->out[i] = out[i];
        s->ref[i] = ref1[i];
    }
    row[COL_T] = t1;
    row[COL_Q_D_1] = ref1[0];
    row[COL_Q_D_2] = ref1[1];
    row[COL_Q_D_DOT_1] = ref1[2];
    row[COL_Q_D_DOT_2] = ref1[3];
    row[COL_Q_1] = y1[2];
    row[COL_Q_2] = y1[3];
    row[COL_Q_DOT_1] = y1[0];
    row[COL_Q_DOT_2] = y1[1];
    row[COL_I_P_1] = y1[4];
    row[COL_I_P_2] = y1[5];
    row[COL_U_P_1] = out[0];
    row[COL_U_P_2] = out[1];
    row[COL_S_HAT_1] = out[2];
    row[COL_S_HAT_2] = out[3];
    row[COL_Q_TILDE_NORM] = norm2(y1[2] - ref1[0], y1[3] - ref1[1]);
    for (i = 0; i < NW_COLS; i++)
        if (!isfinite(row[i]))
            return 1;
    return 0;
}

int nw_run(const nw_config *c, nw_state *s, double *rows, long long cap, long long max_steps,
           long long *n_rows)
{
    const double t_stop = c->T * (1.0 - 1e-14);
    long long n = 0;
    *n_rows = 0;
    if (cap < 2 || max_steps < 1) {  /* no progress possible: a caller's error, not an endless NW_MORE */
        *n_rows = 0;
        return s->error = NW_REF_FAILED;
    }
    while (s->t < t_stop) {
        const double t = s->t;
        double Hs = pmin(s->H, c->T - t);
        double err = 0.0, u1[2], o1[4], y1[6], r1[4], H_next;
        int rc;
        if (n + 2 > cap || n >= max_steps) {
            *n_rows = n;
            return NW_MORE;
        }
        if (!c->controlled) {
            if (ref_at(c, t + Hs, r1))
                rc = AT_REF;
            else {
                rc = macro_step(c, s, 0, t, Hs, s->u, s->u, s->y, s->ref, r1, u1, o1, y1);
                rc = rc == MS_STATE ? AT_STATE : rc == MS_REJECTED ? AT_FAILED : AT_DONE;
            }
        } else {
            s->restart = s->rejections_in_a_row >= c->restart_after;
            if (s->restart) {
                Hs = pmin(Hs, c->restart_h);
                s->restarts++;
            }
            rc = attempt(c, s, t, Hs, &err, u1, o1, y1, r1);
        }
        if (rc == AT_REF || rc == AT_STATE) {
            s->err_t = t;
            s->err_H = Hs;
            *n_rows = n;
            return s->error = rc == AT_REF ? NW_REF_FAILED : NW_STATE_FAILED;
        }
        if (rc == AT_FAILED) {
            s->halvings++;
            s->halvings_total++;
            if (s->halvings > c->max_halvings) {
                s->err_t = t;
                s->err_H = Hs;
                *n_rows = n;
                return s->error = NW_NO_CONVERGENCE;
            }
            s->H = Hs / 2.0;
            continue;
        }
        s->halvings = 0;
        if (!c->controlled) {
            const double u_t[2] = {s->u[0], s->u[1]};
            if (accept(s, t, Hs, t + Hs, u1, o1, y1, r1, rows + (size_t)n * NW_COLS)) {
                n++;
                s->err_t = s->t;
                s->err_H = Hs;
                *n_rows = n;
                return s->error = NW_NON_FINITE;
            }
            n++;
            s->have_prev = 1;
            s->t_prev = t;
            s->u_prev[0] = u_t[0];
            s->u_prev[1] = u_t[1];
            s->H = pmin(2.0 * Hs, c->h_max);
            continue;
        }
        if (s->attempts == c->force_reject)
            err = INFINITY;
        s->attempts++;
        if (!control(c, s, Hs, err, &H_next)) {
            s->H = H_next;
            if (state_restore(c, s)) {
                s->err_t = t;
                s->err_H = Hs;
                *n_rows = n;
                return s->error = NW_STATE_FAILED;
            }
            s->rollbacks++;
            s->rejections++;
            forget_attempt(s);
            if (s->rejections_in_a_row >= c->max_rejections) {
                s->err_t = t;
                s->err_H = Hs;
                *n_rows = n;
                return s->error = NW_TOO_MANY_REJECTIONS;
            }
            continue;
        }
        s->H = H_next;
        if (s->H > c->log_step * (t + Hs)) /* rows dense enough on a log time axis */
            s->H = c->log_step * (t + Hs);
        if (states_restore(c, s, s->end_plant, s->end_ctrl)) {
            s->err_t = t;
            s->err_H = Hs;
            *n_rows = n;
            return s->error = NW_STATE_FAILED;
        }
        s->rollbacks++;
        {
            const double u_t[2] = {s->u[0], s->u[1]};
            if (accept(s, t, Hs, t + Hs, u1, o1, y1, r1, rows + (size_t)n * NW_COLS)) {
                n++;
                s->err_t = s->t;
                s->err_H = Hs;
                *n_rows = n;
                return s->error = NW_NON_FINITE;
            }
            n++;
            fade(s, y1, o1, r1, t, t + Hs);
            s->have_prev2 = s->have_prev;
            s->t_prev2 = s->t_prev;
            s->u_prev2[0] = s->u_prev[0];
            s->u_prev2[1] = s->u_prev[1];
            s->have_prev = 1;
            s->t_prev = t;
            s->u_prev[0] = u_t[0];
            s->u_prev[1] = u_t[1];
        }
    }
    *n_rows = n;
    return NW_DONE;
}

int nw_release(const nw_config *c, nw_state *s)
{
    int st = 0, r;
    if (s->state_plant != NULL) {
        r = nw_free_state(&c->plant, &s->state_plant);
        if (r != 0)
            st = r;
        s->state_plant = NULL;
    }
    if (s->state_ctrl != NULL) {
        r = nw_free_state(&c->ctrl, &s->state_ctrl);
        if (r != 0 && st == 0)
            st = r;
        s->state_ctrl = NULL;
    }
    if (s->end_plant != NULL) {
        r = nw_free_state(&c->plant, &s->end_plant);
        if (r != 0 && st == 0)
            st = r;
        s->end_plant = NULL;
    }
    if (s->end_ctrl != NULL) {
        r = nw_free_state(&c->ctrl, &s->end_ctrl);
        if (r != 0 && st == 0)
            st = r;
        s->end_ctrl = NULL;
    }
    return st;
}

int nw_floor(const nw_config *c, nw_state *s, double t0, double H, long long n_macro, long long n_eval)
{
    long long k, e;
    int st;
    for (k = 0; k < n_macro; k++) {
        const long long m = (k + 1) * n_eval / n_macro - k * n_eval / n_macro;
        if ((st = nw_get_state(&c->plant, &s->state_plant)) != 0)
            return st;
        if ((st = nw_get_state(&c->ctrl, &s->state_ctrl)) != 0)
            return st;
        for (e = 0; e < m; e++) {
            if (e > 0) {
                if ((st = nw_set_state(&c->plant, s->state_plant)) != 0)
                    return st;
                if ((st = nw_set_state(&c->ctrl, s->state_ctrl)) != 0)
                    return st;
            }
            if ((st = nw_step(&c->plant, t0, H)) > 1)
                return st;
            if ((st = nw_step(&c->ctrl, t0, H)) > 1)
                return st;
        }
        if ((st = nw_set_state(&c->plant, s->state_plant)) != 0)
            return st;
        if ((st = nw_set_state(&c->ctrl, s->state_ctrl)) != 0)
            return st;
    }
    return 0;
}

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
 * A status > 1 of any of these is a non-convergence of the macro step (rolled back and halved);
 * a failing fmi2GetFMUstate / fmi2SetFMUstate stops the run (NW_STATE_FAILED). */
#if defined(__clang__)
#pragma STDC FP_CONTRACT OFF
#elif defined(__GNUC__)
#pragma GCC optimize("fp-contract=off")
#endif

#include "newton.h"

#include <math.h>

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

static int state_save(const nw_config *c, nw_state *s)
{
    if (c->plant.get_state(c->plant.comp, &s->state_plant) != 0) {
        s->err_fmu = 0;
        s->err_call = 0;
        return 1;
    }
    if (c->ctrl.get_state(c->ctrl.comp, &s->state_ctrl) != 0) {
        s->err_fmu = 1;
        s->err_call = 0;
        return 1;
    }
    return 0;
}

static int state_restore(const nw_config *c, nw_state *s)
{
    if (c->plant.set_state(c->plant.comp, s->state_plant) != 0) {
        s->err_fmu = 0;
        s->err_call = 1;
        return 1;
    }
    if (c->ctrl.set_state(c->ctrl.comp, s->state_ctrl) != 0) {
        s->err_fmu = 1;
        s->err_call = 1;
        return 1;
    }
    return 0;
}

/* the times the step policy asks for after an attempted step (t, H) if no step fails, then
 * their references (ref_eval); the number of entries, or -1 when ref_eval failed */
static long long ref_fill(const nw_config *c, double t, double H)
{
    double *tab = c->ref;
    const double t_stop = c->T * (1.0 - 1e-14);
    double t1 = t + H, Hn = pmin(2.0 * H, c->h_max);
    long long n = 1;
    if (c->ref_cap < 1)
        return -1;
    tab[0] = t1;
    while (n < c->ref_cap && t1 < t_stop) {
        const double Hs = pmin(Hn, c->T - t1);
        t1 = t1 + Hs;
        tab[5 * n] = t1;
        n++;
        Hn = pmin(2.0 * Hs, c->h_max);
    }
    if (c->ref_eval(n) != 0)
        return -1;
    return n;
}

/* q_d, q_d_dot at t + H (an attempted step (t, H)) from the table, refilled on a miss */
static int ref_at(const nw_config *c, nw_state *s, double t, double H, double ref[4])
{
    const double t1 = t + H;
    const double *e;
    int i;
    while (s->ref_cur < s->ref_n && c->ref[5 * s->ref_cur] < t1)
        s->ref_cur++;
    if (!(s->ref_cur < s->ref_n && c->ref[5 * s->ref_cur] == t1)) {
        const long long n = ref_fill(c, t, H);
        if (n < 0) {
            s->ref_n = 0;
            s->ref_cur = 0;
            return 1;
        }
        s->ref_n = n;
        s->ref_cur = 0;
    }
    e = c->ref + 5 * s->ref_cur;
    for (i = 0; i < 4; i++)
        ref[i] = e[i + 1];
    return 0;
}

enum { EV_OK = 0, EV_FMU = 1, EV_STATE = 2 };

/* one evaluation of C(u): uc = the controller's u_P, out its outputs, y1 the plant's at t + H */
static int evaluate(const nw_config *c, nw_state *s, double t, double H, const double u[2],
                    const double ref1[4], int rollback, double out[4], double y1[6])
{
    const double *y0 = s->y, *ref0 = s->ref;
    double der[12], cin[8];
    if (rollback) {
        if (state_restore(c, s))
            return EV_STATE;
        s->rollbacks++;
    }
    if (c->plant.set(c->plant.comp, c->vr_pu, 2, (double *)u) > 1)
        return EV_FMU;
    if (c->plant.step(c->plant.comp, t, H, 0) > 1)
        return EV_FMU;
    s->plant_steps++;
    if (c->plant.get(c->plant.comp, c->vr_pout, 6, y1) > 1)
        return EV_FMU;
    hermite(y0[2], y0[0], y1[2], y1[0], H, der);          /* q[1] */
    hermite(y0[3], y0[1], y1[3], y1[1], H, der + 3);      /* q[2] */
    hermite(ref0[0], ref0[2], ref1[0], ref1[2], H, der + 6);  /* q_d[1] */
    hermite(ref0[1], ref0[3], ref1[1], ref1[3], H, der + 9);  /* q_d[2] */
    if (c->ctrl.set_der(c->ctrl.comp, c->vr_cder, 12, c->der_order, der) > 1)
        return EV_FMU;
    if (c->ctrl.step(c->ctrl.comp, t, H, 0) > 1)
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
    if (c->ctrl.set(c->ctrl.comp, c->vr_cin, 8, cin) > 1)
        return EV_FMU;
    if (c->ctrl.get(c->ctrl.comp, c->vr_cout, 4, out) > 1)
        return EV_FMU;
    return EV_OK;
}

enum { MS_REJECTED = 0, MS_ACCEPTED = 1, MS_STATE = 2 };

/* Newton on r(u) = u - C(u) over [t, t + H] from s->u; accepted: u, out, y1 of the converged u */
static int macro_step(const nw_config *c, nw_state *s, double t, double H, const double ref1[4],
                      double u[2], double out[4], double y1[6])
{
    int rollback = 0, it, j, ev;
    double scratch_out[4], scratch_y[6];
    u[0] = s->u[0];
    u[1] = s->u[1];
    if (state_save(c, s))
        return MS_STATE;
    for (it = 0; it < c->max_iter; it++) {
        double r[2], J[2][2], det, st0, st1;
        int failed = 0;
        s->newton_iterations++;
        ev = evaluate(c, s, t, H, u, ref1, rollback, out, y1);
        if (ev == EV_STATE)
            return MS_STATE;
        if (ev == EV_FMU)
            break;
        rollback = 1;
        r[0] = u[0] - out[0];
        r[1] = u[1] - out[1];
        if (!(isfinite(r[0]) && isfinite(r[1])))
            break;
        if (norm2(r[0], r[1]) <= c->tol * (1.0 + norm2(u[0], u[1])))
            return MS_ACCEPTED;
        for (j = 0; j < 2; j++) {
            const double du = c->fd_rel * (1.0 + fabs(u[j]));
            double up[2];
            up[0] = u[0];
            up[1] = u[1];
            up[j] = up[j] + du;
            ev = evaluate(c, s, t, H, up, ref1, 1, scratch_out, scratch_y);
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
        det = J[0][0] * J[1][1] - J[0][1] * J[1][0];
        if (det == 0.0)
            break;
        st0 = (J[1][1] * r[0] - J[0][1] * r[1]) / det;
        st1 = (J[0][0] * r[1] - J[1][0] * r[0]) / det;
        if (!(isfinite(st0) && isfinite(st1)))
            break;
        u[0] = u[0] - st0;
        u[1] = u[1] - st1;
    }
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

int nw_run(const nw_config *c, nw_state *s, double *rows, long long cap, long long max_steps,
           long long *n_rows)
{
    const double t_stop = c->T * (1.0 - 1e-14);
    long long n = 0;
    *n_rows = 0;
    if (cap < 1 || max_steps < 1) {  /* no progress possible: a caller's error, not an endless NW_MORE */
        *n_rows = 0;
        return s->error = NW_REF_FAILED;
    }
    while (s->t < t_stop) {
        const double t = s->t;
        const double Hs = pmin(s->H, c->T - t);
        double ref1[4], u[2], out[4], y1[6], *row;
        int rc, i;
        if (n >= cap || n >= max_steps) {
            *n_rows = n;
            return NW_MORE;
        }
        if (ref_at(c, s, t, Hs, ref1)) {
            s->err_t = t;
            s->err_H = Hs;
            *n_rows = n;
            return s->error = NW_REF_FAILED;
        }
        rc = macro_step(c, s, t, Hs, ref1, u, out, y1);
        if (rc == MS_STATE) {
            s->err_t = t;
            s->err_H = Hs;
            *n_rows = n;
            return s->error = NW_STATE_FAILED;
        }
        if (rc == MS_REJECTED) {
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
        interior_peak(s, s->y, y1, s->ref, ref1, t, Hs);
        s->t = t + Hs;
        s->macro_steps++;
        for (i = 0; i < 2; i++)
            s->u[i] = u[i];
        for (i = 0; i < 6; i++)
            s->y[i] = y1[i];
        for (i = 0; i < 4; i++) {
            s->out[i] = out[i];
            s->ref[i] = ref1[i];
        }
        row = rows + (size_t)n * NW_COLS;
        row[COL_T] = s->t;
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
        n++;
        for (i = 0; i < NW_COLS; i++) {
            if (!isfinite(row[i])) {
                s->err_t = s->t;
                s->err_H = Hs;
                *n_rows = n;
                return s->error = NW_NON_FINITE;
            }
        }
        s->H = pmin(2.0 * Hs, c->h_max);
    }
    *n_rows = n;
    return NW_DONE;
}

int nw_release(const nw_config *c, nw_state *s)
{
    int st = 0, r;
    if (s->state_plant != NULL) {
        r = c->plant.free_state(c->plant.comp, &s->state_plant);
        if (r != 0)
            st = r;
        s->state_plant = NULL;
    }
    if (s->state_ctrl != NULL) {
        r = c->ctrl.free_state(c->ctrl.comp, &s->state_ctrl);
        if (r != 0 && st == 0)
            st = r;
        s->state_ctrl = NULL;
    }
    return st;
}

int nw_floor(const nw_config *c, nw_state *s, double t0, double H, long long n_macro, long long n_eval)
{
    long long k, e;
    int st;
    for (k = 0; k < n_macro; k++) {
        const long long m = (k + 1) * n_eval / n_macro - k * n_eval / n_macro;
        if ((st = c->plant.get_state(c->plant.comp, &s->state_plant)) != 0)
            return st;
        if ((st = c->ctrl.get_state(c->ctrl.comp, &s->state_ctrl)) != 0)
            return st;
        for (e = 0; e < m; e++) {
            if (e > 0) {
                if ((st = c->plant.set_state(c->plant.comp, s->state_plant)) != 0)
                    return st;
                if ((st = c->ctrl.set_state(c->ctrl.comp, s->state_ctrl)) != 0)
                    return st;
            }
            if ((st = c->plant.step(c->plant.comp, t0, H, 0)) > 1)
                return st;
            if ((st = c->ctrl.step(c->ctrl.comp, t0, H, 0)) > 1)
                return st;
        }
        if ((st = c->plant.set_state(c->plant.comp, s->state_plant)) != 0)
            return st;
        if ((st = c->ctrl.set_state(c->ctrl.comp, s->state_ctrl)) != 0)
            return st;
    }
    return 0;
}

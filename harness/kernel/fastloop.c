/* fastloop: see fastloop.h. The call sequence per step k (t_k = k * h, never accumulated):
 *   0 plant fmi2GetReal(outputs)        -> row[off_pout..]
 *   1 controller fmi2SetReal(inputs)    <- row[off_cin..]   (q, I_P of call 0; reference)
 *   2 controller fmi2GetReal(outputs)   -> row[off_cout..]
 *   3 plant fmi2SetReal(u_P)            <- row[off_cout + off_u..]  (Gauss-Seidel)
 * Jacobi (libcosim's scheme): before call 1, the controller's u_P is read into u_prev (call 2:
 * its state at t_k, its inputs of t_(k-1); u_P(0) at k = 0) and set on the plant (call 3); the
 * Gauss-Seidel call 3 is then skipped.
 *   4 controller fmi2DoStep(t_k, h)
 *   5 plant fmi2DoStep(t_k, h)
 * The block's final row (the end point, steps < m) gets calls 0..2 only. */
#include "fastloop.h"

#include <string.h>

#define FAIL(call_) do { res->failed = 1; res->j = j; res->call = (call_); res->status = st; return 1; } while (0)

static int one_step(const fl_config *c, long long k, long long j, double *row, double *u_prev,
                    int full, fl_result *res)
{
    int st;
    st = c->plant.get(c->plant.comp, c->vr_pout, c->n_pout, row + c->off_pout);
    if (st > 1) FAIL(0);
    if (c->jacobi && full) {
        st = c->ctrl.get(c->ctrl.comp, c->vr_cout + c->off_u, c->n_pin, u_prev);
        if (st > 1) FAIL(2);
        st = c->plant.set(c->plant.comp, c->vr_pin, c->n_pin, u_prev);
        if (st > 1) FAIL(3);
    }
    st = c->ctrl.set(c->ctrl.comp, c->vr_cin, c->n_cin, row + c->off_cin);
    if (st > 1) FAIL(1);
    st = c->ctrl.get(c->ctrl.comp, c->vr_cout, c->n_cout, row + c->off_cout);
    if (st > 1) FAIL(2);
    if (!full) return 0;
    if (!c->jacobi) {
        st = c->plant.set(c->plant.comp, c->vr_pin, c->n_pin, row + c->off_cout + c->off_u);
        if (st > 1) FAIL(3);
    }
    {
        const double t = (double)k * c->h;
        st = c->ctrl.step(c->ctrl.comp, t, c->h, 1);
        if (st > 1) FAIL(4);
        st = c->plant.step(c->plant.comp, t, c->h, 1);
        if (st > 1) FAIL(5);
    }
    return 0;
}

static void no_failure(fl_result *res)
{
    res->failed = 0;
    res->j = 0;
    res->call = -1;
    res->status = 0;
}

int fl_block(const fl_config *cfg, long long k0, long long m, long long steps, double *buf,
             double *u_prev, fl_result *res)
{
    long long j;
    no_failure(res);
    for (j = 0; j < steps; j++) {
        if (one_step(cfg, k0 + j, j, buf + (size_t)j * cfg->width, u_prev, 1, res))
            return 1;
    }
    if (steps < m) {
        j = m - 1;
        if (one_step(cfg, k0 + j, j, buf + (size_t)j * cfg->width, u_prev, 0, res))
            return 1;
    }
    return 0;
}

int fl_bare(const fl_config *cfg, long long k0, long long steps, double *row, double *u_prev,
            fl_result *res)
{
    long long j;
    no_failure(res);
    for (j = 0; j < steps; j++) {
        if (one_step(cfg, k0 + j, j, row, u_prev, 1, res))
            return 1;
    }
    return 0;
}

int fl_time_dostep(const fl_fmu *fmu, double t0, double h, long long n)
{
    long long i;
    for (i = 0; i < n; i++) {
        int st = fmu->step(fmu->comp, t0 + (double)i * h, h, 1);
        if (st > 1) return st;
    }
    return 0;
}

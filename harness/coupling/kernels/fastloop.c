/* fastloop: see fastloop.h. The call sequence per step k (t_k = k * h, never accumulated; the
 * names of FMI 2.0, for an FMI 3.0 FMU fmi3GetFloat64, fmi3SetFloat64, fmi3DoStep):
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

#include <math.h>
#include <string.h>

/* the FMU's get / set / doStep, of its version */
static int fl_get(const fl_fmu *f, const unsigned int *vr, size_t n, double *v)
{
    if (f->fmi == 3)
        return (int)f->get.v3(f->comp, vr, n, v, n);
    return (int)f->get.v2(f->comp, vr, n, v);
}

static int fl_set(const fl_fmu *f, const unsigned int *vr, size_t n, const double *v)
{
    if (f->fmi == 3)
        return (int)f->set.v3(f->comp, vr, n, v, n);
    return (int)f->set.v2(f->comp, vr, n, v);
}

static int fl_step(const fl_fmu *f, double t, double h)
{
    if (f->fmi == 3) {
        fmi3Boolean event = fmi3False, terminate = fmi3False, early = fmi3False;
        fmi3Float64 last = t;
        const int st = (int)f->step.v3(f->comp, t, h, fmi3True, &event, &terminate, &early, &last);
        return st <= 1 && (terminate || early) ? 2 : st;  /* not at t + h: as fmi2Discard */
    }
    return (int)f->step.v2(f->comp, t, h, fmi2True);
}

#define FAIL(call_) do { res->failed = 1; res->j = j; res->call = (call_); res->status = st; return 1; } while (0)

static int one_step(const fl_config *c, long long k, long long j, double *row, double *u_prev,
                    int full, fl_result *res)
{
    int st;
    st = fl_get(&c->plant, c->vr_pout, c->n_pout, row + c->off_pout);
    if (st > 1) FAIL(0);
    if (c->jacobi && full) {
        st = fl_get(&c->ctrl, c->vr_cout + c->off_u, c->n_pin, u_prev);
        if (st > 1) FAIL(2);
        st = fl_set(&c->plant, c->vr_pin, c->n_pin, u_prev);
        if (st > 1) FAIL(3);
    }
    st = fl_set(&c->ctrl, c->vr_cin, c->n_cin, row + c->off_cin);
    if (st > 1) FAIL(1);
    st = fl_get(&c->ctrl, c->vr_cout, c->n_cout, row + c->off_cout);
    if (st > 1) FAIL(2);
    if (!full) return 0;
    if (!c->jacobi) {
        st = fl_set(&c->plant, c->vr_pin, c->n_pin, row + c->off_cout + c->off_u);
        if (st > 1) FAIL(3);
    }
    {
        const double t = (double)k * c->h;
        st = fl_step(&c->ctrl, t, c->h);
        if (st > 1) FAIL(4);
        st = fl_step(&c->plant, t, c->h);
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

static void copy_ref(const fl_stats *st, long long j, double *row)
{
    double *r = row + st->off_ref;
    r[0] = st->qd[j];
    r[1] = st->qd[st->ld + (size_t)j];
    r[2] = st->qdd[j];
    r[3] = st->qdd[st->ld + (size_t)j];
}

/* the running statistics of a block (fl_stats), in locals the FMU calls cannot alias */
typedef struct {
    double *mx;           /* width: max |value| so far, NaN ignored */
    double *nan;          /* width: NaN once a NaN is seen, else 0 */
    double *nrm;
    double best;          /* the largest nrm so far (NaN once one is NaN) */
    long long j_best;
} fl_acc;

/* the statistics of one complete row j (see fastloop.h); branch-free over the columns */
static void row_stats(size_t width, const fl_stats *st, fl_acc *acc, long long j, const double *row)
{
    double *restrict mx = acc->mx;
    double *restrict nan = acc->nan;
    size_t c;
    double e1, e2, v;
    for (c = 0; c + 2 <= width; c += 2) {  /* in pairs: one SSE2 operation each */
        const double a0 = fabs(row[c]), a1 = fabs(row[c + 1]);
        mx[c] = a0 > mx[c] ? a0 : mx[c];
        mx[c + 1] = a1 > mx[c + 1] ? a1 : mx[c + 1];
        nan[c] = a0 != a0 ? a0 : nan[c];
        nan[c + 1] = a1 != a1 ? a1 : nan[c + 1];
    }
    if (c < width) {
        const double a = fabs(row[c]);
        mx[c] = a > mx[c] ? a : mx[c];
        nan[c] = a != a ? a : nan[c];
    }
    e1 = row[st->col_q[0]] - row[st->col_qd[0]];
    e2 = row[st->col_q[1]] - row[st->col_qd[1]];
    e1 = e1 * e1;
    e2 = e2 * e2;
    v = sqrt(e1 + e2);
    acc->nrm[j] = v;
    /* np.argmax: the first largest, or the first NaN */
    if (acc->j_best < 0 || (acc->best == acc->best && (v > acc->best || v != v))) {
        acc->best = v;
        acc->j_best = j;
    }
}

static int stats_row(const fl_config *cfg, long long k0, long long j, long long m, int full, double *buf,
                     double *u_prev, const fl_stats *st, fl_acc *acc, fl_result *res)
{
    double *row = buf + (size_t)j * cfg->width;
    long long i;
    copy_ref(st, j, row);
    if (one_step(cfg, k0 + j, j, row, u_prev, full, res)) {
        for (i = j + 1; i < m; i++)
            copy_ref(st, i, buf + (size_t)i * cfg->width);
        return 1;
    }
    row_stats(cfg->width, st, acc, j, row);
    return 0;
}

static int stats_rows(const fl_config *cfg, long long k0, long long m, long long steps, double *buf,
                      double *u_prev, fl_stats *st, fl_acc *acc, fl_result *res)
{
    long long j;
    for (j = 0; j < steps; j++) {
        if (stats_row(cfg, k0, j, m, 1, buf, u_prev, st, acc, res))
            return 1;
    }
    if (steps < m) {
        for (j = steps; j < m - 1; j++) {  /* none in the master's use (steps is m or m - 1) */
            copy_ref(st, j, buf + (size_t)j * cfg->width);
            row_stats(cfg->width, st, acc, j, buf + (size_t)j * cfg->width);
        }
        if (stats_row(cfg, k0, m - 1, m, 0, buf, u_prev, st, acc, res))
            return 1;
    }
    return 0;
}

int fl_block_stats(const fl_config *cfg, long long k0, long long m, long long steps, double *buf,
                   double *u_prev, fl_stats *st, fl_result *res)
{
    const size_t w = cfg->width ? cfg->width : 1;
    double mx[w];
    double nan[w];
    fl_acc acc;
    size_t c;
    int failed;
    no_failure(res);
    for (c = 0; c < w; c++) {
        mx[c] = 0.0;
        nan[c] = 0.0;
    }
    acc.mx = mx;
    acc.nan = nan;
    acc.nrm = st->nrm;
    acc.best = -1.0;
    acc.j_best = -1;
    failed = stats_rows(cfg, k0, m, steps, buf, u_prev, st, &acc, res);
    for (c = 0; c < cfg->width; c++)
        st->amax[c] = nan[c] != nan[c] ? nan[c] : mx[c];
    st->max_nrm = acc.best;
    st->j_max = acc.j_best;
    st->rows = failed ? res->j : m;
    return failed;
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

int fl_bare_ref(const fl_config *cfg, long long k0, long long steps, double *row, const double *qd,
                const double *qdd, size_t ld, size_t off_ref, double *u_prev, fl_result *res)
{
    long long j;
    double *r = row + off_ref;
    no_failure(res);
    for (j = 0; j < steps; j++) {
        r[0] = qd[j];
        r[1] = qd[ld + (size_t)j];
        r[2] = qdd[j];
        r[3] = qdd[ld + (size_t)j];
        if (one_step(cfg, k0 + j, j, row, u_prev, 1, res))
            return 1;
    }
    return 0;
}

int fl_time_dostep(const fl_fmu *fmu, double t0, double h, long long n)
{
    long long i;
    for (i = 0; i < n; i++) {
        int st = fl_step(fmu, t0 + (double)i * h, h);
        if (st > 1) return st;
    }
    return 0;
}

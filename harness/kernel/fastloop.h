/* fastloop: the master's inner stepping loop in C (see harness/fastloop.py, harness/master.py).
 *
 * It calls the FMUs' own fmi2GetReal / fmi2SetReal / fmi2DoStep (the function pointers of the
 * libraries fmpy loaded) in exactly the order of the Python reference loop of harness/master.py,
 * writing every value into the same row-major block buffer (W doubles per step).
 */
#ifndef FASTLOOP_H
#define FASTLOOP_H

#include <stddef.h>

typedef int (*fl_getset)(void *c, const unsigned int *vr, size_t nvr, double *value);
typedef int (*fl_dostep)(void *c, double t, double h, int no_set_prior_state);

typedef struct {
    void *comp;       /* fmi2Component */
    fl_getset get;    /* fmi2GetReal */
    fl_getset set;    /* fmi2SetReal (const double *, same ABI) */
    fl_dostep step;   /* fmi2DoStep */
} fl_fmu;

typedef struct {
    fl_fmu plant, ctrl;
    const unsigned int *vr_pout;  /* 6: plant outputs read every step */
    const unsigned int *vr_cin;   /* 8: controller inputs */
    const unsigned int *vr_cout;  /* 4: controller outputs */
    const unsigned int *vr_pin;   /* 2: plant inputs (u_P) */
    size_t n_pout, n_cin, n_cout, n_pin;
    size_t width;                 /* doubles per buffer row */
    size_t off_pout, off_cin, off_cout;  /* column offsets in a row */
    size_t off_u;                 /* offset of u_P inside the controller outputs */
    double h;
    int jacobi;                   /* 0: Gauss-Seidel, 1: plant gets u_P(t_{k-1}) */
} fl_config;

/* result of a block: failed = 0 on success, else 1 with the row, call index (0..5) and status */
typedef struct {
    int failed;
    long long j;
    int call;
    int status;
} fl_result;

/* Rows 0 .. m-1 of buf are the steps k0 .. k0+m-1; the first `steps` rows get a full step,
 * a row m-1 beyond them (steps < m) only the reads (the final point T). u_prev: the held
 * u_P for Jacobi (n_pin doubles; in: u_P(t_{k0-1}) or u_P(0), out: the last u_P read). */
int fl_block(const fl_config *cfg, long long k0, long long m, long long steps, double *buf,
             double *u_prev, fl_result *res);

/* The C-loop limit for the benchmark: the same calls, no recording (one row of scratch). */
int fl_bare(const fl_config *cfg, long long k0, long long steps, double *row, double *u_prev,
            fl_result *res);

/* n calls of fmu.step(t0 + i h, h) alone; returns the first status > 1 or 0 */
int fl_time_dostep(const fl_fmu *fmu, double t0, double h, long long n);

#endif

/* fastloop: the master's inner stepping loop in C (see harness/coupling/kernels/fastloop.py, harness/coupling/explicit.py).
 *
 * It calls the FMUs' own fmi2GetReal / fmi2SetReal / fmi2DoStep, or for an FMI 3.0 FMU
 * fmi3GetFloat64 / fmi3SetFloat64 / fmi3DoStep (the function pointers of the libraries fmpy
 * loaded) in exactly the order of the Python reference loop of harness/coupling/explicit.py,
 * writing every value into the same row-major block buffer (W doubles per step).
 */
#ifndef FASTLOOP_H
#define FASTLOOP_H

#include <stddef.h>

#include "fmi2FunctionTypes.h"  /* the FMI headers of both versions (fmpy's c-code folder) */
#include "fmi3FunctionTypes.h"

/* One FMU's functions, FMI 2.0 or FMI 3.0 (fmi): the kernel branches on the version at each call
 * (fl_get, fl_set, fl_step in fastloop.c). An FMI 3.0 get/set passes nValues = the number of
 * value references (scalar variables); an fmi3DoStep that returns early or asks to terminate has
 * not reached t + h and counts as a failed call with status 2 (fmi2Discard). */
typedef struct {
    void *comp;       /* fmi2Component / fmi3Instance */
    union { fmi2GetRealTYPE *v2; fmi3GetFloat64TYPE *v3; } get;
    union { fmi2SetRealTYPE *v2; fmi3SetFloat64TYPE *v3; } set;
    union { fmi2DoStepTYPE *v2; fmi3DoStepTYPE *v3; } step;
    int fmi;          /* 2 or 3 */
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

/* What fl_block_stats does beside the FMI calls of each row (all row and column indices are
 * buffer columns): before the row's calls it copies the reference into row[off_ref .. off_ref+3]
 * (q_d[1], q_d[2], q_d_dot[1], q_d_dot[2] of the row: qd[i * ld + j], qdd[i * ld + j] for joint
 * i = 0, 1 and block row j); after the row's calls, with the row complete, the per-block results
 * the master otherwise takes with numpy, computed as numpy does (IEEE double, no contraction:
 * built with -ffp-contract=off, so bitwise the same):
 *   amax[c]  = max over the complete rows of |row[c]|, c < width; NaN once a NaN occurs (numpy's
 *              np.abs(blk[:rows]).max(axis=0)); 0 with no complete row
 *   nrm[j]   = sqrt(e1*e1 + e2*e2), e_i = row[col_q[i]] - row[col_qd[i]] (||q_tilde||)
 *   j_max    = the first row of the largest nrm, or of the first NaN (np.argmax); -1 with none
 *   max_nrm  = nrm[j_max]
 *   rows     = the complete rows: m on success, the failed row j on failure
 * On a failure at row j the rows j+1 .. m-1 still get their reference (as the Python loop,
 * which stores the whole block's reference first). */
typedef struct {
    const double *qd, *qdd;       /* in: the reference, 2 rows of ld doubles each */
    size_t ld;
    size_t off_ref;
    size_t col_q[2], col_qd[2];
    double *amax;                 /* out: width doubles */
    double *nrm;                  /* out: m doubles */
    double max_nrm;               /* out */
    long long j_max;              /* out */
    long long rows;               /* out */
} fl_stats;

/* fl_block with the reference copied in and the statistics above taken while stepping. */
int fl_block_stats(const fl_config *cfg, long long k0, long long m, long long steps, double *buf,
                   double *u_prev, fl_stats *st, fl_result *res);

/* The same calls, no recording (one row of scratch, whose reference columns stay 0: the
 * controller gets q_d = q_d_dot = 0; the benchmark's limit is fl_bare_ref). */
int fl_bare(const fl_config *cfg, long long k0, long long steps, double *row, double *u_prev,
            fl_result *res);

/* fl_bare with the controller's reference as data: before step j the row's columns off_ref ..
 * off_ref+3 get qd[j], qd[ld + j], qdd[j], qdd[ld + j] (the same inputs as fl_block_stats gives
 * the controller, so the FMUs do the same work; fl_bare leaves them 0: q_d = 0). */
int fl_bare_ref(const fl_config *cfg, long long k0, long long steps, double *row, const double *qd,
                const double *qdd, size_t ld, size_t off_ref, double *u_prev, fl_result *res);

/* n calls of the FMU's doStep(t0 + i h, h) alone; returns the first status > 1 or 0 */
int fl_time_dostep(const fl_fmu *fmu, double t0, double h, long long n);

#endif

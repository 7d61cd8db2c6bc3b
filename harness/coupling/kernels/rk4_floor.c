#define _POSIX_C_SOURCE 199309L
/* The compute floor of the plant FMU's fmi2DoStep (harness/tools/bench.py): N calls of the generated
 * RK4 sub-step rled_rk4 (4 evaluations of the right-hand side) alone, compiled from the plant
 * FMU's own sources/rled_gen.c with the same flags as the benchmark kernel. */
#include <stddef.h>
#include <string.h>
#include <time.h>

#include "rled_gen.h"

static long long nnz_in(casadi_int i)
{
    const casadi_int *sp = rled_rk4_sparsity_in(i);
    /* CasADi's compact form: {nrow, ncol, 1} when dense, else {nrow, ncol, colind[ncol + 1], row[nnz]}
     * with colind[0] = 0 */
    if (sp[2] == 1) return (long long)(sp[0] * sp[1]);
    return (long long)sp[2 + sp[1]];
}

/* n_in: sizes of the 5 inputs written to sizes[]; returns 0 */
int fl_rk4_sizes(long long *sizes)
{
    for (casadi_int i = 0; i < 5; i++) sizes[i] = nnz_in(i);
    return 0;
}

/* n RK4 sub-steps from x0 (6 states) with u, tau, p, dt; returns the elapsed seconds, the final
 * state in x0 (so the work cannot be optimised away) */
double fl_rk4_time(long long n, double *x0, const double *u, const double *tau, const double *p, double dt)
{
    double x[64], xn[64];
    const long long nx = nnz_in(0);
    if (nx > 64) return -1.0;
    struct timespec a, b;
    memcpy(x, x0, (size_t)nx * sizeof(double));
    clock_gettime(CLOCK_MONOTONIC, &a);
    for (long long k = 0; k < n; k++) {
        const casadi_real *arg[rled_rk4_SZ_ARG] = {x, u, tau, p, &dt};
        casadi_real *res[rled_rk4_SZ_RES] = {xn};
        rled_rk4(arg, res, NULL, NULL, 0);
        memcpy(x, xn, (size_t)nx * sizeof(double));
    }
    clock_gettime(CLOCK_MONOTONIC, &b);
    memcpy(x0, x, (size_t)nx * sizeof(double));
    return (double)(b.tv_sec - a.tv_sec) + 1e-9 * (double)(b.tv_nsec - a.tv_nsec);
}

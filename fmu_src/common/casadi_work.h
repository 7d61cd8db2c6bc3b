/* Per-instance work memory for calling CasADi-generated functions (no global state). */
#ifndef CASADI_WORK_H
#define CASADI_WORK_H

#include <stddef.h>

typedef int (*cas_eval_fn)(const double **arg, double **res, long long int *iw, double *w, int mem);
typedef int (*cas_work_fn)(long long int *sz_arg, long long int *sz_res, long long int *sz_iw,
                           long long int *sz_w);

typedef struct {
    const double **arg;
    double **res;
    long long int *iw;
    double *w;
} cas_work;

/* Allocate enough for every function whose work query is in fns[0..n). 0 on success. */
int cas_work_alloc(cas_work *cw, const cas_work_fn *fns, size_t n);
void cas_work_free(cas_work *cw);

/* Evaluate f with n_in inputs and n_out outputs; returns f's status (0 = fine). */
int cas_call(cas_work *cw, cas_eval_fn f, const double *const *in, size_t n_in, double *const *out,
             size_t n_out);

#endif

#include "casadi_work.h"

#include <stdlib.h>

int cas_work_alloc(cas_work *cw, const cas_work_fn *fns, size_t n) {
    long long int n_arg = 1, n_res = 1, n_iw = 1, n_w = 1;
    for (size_t i = 0; i < n; i++) {
        long long int a = 0, r = 0, iw = 0, w = 0;
        if (fns[i](&a, &r, &iw, &w) != 0) return -1;
        if (a > n_arg) n_arg = a;
        if (r > n_res) n_res = r;
        if (iw > n_iw) n_iw = iw;
        if (w > n_w) n_w = w;
    }
    cw->arg = (const double **)calloc((size_t)n_arg, sizeof(double *));
    cw->res = (double **)calloc((size_t)n_res, sizeof(double *));
    cw->iw = (long long int *)calloc((size_t)n_iw, sizeof(long long int));
    cw->w = (double *)calloc((size_t)n_w, sizeof(double));
    if (cw->arg == NULL || cw->res == NULL || cw->iw == NULL || cw->w == NULL) {
        cas_work_free(cw);
        return -1;
    }
    return 0;
}

void cas_work_free(cas_work *cw) {
    free((void *)cw->arg);
    free(cw->res);
    free(cw->iw);
    free(cw->w);
    cw->arg = NULL;
    cw->res = NULL;
    cw->iw = NULL;
    cw->w = NULL;
}

int cas_call(cas_work *cw, cas_eval_fn f, const double *const *in, size_t n_in, double *const *out,
             size_t n_out) {
    for (size_t i = 0; i < n_in; i++) cw->arg[i] = in[i];
    for (size_t i = 0; i < n_out; i++) cw->res[i] = out[i];
    return f(cw->arg, cw->res, cw->iw, cw->w, 0);
}

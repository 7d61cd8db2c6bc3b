#define _POSIX_C_SOURCE 199309L
/* The compute floor of the controller FMU's fmi2DoStep with held inputs (harness/tools/bench.py):
 * N times the arithmetic of a step, compiled from the controller FMU's own sources/oya_eqs.c:
 * the observer at the new inputs (oya_observer_at, (15)) and its exact advance over h
 * (oya_advance). The law's constants (oya_law_init) are made once, as the FMU makes them at
 * initialisation. */
#include <string.h>
#include <time.h>

#include "oya_eqs.h"

/* g: gamma_s, gamma_e, gamma_I; d: beta, rho_Pm_hat, R_hat[2], K_PN_hat[2], Ke_hat[2], u_bar[2];
 * qt: the held q_tilde; returns the elapsed seconds, w and int_s_hat into wi (4 doubles, so the
 * work cannot be optimised away) */
double fl_ctrl_time(long long n, const double *g, const double *d, const double *qt, double h, double *wi)
{
    struct timespec a, b;
    double w[OYA_N] = {wi[0], wi[1]}, integ[OYA_N] = {wi[2], wi[3]}, qt_prev[OYA_N] = {qt[0], qt[1]};
    const oya_gains k = {g[0], g[1], g[2]};
    oya_law law;
    oya_law_init(&law, d[0], k, d[1], &d[2], &d[4], &d[6], &d[8]);
    clock_gettime(CLOCK_MONOTONIC, &a);
    for (long long i = 0; i < n; i++) {
        double w_now[OYA_N], s_hat[OYA_N], w_next[OYA_N];
        oya_observer_at(&law, w, qt_prev, qt, w_now, s_hat);
        oya_advance(&law, h, w_now, qt, w_next, integ);
        memcpy(w, w_next, sizeof w);
    }
    clock_gettime(CLOCK_MONOTONIC, &b);
    wi[0] = w[0];
    wi[1] = w[1];
    wi[2] = integ[0];
    wi[3] = integ[1];
    return (double)(b.tv_sec - a.tv_sec) + 1e-9 * (double)(b.tv_nsec - a.tv_nsec);
}

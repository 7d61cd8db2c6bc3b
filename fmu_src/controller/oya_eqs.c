#include "oya_eqs.h"

#include <math.h>

oya_gains oya_gains_29(double beta, double gamma_0, const double gs[4], const double ge[5],
                       const double gI[5], double rho_l) {
    oya_gains k;
    const double b = beta, g0 = gamma_0;
    /* gains (29) */
    k.gamma_s = gs[0] * g0 * b * b + gs[1] * g0 * b + gs[2] * b + gs[3];
    k.gamma_e = ge[0] * k.gamma_s + ge[1] * g0 * b * b + ge[2] * g0 * b + ge[3] * b + ge[4];
    k.gamma_I = gI[0] * k.gamma_s + gI[1] * k.gamma_e + gI[2] * b * b + 0.25 * rho_l * b + gI[3] +
                gI[4] / (k.gamma_s * k.gamma_s);
    return k;
}

void oya_law_init(oya_law *law, double beta, oya_gains k, double rho_Pm_hat, const double R_hat[OYA_N],
                  const double K_PN_hat[OYA_N], const double Ke_hat[OYA_N], const double u_bar[OYA_N]) {
    law->beta = beta;
    law->k = k;
    law->rho_Pm_hat = rho_Pm_hat;
    for (int i = 0; i < OYA_N; i++) {
        /* Gamma_I of (30), with K_N_hat = K_PN_hat / rho_Pm_hat from (3) */
        law->Gamma_I[i] = (k.gamma_I + R_hat[i]) * rho_Pm_hat / K_PN_hat[i];
        law->Ke_hat[i] = Ke_hat[i];
        law->u_bar[i] = u_bar[i];
    }
}

void oya_observer_at(const oya_law *law, const double w_prev[OYA_N], const double qt_prev[OYA_N],
                     const double qt[OYA_N], double w_now[OYA_N], double s_hat[OYA_N]) {
    const double c = (law->k.gamma_e + 1.0) / law->beta;
    for (int i = 0; i < OYA_N; i++) {
        /* observer (15): s_hat = (c + 1) q_tilde + s_e = q_tilde + w, s_e continuous */
        w_now[i] = w_prev[i] + c * (qt[i] - qt_prev[i]);
        s_hat[i] = qt[i] + w_now[i];
    }
}

void oya_control_30(const oya_law *law, const double s_hat[OYA_N], const double int_s_hat[OYA_N],
                    const double I[OYA_N], const double dg[OYA_N], const double q_d_dot[OYA_N],
                    double u_P[OYA_N]) {
    const double bgs = law->beta * law->k.gamma_s;
    for (int i = 0; i < OYA_N; i++) {
        /* control law (30); Gamma_I g_hat(q) with g_hat = dg / rho_Pm_hat, from (3) */
        const double g_hat = dg[i] / law->rho_Pm_hat;
        const double u = -bgs * law->Gamma_I[i] * (s_hat[i] + int_s_hat[i]) - law->k.gamma_I * I[i] +
                         law->Gamma_I[i] * g_hat + law->Ke_hat[i] * q_d_dot[i];
        u_P[i] = u + law->u_bar[i];
    }
}

void oya_advance(const oya_law *law, double h, const double w_now[OYA_N], const double qt[OYA_N],
                 double w_next[OYA_N], double int_s_hat[OYA_N]) {
    const double ge = law->k.gamma_e;
    const double em1 = expm1(-ge * h);        /* e^(-gamma_e h) - 1, exact for tiny h too */
    for (int i = 0; i < OYA_N; i++) {
        /* (15) with q_tilde held: w' = -gamma_e w, s_hat = q_tilde + w */
        int_s_hat[i] += qt[i] * h - w_now[i] * em1 / ge;
        w_next[i] = w_now[i] * (1.0 + em1);
    }
}

/* phi_k(z) = sum_j z^j / (j + k)!, k = 0..N_PHI-1: the series for |z| < 2 (where the recurrence
 * would cancel), else phi_0 = e^z and phi_{k+1} = (phi_k - 1/k!) / z. */
#define N_PHI (OYA_POLY_ORDER + 2)
static void phi_functions(double z, double phi[N_PHI]) {
    if (fabs(z) < 2.0) {
        for (int k = 0; k < N_PHI; k++) {
            double term = 1.0, sum = 0.0;
            for (int j = 1; j <= k; j++) term /= j; /* 1/k! */
            for (int j = 0; j < 60 && fabs(term) > 1e-300; j++) {
                sum += term;
                term *= z / (double)(j + k + 1);
            }
            phi[k] = sum;
        }
    } else {
        double fact = 1.0; /* k! */
        phi[0] = exp(z);
        for (int k = 0; k + 1 < N_PHI; k++) {
            phi[k + 1] = (phi[k] - 1.0 / fact) / z;
            fact *= (double)(k + 1);
        }
    }
}

void oya_advance_poly(const oya_law *law, double h, const double w_now[OYA_N], const double qt[OYA_N],
                      const double a[OYA_N][OYA_POLY_ORDER], double w_next[OYA_N], double int_s_hat[OYA_N],
                      double qt_end[OYA_N]) {
    const double ge = law->k.gamma_e, c = (ge + 1.0) / law->beta;
    double phi[N_PHI];
    phi_functions(-ge * h, phi);
    for (int i = 0; i < OYA_N; i++) {
        /* (15) in w: w' = -gamma_e w + c q_tilde'(tau), q_tilde' = sum_k k a_k tau^(k-1):
         *   w(h)       = e^(-gamma_e h) w + c sum_k k! a_k h^k phi_k
         *   int_0^h w  = h phi_1 w + c sum_k k! a_k h^(k+1) phi_(k+1)
         *   int_0^h q_tilde = qt h + sum_k a_k h^(k+1) / (k+1)                                */
        double w = phi[0] * w_now[i], iw = h * phi[1] * w_now[i], iq = qt[i] * h, end = qt[i];
        double hk = 1.0, kfact = 1.0;
        for (int k = 1; k <= OYA_POLY_ORDER; k++) {
            const double ak = a[i][k - 1];
            hk *= h;
            kfact *= k;
            w += c * kfact * ak * hk * phi[k];
            iw += c * kfact * ak * hk * h * phi[k + 1];
            iq += ak * hk * h / (k + 1);
            end += ak * hk;
        }
        w_next[i] = w;
        int_s_hat[i] += iq + iw;
        qt_end[i] = end;
    }
}

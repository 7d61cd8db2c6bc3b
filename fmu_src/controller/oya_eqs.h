/* The equations of the controller of Oya, Su, Kobayashi (2004), Theorem 1: gains (29), observer
 * (15), control law (30). Pure functions of their arguments, no FMI. See docs in README.md
 * ("Controller") for the state coordinates and the exact discretisation. */
#ifndef OYA_EQS_H
#define OYA_EQS_H

#define OYA_N 2

typedef struct {
    double gamma_s, gamma_e, gamma_I;
} oya_gains;

/* gains (29); gs = gamma_s1..4, ge = gamma_e1..5, gI = gamma_I1..5 */
oya_gains oya_gains_29(double beta, double gamma_0, const double gs[4], const double ge[5],
                       const double gI[5], double rho_l);

/* What (30) needs, fixed at initialisation. */
typedef struct {
    double beta;
    oya_gains k;
    double rho_Pm_hat;         /* normalisation (3) of the nominal model */
    double Gamma_I[OYA_N];     /* (gamma_I + R_hat) K_N_hat^-1, K_N_hat = K_PN_hat / rho_Pm_hat */
    double Ke_hat[OYA_N];
    double u_bar[OYA_N];
} oya_law;

void oya_law_init(oya_law *law, double beta, oya_gains k, double rho_Pm_hat, const double R_hat[OYA_N],
                  const double K_PN_hat[OYA_N], const double Ke_hat[OYA_N], const double u_bar[OYA_N]);

/* The observer's coordinate w = s_e + ((gamma_e + 1)/beta) q_tilde, so that s_hat = q_tilde + w.
 * w decays as exp(-gamma_e t) while q_tilde is held, and jumps by ((gamma_e + 1)/beta) times
 * the jump of q_tilde at a communication point (s_e itself is continuous). Unlike s_e, w does
 * not cancel against a large multiple of q_tilde, so s_hat keeps full precision at large beta.
 * s_e(0) = -((gamma_e + 1)/beta) q_tilde(0) of (15) is w(0) = 0. */
void oya_observer_at(const oya_law *law, const double w_prev[OYA_N], const double qt_prev[OYA_N],
                     const double qt[OYA_N], double w_now[OYA_N], double s_hat[OYA_N]);

/* u_P = u + u_bar with u of (30); dg = g_P_hat(q) - g_P_hat(q(0)) (un-normalised), I = I_P - I_P(0) */
void oya_control_30(const oya_law *law, const double s_hat[OYA_N], const double int_s_hat[OYA_N],
                    const double I[OYA_N], const double dg[OYA_N], const double q_d_dot[OYA_N],
                    double u_P[OYA_N]);

/* Exact solution of (15) over a step of length h with q_tilde held at qt: advances w and the
 * integral of s_hat. w_now, s_hat as returned by oya_observer_at for that qt. */
void oya_advance(const oya_law *law, double h, const double w_now[OYA_N], const double qt[OYA_N],
                 double w_next[OYA_N], double int_s_hat[OYA_N]);

/* Highest order of input derivative the observer integrates exactly (q_tilde cubic in a step). */
#define OYA_POLY_ORDER 3

/* As oya_advance, for q_tilde(t + tau) = qt + sum_k a[i][k-1] tau^k over the step (k = 1..3:
 * a is the k-th derivative / k!). Exact: w' = -gamma_e w + ((gamma_e+1)/beta) q_tilde'(tau) is
 * linear with a polynomial forcing, solved with the phi-functions of exponential integrators.
 * qt_end receives q_tilde(t + h), the value the observer saw last. */
void oya_advance_poly(const oya_law *law, double h, const double w_now[OYA_N], const double qt[OYA_N],
                      const double a[OYA_N][OYA_POLY_ORDER], double w_next[OYA_N], double int_s_hat[OYA_N],
                      double qt_end[OYA_N]);

#endif

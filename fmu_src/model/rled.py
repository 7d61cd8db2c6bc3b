"""The two-link RLED arm of eqs. (1)-(2), written once, symbolically, with CasADi.

Everything downstream comes from here: the C code of the plant FMU (right-hand side, RK4 step,
holding current), the nominal model the controller FMU evaluates (M_P_hat, g_P_hat) and, in the
harness, the constants of the error bound (40). No term of the dynamics is typed in by hand: the inertia matrix
is the Hessian of the kinetic energy, the Coriolis matrix comes from the Christoffel symbols and
gravity is the gradient of the potential energy.

Conventions (docs/paper.md): vertical plane, gravity g along -y, q1 measured from the
horizontal, q2 relative to link 1; I1, I2 are the link inertias about their centres of mass; the
actuator inertia J is added on the diagonal of M_P; the end-effector is a point mass at the tip.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import casadi as ca

# Parameter vector p, in this order, everywhere (C code and Python). The names are the plant
# FMU's variable names (modelDescription/plant.toml).
PARAM_NAMES: tuple[str, ...] = (
    "l1", "l2", "lc1", "lc2", "m1", "m2", "I1", "I2", "m_e", "g",
    "J[1]", "J[2]", "L[1]", "L[2]", "R[1]", "R[2]",
    "K_e[1]", "K_e[2]", "K_PN[1]", "K_PN[2]",
)
N_P = len(PARAM_NAMES)
N_Q = 2
N_X = 3 * N_Q  # x = [q, q_dot, I_P]


@dataclass(frozen=True)
class Symbols:
    q: ca.SX
    q_dot: ca.SX
    p: ca.SX

    def par(self, name: str) -> ca.SX:
        return self.p[PARAM_NAMES.index(name)]

    def diag(self, base: str) -> ca.SX:
        return ca.diag(ca.vertcat(self.par(f"{base}[1]"), self.par(f"{base}[2]")))


def make_symbols() -> Symbols:
    return Symbols(q=ca.SX.sym("q", N_Q), q_dot=ca.SX.sym("q_dot", N_Q), p=ca.SX.sym("p", N_P))


def kinetic_energy(s: Symbols, cos_q2: ca.SX) -> ca.SX:
    """Kinetic energy of the links and the end-effector (without J), with cos_q2 standing for
    cos(q2): the points' speeds, not their positions. Link 1's centre moves at w1 lc1. A point of
    link 2 at distance r from the elbow moves with the elbow (speed w1 l1, across link 1) plus
    w2 r across link 2, and the two directions are q2 apart, so |v|^2 = (w1 l1)^2
    + 2 (w1 l1)(w2 r) cos(q2) + (w2 r)^2 (the law of cosines; w1 = q1_dot, w2 = q1_dot + q2_dot).
    From absolute positions the same energy carries cos(q1)^2 + sin(q1)^2 and cos(q2)^2 + sin(q2)^2
    terms that only cancel numerically, and the generated RK4 step had 2.9x the operations."""
    l1, lc1, lc2, l2 = s.par("l1"), s.par("lc1"), s.par("lc2"), s.par("l2")
    m1, m2, me = s.par("m1"), s.par("m2"), s.par("m_e")
    I1, I2 = s.par("I1"), s.par("I2")
    w1 = s.q_dot[0]
    w2 = s.q_dot[0] + s.q_dot[1]

    def link2_speed2(r: ca.SX) -> ca.SX:
        return (w1 * l1) ** 2 + 2 * (w1 * l1) * (w2 * r) * cos_q2 + (w2 * r) ** 2

    return 0.5 * (
        m1 * (w1 * lc1) ** 2 + I1 * w1**2
        + m2 * link2_speed2(lc2) + I2 * w2**2
        + me * link2_speed2(l2)
    )


def potential_energy(s: Symbols) -> ca.SX:
    """g times the heights of the masses, sin(q1 + q2) by the addition theorem: the sines and
    cosines of q1 and q2 are all the model's trigonometry."""
    l1, lc1, lc2, l2 = s.par("l1"), s.par("lc1"), s.par("lc2"), s.par("l2")
    m1, m2, me, g = s.par("m1"), s.par("m2"), s.par("m_e"), s.par("g")
    c1, s1, c2, s2 = ca.cos(s.q[0]), ca.sin(s.q[0]), ca.cos(s.q[1]), ca.sin(s.q[1])
    s12 = s1 * c2 + c1 * s2  # sin(q1 + q2)
    return g * (m1 * lc1 * s1 + m2 * (l1 * s1 + lc2 * s12) + me * (l1 * s1 + l2 * s12))


def energies(s: Symbols) -> tuple[ca.SX, ca.SX]:
    """Kinetic energy of the links and the end-effector (without J) and potential energy."""
    return kinetic_energy(s, ca.cos(s.q[1])), potential_energy(s)


def mass_matrix(s: Symbols) -> ca.SX:
    """M_P(q) = D_P(q) + J, (1): D_P the Hessian of the kinetic energy in q_dot. It is affine in
    cos(q2), D_P = D0 + D1 cos(q2), both taken from the Hessian (and the affinity checked), so the
    generated code computes D0, D1 (parameters alone) once per call, not at every RK4 stage."""
    c = ca.SX.sym("cos_q2")
    D = ca.hessian(kinetic_energy(s, c), s.q_dot)[0]
    D1 = ca.jacobian(ca.vec(D), c)
    if ca.depends_on(D1, c) or ca.depends_on(D, s.q):
        raise ValueError("the kinetic energy is not affine in cos(q2)")
    D0 = ca.substitute(D, c, ca.SX(0.0))
    return D0 + ca.reshape(D1, N_Q, N_Q) * ca.cos(s.q[1]) + s.diag("J")


def coriolis_matrix(s: Symbols) -> ca.SX:
    """B_P(q, q_dot) from the Christoffel symbols of M_P (so M_P_dot - 2 B_P is skew)."""
    M = mass_matrix(s)
    n = N_Q
    dM = [ca.jacobian(M[:, j], s.q) for j in range(n)]  # dM[j][k, i] = d M_kj / d q_i
    B = ca.SX.zeros(n, n)
    for k in range(n):
        for j in range(n):
            acc = 0
            for i in range(n):
                c = 0.5 * (dM[j][k, i] + dM[i][k, j] - dM[j][i, k])
                acc = acc + c * s.q_dot[i]
            B[k, j] = acc
    return B


def gravity(s: Symbols) -> ca.SX:
    """g_P(q) = dV/dq, (1)."""
    _, potential = energies(s)
    return ca.gradient(potential, s.q)


def rhs(s: Symbols, I_P: ca.SX, u: ca.SX, tau: ca.SX) -> ca.SX:
    """x_dot for x = [q, q_dot, I_P]: (1) with the disturbance of Remark 3, and (2)."""
    M = mass_matrix(s)
    q_ddot = ca.solve(M, s.diag("K_PN") @ I_P + tau - coriolis_matrix(s) @ s.q_dot - gravity(s))
    L = ca.vertcat(s.par("L[1]"), s.par("L[2]"))
    I_dot = (u - s.diag("R") @ I_P - s.diag("K_e") @ s.q_dot) / L
    return ca.vertcat(s.q_dot, q_ddot, I_dot)


def _function(name: str, ins: list[ca.SX], outs: list[ca.SX], names_in: list[str],
              names_out: list[str], merged: bool = True) -> ca.Function:
    """A CasADi function of the expressions after common-subexpression elimination: the
    Lagrangian's derivatives repeat the same sines, cosines and products (the RK4 step has 44
    trig calls for the two angles at its four stages); merged, the generated C does each once.
    Merging identical operations does not change a value: the results are bitwise the same."""
    return ca.Function(name, ins, ca.cse(outs) if merged else outs, names_in, names_out)


def functions(merged: bool = True) -> dict[str, ca.Function]:
    """The CasADi functions generated to C (names are the C symbols' stems); merged False: without
    the common-subexpression elimination (the test that it changes no value)."""
    s = make_symbols()
    u = ca.SX.sym("u_P", N_Q)
    tau = ca.SX.sym("tau_dist", N_Q)
    I_P = ca.SX.sym("I_P", N_Q)
    xdot = rhs(s, I_P, u, tau)
    x = ca.vertcat(s.q, s.q_dot, I_P)
    f = _function("rled_rhs", [x, u, tau, s.p], [xdot], ["x", "u_P", "tau_dist", "p"], ["x_dot"], merged=merged)

    # One classical RK4 step with inputs held; the plant FMU repeats it inside fmi2DoStep.
    h = ca.SX.sym("h")
    k1 = f(x, u, tau, s.p)
    k2 = f(x + 0.5 * h * k1, u, tau, s.p)
    k3 = f(x + 0.5 * h * k2, u, tau, s.p)
    k4 = f(x + h * k3, u, tau, s.p)
    x_next = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    rk4 = _function("rled_rk4", [x, u, tau, s.p, h], [x_next], ["x", "u_P", "tau_dist", "p", "h"], ["x_next"],
                    merged=merged)

    # The same RK4 step with u_P a polynomial over the communication step (input derivatives,
    # fmi2SetRealInputDerivatives): u_P(sigma) = u_P + d1 sigma + d2 sigma^2 / 2 at the step's
    # time sigma; the sub-step starts at sigma = s, its stages take u_P at s, s + h/2, s + h.
    d1, d2 = ca.SX.sym("der_1_u_P", N_Q), ca.SX.sym("der_2_u_P", N_Q)
    sig = ca.SX.sym("s")

    def u_at(a: ca.SX) -> ca.SX:
        return u + d1 * a + d2 * (a * a / 2.0)

    u_a, u_m, u_b = u_at(sig), u_at(sig + 0.5 * h), u_at(sig + h)
    r1 = f(x, u_a, tau, s.p)
    r2 = f(x + 0.5 * h * r1, u_m, tau, s.p)
    r3 = f(x + 0.5 * h * r2, u_m, tau, s.p)
    r4 = f(x + h * r3, u_b, tau, s.p)
    x_ramp = x + (h / 6.0) * (r1 + 2.0 * r2 + 2.0 * r3 + r4)
    rk4_poly = _function("rled_rk4_poly", [x, u, d1, d2, tau, s.p, sig, h], [x_ramp],
                         ["x", "u_P", "der_1_u_P", "der_2_u_P", "tau_dist", "p", "s", "h"], ["x_next"],
                         merged=merged)

    M = mass_matrix(s)
    g_P = gravity(s)
    # Holding current and voltage at rest: K_PN I_P(0) = g_P(q0), u_hold = R I_P(0).
    I0 = g_P / ca.vertcat(s.par("K_PN[1]"), s.par("K_PN[2]"))
    hold = _function("rled_hold", [s.q, s.p], [I0, s.diag("R") @ I0], ["q0", "p"], ["I_P0", "u_hold"],
                     merged=merged)
    mass = _function("rled_mass", [s.q, s.p], [M], ["q", "p"], ["M_P"], merged=merged)
    grav = _function("rled_gravity", [s.q, s.p], [g_P], ["q", "p"], ["g_P"], merged=merged)
    return {"rled_rhs": f, "rled_rk4": rk4, "rled_rk4_poly": rk4_poly, "rled_hold": hold, "rled_mass": mass, "rled_gravity": grav}


def numeric_functions() -> dict[str, ca.Function]:
    """The model for Python users (harness, tests), plus the Coriolis matrix (built once per
    process: a monolithic reference asked for it twice a case, 0.08 s each; a new dict of the
    same immutable functions each call)."""
    return dict(_numeric_functions())


@lru_cache(maxsize=1)
def _numeric_functions() -> dict[str, ca.Function]:
    fs = functions()
    s = make_symbols()
    fs["rled_coriolis"] = ca.Function("rled_coriolis", [s.q, s.q_dot, s.p], [coriolis_matrix(s)],
                                      ["q", "q_dot", "p"], ["B_P"])
    return fs


def param_vector(values: dict[str, float]) -> list[float]:
    """p in PARAM_NAMES order from a {name: value} mapping (e.g. an FMU's start values)."""
    missing = [n for n in PARAM_NAMES if n not in values]
    if missing:
        raise KeyError(f"missing plant parameters: {', '.join(missing)}")
    return [float(values[n]) for n in PARAM_NAMES]

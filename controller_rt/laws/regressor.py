r"""Task-frame errors and the regressors Psi (ARC) and Psi_d (DCARC).

Derivation of Psi from (9), (10) and (21)
-----------------------------------------
Axis dynamics (6): M q'' + B q' + A S_f(q') = u + d_n + Delta, with M, B, A diagonal.
With e = q - q_d = T eps (T symmetric, T T = I, eq. (4)) and (8):
    e' = T' eps + T eps',   e'' = T'' eps + 2 T' eps' + T eps''.
Premultiplying the error dynamics (7) by T gives (9) with the matrices (10):
    Mt = T M T,  Bt = T B T,  Ct = T M T',  Dt = T M T'' + T B T',
    Mq = T M,    Bq = T B,    Aq = T A,     dt = T d_n.
For V = 1/2 s^T Mt s with s = eps' + Lambda eps (18) and P2 (Mt' - 2 Ct skew), (20) follows,
and (21) defines Psi by
    -Psi theta = Mq q_d'' + Bq q_d' + Aq S_f(q') + Bt eps' + Ct eps' + Dt eps
                 - Ct Lambda eps - Mt Lambda eps' - dt.
Every term is linear in theta = [M1, M2, B1, B2, A1, A2, dn1, dn2] (P3). Write M = sum_i M_i E_i
with E_i = e_i e_i^T and collect the coefficient of each parameter:
    M_i : T E_i (q_d'' + T' eps' + T'' eps - T' Lambda eps - T Lambda eps')  = T e_i a_i
    B_i : T E_i (q_d' + T eps' + T' eps)                                      = T e_i q'_i
          (because T eps' + T' eps = e' and q_d' + e' = q')
    A_i : T E_i S_f(q')                                                        = T e_i S_f(q'_i)
    dn_i: -T e_i
with the axis-frame vector a = q_d'' + T' eps' + T'' eps - T' Lambda eps - T Lambda eps'.
Hence, column by column,
    Psi = -T [ diag(a) | diag(q') | diag(S_f(q')) | -I ]   (columns ordered as theta).
The desired regressor of Section V replaces the measured states by the desired ones
(eps = 0, q' = q_d'), so a = q_d'' and
    Psi_d = -T [ diag(q_d'') | diag(q_d') | diag(S_f(q_d')) | -I ].
Because T T = I, the axis command of u_a = -Psi theta_hat (23) is
    u = T u_a = M_hat a + B_hat q' + A_hat S_f(q') - dn_hat,
a model-based feedforward, and tau = Psi^T s (27) has the components
    [-a1 sig1, -a2 sig2, -q'1 sig1, -q'2 sig2, -S_f1 sig1, -S_f2 sig2, sig1, sig2]
with sig = T s, the sliding vector seen in the axis frame.

`tests/test_laws.py` checks Psi theta against the left side of (21) built directly from the
matrices (10), for random states and theta, and checks P2.
"""
from __future__ import annotations

import math
from typing import NamedTuple

from hil.contours import ContourPoint, task_matrices
from hil.jit import jitable

TWO_OVER_PI = 2.0 / math.pi


@jitable
def smooth_sign(v: float, gain: float) -> float:
    """S_f(v) = 2/pi atan(gain v), the paper's smooth friction shape (C2)."""
    return TWO_OVER_PI * math.atan(gain * v)


class TaskErrors(NamedTuple):
    """Errors of one cycle. Axis frame: e = q - q_d; task frame: eps = T e = [eps_c, eps_t] (3)."""

    ex: float
    ey: float
    ex_dot: float
    ey_dot: float
    eps_c: float
    eps_t: float
    eps_c_dot: float
    eps_t_dot: float
    T: tuple
    T_dot: tuple
    T_ddot: tuple


@jitable
def task_errors(x: float, y: float, vx: float, vy: float, ref: ContourPoint) -> TaskErrors:
    T, Td, Tdd = task_matrices(ref.alpha, ref.alpha_dot, ref.alpha_ddot)
    ex, ey = x - ref.xd, y - ref.yd
    exd, eyd = vx - ref.xd_dot, vy - ref.yd_dot
    eps_c = T[0][0] * ex + T[0][1] * ey  # eq. (1)
    eps_t = T[1][0] * ex + T[1][1] * ey  # eq. (2)
    # eps = T e  =>  eps' = T' e + T e'
    epsd_c = Td[0][0] * ex + Td[0][1] * ey + T[0][0] * exd + T[0][1] * eyd
    epsd_t = Td[1][0] * ex + Td[1][1] * ey + T[1][0] * exd + T[1][1] * eyd
    return TaskErrors(ex, ey, exd, eyd, eps_c, eps_t, epsd_c, epsd_t, T, Td, Tdd)


@jitable
def _psi_from_axis_terms(T, a1, a2, v1, v2, f1, f2):
    """Psi = -T [diag(a) | diag(v) | diag(f) | -I] as two rows of 8."""
    t00, t01 = T[0]
    t10, t11 = T[1]
    return (
        (-t00 * a1, -t01 * a2, -t00 * v1, -t01 * v2, -t00 * f1, -t01 * f2, t00, t01),
        (-t10 * a1, -t11 * a2, -t10 * v1, -t11 * v2, -t10 * f1, -t11 * f2, t10, t11),
    )


@jitable
def regressor(err: TaskErrors, vx: float, vy: float, ref: ContourPoint, Lambda, sf_gain: float):
    """Psi(q, q', t) of (21), 2x8."""
    T, Td, Tdd = err.T, err.T_dot, err.T_ddot
    ec, et, ecd, etd = err.eps_c, err.eps_t, err.eps_c_dot, err.eps_t_dot
    l1ec, l2et = Lambda[0] * ec, Lambda[1] * et
    l1ecd, l2etd = Lambda[0] * ecd, Lambda[1] * etd
    # a = q_d'' + T' eps' + T'' eps - T' Lambda eps - T Lambda eps'
    a1 = (ref.xd_ddot + Td[0][0] * ecd + Td[0][1] * etd + Tdd[0][0] * ec + Tdd[0][1] * et
          - Td[0][0] * l1ec - Td[0][1] * l2et - T[0][0] * l1ecd - T[0][1] * l2etd)
    a2 = (ref.yd_ddot + Td[1][0] * ecd + Td[1][1] * etd + Tdd[1][0] * ec + Tdd[1][1] * et
          - Td[1][0] * l1ec - Td[1][1] * l2et - T[1][0] * l1ecd - T[1][1] * l2etd)
    return _psi_from_axis_terms(
        T, a1, a2, vx, vy, smooth_sign(vx, sf_gain), smooth_sign(vy, sf_gain)
    )


@jitable
def desired_regressor(T, ref: ContourPoint, sf_gain: float):
    """Psi_d(q_d, q_d', t) of Section V: Psi with the desired states (eps = 0)."""
    return _psi_from_axis_terms(
        T, ref.xd_ddot, ref.yd_ddot, ref.xd_dot, ref.yd_dot,
        smooth_sign(ref.xd_dot, sf_gain), smooth_sign(ref.yd_dot, sf_gain),
    )


@jitable
def psi_times(psi, theta) -> tuple[float, float]:
    """Psi theta, a 2-vector."""
    r0, r1 = psi
    return (0.0 + r0[0] * theta[0] + r0[1] * theta[1] + r0[2] * theta[2] + r0[3] * theta[3] + r0[4] * theta[4]
            + r0[5] * theta[5] + r0[6] * theta[6] + r0[7] * theta[7],
            0.0 + r1[0] * theta[0] + r1[1] * theta[1] + r1[2] * theta[2] + r1[3] * theta[3] + r1[4] * theta[4]
            + r1[5] * theta[5] + r1[6] * theta[6] + r1[7] * theta[7])


@jitable
def psi_transpose_times(psi, s_c: float, s_t: float) -> tuple[float, ...]:
    """tau = Psi^T s (27), an 8-vector."""
    r0, r1 = psi
    return (r0[0] * s_c + r1[0] * s_t, r0[1] * s_c + r1[1] * s_t, r0[2] * s_c + r1[2] * s_t,
            r0[3] * s_c + r1[3] * s_t, r0[4] * s_c + r1[4] * s_t, r0[5] * s_c + r1[5] * s_t,
            r0[6] * s_c + r1[6] * s_t, r0[7] * s_c + r1[7] * s_t)

"""C2: ARC with the discontinuous projection (Section IV, eqs. (14), (18), (23), (25), (27))."""
from __future__ import annotations

from typing import NamedTuple

from hil.contours import ContourPoint
from hil.jit import jitable

from .gains import ArcGains
from .projection import adapt
from .regressor import psi_times, psi_transpose_times, regressor, task_errors


class AdaptiveState(NamedTuple):
    theta_hat: tuple  # 8 estimates, ordered as gains.THETA_NAMES


@jitable
def axis_command(T, ut_c: float, ut_t: float) -> tuple[float, float]:
    """u = T u_t: the task-frame command back in the axis frame (T^-1 = T)."""
    return T[0][0] * ut_c + T[0][1] * ut_t, T[1][0] * ut_c + T[1][1] * ut_t


@jitable
def arc_step(gains: ArcGains, state: AdaptiveState, x, y, vx, vy, ref: ContourPoint, Ts: float):
    """u_t = -Psi theta_hat - Ks s;  theta_hat' = Proj(Gamma Psi^T s). Returns (u_x, u_y, state', errors)."""
    err = task_errors(x, y, vx, vy, ref)
    s_c = err.eps_c_dot + gains.Lambda[0] * err.eps_c  # (18)
    s_t = err.eps_t_dot + gains.Lambda[1] * err.eps_t
    psi = regressor(err, vx, vy, ref, gains.Lambda, gains.sf_gain)
    ua_c, ua_t = psi_times(psi, state.theta_hat)
    u_x, u_y = axis_command(err.T, -ua_c - gains.Ks[0] * s_c, -ua_t - gains.Ks[1] * s_t)
    tau = psi_transpose_times(psi, s_c, s_t)  # (27)
    theta_hat = adapt(state.theta_hat, gains.Gamma, tau, Ts, gains.theta_min, gains.theta_max)
    return u_x, u_y, AdaptiveState(theta_hat), err

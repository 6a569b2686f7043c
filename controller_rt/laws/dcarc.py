"""C3: desired-compensation ARC (Section V, eqs. (29) and (33))."""
from __future__ import annotations

from hil.contours import ContourPoint
from hil.jit import jitable

from .arc import AdaptiveState, axis_command
from .gains import DcarcGains
from .projection import adapt
from .regressor import desired_regressor, psi_times, psi_transpose_times, task_errors


@jitable
def dcarc_step(gains: DcarcGains, state: AdaptiveState, x, y, vx, vy, ref: ContourPoint, Ts: float):
    """u_t = -Psi_d theta_hat - Ks s - K_eps eps - Ka |eps|^2 s;  theta_hat' = Proj(Gamma Psi_d^T s)."""
    err = task_errors(x, y, vx, vy, ref)
    s_c = err.eps_c_dot + gains.Lambda[0] * err.eps_c
    s_t = err.eps_t_dot + gains.Lambda[1] * err.eps_t
    psi_d = desired_regressor(err.T, ref, gains.sf_gain)
    ua_c, ua_t = psi_times(psi_d, state.theta_hat)
    eps2 = err.eps_c * err.eps_c + err.eps_t * err.eps_t
    us_c = -gains.Ks[0] * s_c - gains.K_eps[0] * err.eps_c - gains.Ka[0] * eps2 * s_c
    us_t = -gains.Ks[1] * s_t - gains.K_eps[1] * err.eps_t - gains.Ka[1] * eps2 * s_t
    u_x, u_y = axis_command(err.T, -ua_c + us_c, -ua_t + us_t)
    tau = psi_transpose_times(psi_d, s_c, s_t)  # (29)
    theta_hat = adapt(state.theta_hat, gains.Gamma, tau, Ts, gains.theta_min, gains.theta_max)
    return u_x, u_y, AdaptiveState(theta_hat), err

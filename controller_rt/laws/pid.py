"""C1: decoupled PID per axis (Section VI.C)."""
from __future__ import annotations

from typing import NamedTuple

from hil.contours import ContourPoint
from hil.jit import jitable

from .gains import PidGains
from .regressor import task_errors


class PidState(NamedTuple):
    integral_x: float = 0.0  # integral of (q_d - q) [m s]
    integral_y: float = 0.0


@jitable
def pid_step(gains: PidGains, state: PidState, x, y, vx, vy, ref: ContourPoint, Ts: float):
    """u_i = Kp e_i + Ki int(e_i) + Kd e_i', with e = q_d - q. Returns (u_x, u_y, state', errors)."""
    err = task_errors(x, y, vx, vy, ref)
    ix = state.integral_x - err.ex * Ts
    iy = state.integral_y - err.ey * Ts
    u_x = -gains.Kp[0] * err.ex + gains.Ki[0] * ix - gains.Kd[0] * err.ex_dot
    u_y = -gains.Kp[1] * err.ey + gains.Ki[1] * iy - gains.Kd[1] * err.ey_dot
    return u_x, u_y, PidState(ix, iy), err

"""The master's safety envelope, checked every cycle before the command goes out.

In cyclic synchronous torque mode a drive monitors neither the following error (0x6065 acts in
position modes only) nor, in the drives surveyed, the software position limits 0x607D
(docs/drives.md): the master has to. A violation makes the master send quick stop to every axis
within the same cycle and end the run with outcome `envelope`.

Pure: the limits and one cycle's measurements in, a violation's code and figure out (`check`,
compiled into the native loop as it is), and its message made from them (`describe`).
"""
from __future__ import annotations

import enum
import math

from hil.config import EnvelopeLimits
from hil.jit import jitable

Limits = EnvelopeLimits  # the limits live in the run configuration (hil.config)


class Violation(enum.IntEnum):
    NONE = 0
    X_RANGE = 1
    Y_RANGE = 2
    CONTOUR_ERROR = 3
    FOLLOWING_ERROR = 4
    SPEED = 5


@jitable
def check(x_lo: float, x_hi: float, y_lo: float, y_hi: float, contour_m: float, following_m: float,
          speed_mps: float, x: float, y: float, vx: float, vy: float, xd: float, yd: float,
          eps_c: float) -> tuple[int, float]:
    """(Violation code, the figure that broke the limit) of one cycle, (0, 0.0) inside. Positions
    from the encoder [m], the velocity as the law estimated it [m/s], the reference position [m],
    eq. (1)'s eps_c [m]."""
    if not x_lo <= x <= x_hi:
        return 1, x
    if not y_lo <= y <= y_hi:
        return 2, y
    if abs(eps_c) > contour_m:
        return 3, eps_c
    following = math.hypot(x - xd, y - yd)
    if following > following_m:
        return 4, following
    speed = math.hypot(vx, vy)
    if speed > speed_mps:
        return 5, speed
    return 0, 0.0


def limits_tuple(lim: Limits) -> tuple[float, ...]:
    """The limits as `check` takes them."""
    return (*lim.x_range_m, *lim.y_range_m, lim.contour_error_m, lim.following_error_m, lim.speed_mps)


def describe(lim: Limits, code: int, value: float) -> str:
    """The message of a violation `check` found."""
    code = Violation(code)
    if code is Violation.X_RANGE:
        return f"x = {value * 1e3:.3f} mm is outside the software position limits {_mm(lim.x_range_m)}"
    if code is Violation.Y_RANGE:
        return f"y = {value * 1e3:.3f} mm is outside the software position limits {_mm(lim.y_range_m)}"
    if code is Violation.CONTOUR_ERROR:
        return f"contour error {value * 1e6:.1f} µm beyond the limit of {lim.contour_error_m * 1e6:.0f} µm"
    if code is Violation.FOLLOWING_ERROR:
        return f"following error {value * 1e3:.3f} mm beyond the limit of {lim.following_error_m * 1e3:.1f} mm"
    if code is Violation.SPEED:
        return f"speed {value:.3f} m/s beyond the limit of {lim.speed_mps:.2f} m/s"
    return ""


def violation(lim: Limits, x: float, y: float, vx: float, vy: float, xd: float, yd: float,
              eps_c: float) -> str | None:
    """Why this cycle's state leaves the envelope, or None."""
    code, value = check(*limits_tuple(lim), x, y, vx, vy, xd, yd, eps_c)
    return describe(lim, code, value) if code else None


def _mm(r: tuple[float, float]) -> str:
    return f"[{r[0] * 1e3:.0f}, {r[1] * 1e3:.0f}] mm"

"""The master's safety envelope, checked every cycle before the command goes out.

In cyclic synchronous torque mode a drive monitors neither the following error (0x6065 acts in
position modes only) nor, in the drives surveyed, the software position limits 0x607D
(shared/notes/cia402-real-drives.md): the master has to. A violation makes the master send quick
stop to every axis within the same cycle and end the run with outcome `envelope`.

Pure: the limits and one cycle's measurements in, the reason of a violation (or None) out.
"""
from __future__ import annotations

import math

from hil.config import EnvelopeLimits

Limits = EnvelopeLimits  # the limits live in the run configuration (hil.config)


def violation(lim: Limits, x: float, y: float, vx: float, vy: float, xd: float, yd: float,
              eps_c: float) -> str | None:
    """Why this cycle's state leaves the envelope, or None. Positions from the encoder [m], the
    velocity as the law estimated it [m/s], the reference position [m], eq. (1)'s eps_c [m]."""
    if not lim.x_range_m[0] <= x <= lim.x_range_m[1]:
        return f"x = {x * 1e3:.3f} mm is outside the software position limits {_mm(lim.x_range_m)}"
    if not lim.y_range_m[0] <= y <= lim.y_range_m[1]:
        return f"y = {y * 1e3:.3f} mm is outside the software position limits {_mm(lim.y_range_m)}"
    if abs(eps_c) > lim.contour_error_m:
        return f"contour error {eps_c * 1e6:.1f} µm beyond the limit of {lim.contour_error_m * 1e6:.0f} µm"
    following = math.hypot(x - xd, y - yd)
    if following > lim.following_error_m:
        return f"following error {following * 1e3:.3f} mm beyond the limit of {lim.following_error_m * 1e3:.1f} mm"
    speed = math.hypot(vx, vy)
    if speed > lim.speed_mps:
        return f"speed {speed:.3f} m/s beyond the limit of {lim.speed_mps:.2f} m/s"
    return None


def _mm(r: tuple[float, float]) -> str:
    return f"[{r[0] * 1e3:.0f}, {r[1] * 1e3:.0f}] mm"

"""What the controller does in one cycle, whatever carries its frames.

position actual [units] -> q [m] -> backward-difference q' over the real interval -> control law
[V] -> target torque 0x6071 [‰ of rated, INTEGER16] through each axis's drive description
(hil.drives). The in-process reference run and the CANopen master both call `ControllerCore.step`,
so the two paths compute the same numbers bit for bit.
"""
from __future__ import annotations

from hil.contours import get_contour
from hil.drives import PRESETS, AxisDrive

from .laws import get_law


class ControllerCore:
    def __init__(self, controller: str, contour: str, period: float,
                 units: tuple[AxisDrive, AxisDrive] | None = None, gain_scale: float = 1.0, gains=None):
        self.law = get_law(controller, gain_scale, gains)
        self.contour = get_contour(contour)
        self.Ts = period
        self.period_ns = int(round(period * 1e9))
        self.units = units or PRESETS["bench"].axes
        self._res = (self.units[0].position_unit_m, self.units[1].position_unit_m)
        self.state = self.law.initial_state(self.law.gains)
        self._prev = None  # previous (x, y); None before the first sample
        self._t_prev_ns = None
        self.last_counts = (0, 0)
        # Telemetry of the last cycle, read by whoever records it.
        self.u = (0.0, 0.0)  # commanded volts after DAC quantisation
        self.eps = (0.0, 0.0)  # (eps_c, eps_t) [m]
        self.ref = None
        self.t = 0.0  # sample time of the last step [s]
        self.v = (0.0, 0.0)  # the velocity the law used [m/s]
        self.q = (0.0, 0.0)  # the position it used [m]

    def step(self, k: int, enc_x: int, enc_y: int, t_ns: int | None = None) -> tuple[int, int]:
        """Cycle k: counts sampled at t_ns (integer ns since the first sample; default k Ts, the
        grid, as in lockstep) in, torque codes out.

        The velocity is the difference of the two positions over the real interval between the
        samples, the reference is sampled at the real sample time, and the adaptation integrates
        over that interval: a sample taken late, or after skipped ticks, is a sample at its own
        time, not at k Ts."""
        if t_ns is None:
            t_ns = k * self.period_ns
        dt = self.Ts if self._t_prev_ns is None else (t_ns - self._t_prev_ns) / 1e9
        if dt <= 0.0:  # two samples at one instant (a duplicated frame): nothing to difference
            dt = self.Ts
        self._t_prev_ns = t_ns
        self.last_counts = (enc_x, enc_y)
        x = enc_x * self._res[0]
        y = enc_y * self._res[1]
        px, py = self._prev if self._prev is not None else (x, y)
        vx, vy = (x - px) / dt, (y - py) / dt  # as on the real machine: difference of two positions
        self._prev = self.q = (x, y)
        self.v = (vx, vy)
        self.t = t_ns / 1e9
        ref = self.contour.sample(self.t)
        u_x, u_y, self.state, err = self.law.step(self.law.gains, self.state, x, y, vx, vy, ref, dt)
        ux_, uy_ = self.units
        cx, cy = ux_.volts_to_code(u_x), uy_.volts_to_code(u_y)
        self.u = (ux_.code_to_volts(cx), uy_.code_to_volts(cy))
        self.eps = (err.eps_c, err.eps_t)
        self.ref = ref
        return cx, cy

    @property
    def theta_hat(self) -> tuple:
        return self.law.theta_hat(self.state)

"""What the controller does in one cycle, whatever carries its frames.

encoder counts -> q [m] -> backward-difference q' -> control law -> 16-bit torque code.
The in-process reference run and the CANopen master both call `ControllerCore.step`, so the two
paths compute the same numbers bit for bit.
"""
from __future__ import annotations

from hil.canopen_schedule import torque_to_volts, volts_to_torque
from hil.config import ENCODER_RESOLUTION_M
from hil.contours import get_contour

from .laws import get_law


class ControllerCore:
    def __init__(self, controller: str, contour: str, period: float,
                 encoder_resolution: float = ENCODER_RESOLUTION_M, gain_scale: float = 1.0):
        self.law = get_law(controller, gain_scale)
        self.contour = get_contour(contour)
        self.Ts = period
        self.resolution = encoder_resolution
        self.state = self.law.initial_state(self.law.gains)
        self._prev = None  # previous (x, y); None before the first sample
        self._k_prev = None
        self.last_counts = (0, 0)
        # Telemetry of the last cycle, read by whoever records it.
        self.u = (0.0, 0.0)  # commanded volts after DAC quantisation
        self.eps = (0.0, 0.0)  # (eps_c, eps_t) [m]
        self.ref = None

    def step(self, k: int, enc_x: int, enc_y: int) -> tuple[int, int]:
        """Cycle k: counts sampled at t_k = k Ts in, torque codes out.

        A real-time loop that had to skip ticks calls with a k that jumps; the difference and the
        integrations then span the ticks actually elapsed."""
        Ts = self.Ts
        dt = Ts if self._k_prev is None or k - self._k_prev == 1 else (k - self._k_prev) * Ts
        self._k_prev = k
        self.last_counts = (enc_x, enc_y)
        x = enc_x * self.resolution
        y = enc_y * self.resolution
        px, py = self._prev if self._prev is not None else (x, y)
        vx, vy = (x - px) / dt, (y - py) / dt  # as on the real machine: difference of two positions
        self._prev = (x, y)
        ref = self.contour.sample(k * Ts)
        u_x, u_y, self.state, err = self.law.step(self.law.gains, self.state, x, y, vx, vy, ref, dt)
        cx, cy = volts_to_torque(u_x), volts_to_torque(u_y)
        self.u = (torque_to_volts(cx), torque_to_volts(cy))
        self.eps = (err.eps_c, err.eps_t)
        self.ref = ref
        return cx, cy

    @property
    def theta_hat(self) -> tuple:
        return self.law.theta_hat(self.state)

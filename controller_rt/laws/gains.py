"""The paper's controller parameters, Section VI.C (C1-C3) and bounds (38)."""
from __future__ import annotations

from dataclasses import dataclass, replace

# theta = [M1, M2, B1, B2, A1, A2, dn1, dn2]  (P3); M in V s^2/m, B in V s/m, A and dn in V.
THETA_NAMES = ("M_x", "M_y", "B_x", "B_y", "A_x", "A_y", "dn_x", "dn_y")
THETA_NOMINAL = (0.115, 0.5, 0.26, 0.4, 0.1, 0.15, 0.0, 0.0)
THETA_MIN = (0.06, 0.5, 0.15, 0.1, 0.05, 0.08, -0.5, -1.0)  # (38)
THETA_MAX = (0.20, 0.75, 0.35, 0.5, 0.15, 0.5, 0.5, 1.0)  # (38)
THETA_HAT_0 = (0.1, 0.55, 0.20, 0.22, 0.1, 0.15, 0.0, 0.0)
SF_GAIN = 9000.0  # S_f(v) = 2/pi atan(9000 v)


@dataclass(frozen=True)
class PidGains:
    """C1: PID per axis [V/m, V/(m s), V s/m]."""

    Kp: tuple[float, float] = (18000.0, 15000.0)
    Ki: tuple[float, float] = (300000.0, 140000.0)
    Kd: tuple[float, float] = (65.0, 120.0)


@dataclass(frozen=True)
class ArcGains:
    """C2: ARC. Lambda [1/s] and Ks [V s/m] are diagonal in the task frame (eps_c, eps_t)."""

    Lambda: tuple[float, float] = (100.0, 30.0)
    Ks: tuple[float, float] = (100.0, 60.0)
    Gamma: tuple[float, ...] = (10.0, 10.0, 10.0, 10.0, 1.0, 1.0, 10000.0, 10000.0)
    theta_min: tuple[float, ...] = THETA_MIN
    theta_max: tuple[float, ...] = THETA_MAX
    theta_hat_0: tuple[float, ...] = THETA_HAT_0
    sf_gain: float = SF_GAIN


@dataclass(frozen=True)
class DcarcGains(ArcGains):
    """C3: DCARC adds K_eps [V/m] and Ka [V/(m^3/s)] of us = -Ks s - K_eps eps - Ka |eps|^2 s."""

    K_eps: tuple[float, float] = (5000.0, 5000.0)
    Ka: tuple[float, float] = (10000.0, 10000.0)


def rescaled(gains, r: float):
    """The gains of a loop whose bandwidth is r times the paper's (r = 0.2 ms / Ts when the period
    grows): with closed-loop poles at r times their frequencies, a gain multiplying the n-th
    integral of the error scales as r^(n+1) relative to the derivative term. PID: Kp r^2, Ki r^3,
    Kd r. ARC/DCARC: s = eps' + Lambda eps with Lambda r, Ks r (so Ks Lambda ~ r^2), K_eps r^2;
    Ka and the adaptation rates Gamma are left as they are.
    """

    if r == 1.0:
        return gains
    if isinstance(gains, PidGains):
        return replace(gains, Kp=tuple(k * r * r for k in gains.Kp), Ki=tuple(k * r ** 3 for k in gains.Ki),
                       Kd=tuple(k * r for k in gains.Kd))
    out = replace(gains, Lambda=tuple(v * r for v in gains.Lambda), Ks=tuple(v * r for v in gains.Ks))
    if isinstance(gains, DcarcGains):
        out = replace(out, K_eps=tuple(v * r * r for v in gains.K_eps))
    return out

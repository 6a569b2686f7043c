"""Discontinuous projection, eqs. (14)-(17)."""
from __future__ import annotations

from hil.jit import jitable


def proj(theta_hat, rate, theta_min, theta_max):
    """Proj_theta_hat(rate) of eq. (15): zero each component that would push past its bound."""
    out = []
    for th, r, lo, hi in zip(theta_hat, rate, theta_min, theta_max):
        if (th >= hi and r > 0.0) or (th <= lo and r < 0.0):
            out.append(0.0)
        else:
            out.append(r)
    return tuple(out)


@jitable
def adapt1(th: float, g: float, t: float, Ts: float, lo: float, hi: float) -> float:
    """One estimate's forward-Euler step of theta_hat_dot = Proj(Gamma tau), eq. (14)."""
    r = g * t
    if (th >= hi and r > 0.0) or (th <= lo and r < 0.0):  # proj, eq. (15)
        r = 0.0
    return min(hi, max(lo, th + Ts * r))


@jitable
def adapt(theta_hat, Gamma, tau, Ts, theta_min, theta_max):
    """One forward-Euler step of theta_hat_dot = Proj(Gamma tau), eq. (14), for the 8 estimates.

    In continuous time (15) keeps theta_hat in [theta_min, theta_max] (P4). A discrete step can
    overshoot a bound by at most Ts*|Gamma tau|; clipping to the bound is the discrete-time
    counterpart and keeps P4 exactly.
    """
    th, G, lo, hi = theta_hat, Gamma, theta_min, theta_max
    return (adapt1(th[0], G[0], tau[0], Ts, lo[0], hi[0]), adapt1(th[1], G[1], tau[1], Ts, lo[1], hi[1]),
            adapt1(th[2], G[2], tau[2], Ts, lo[2], hi[2]), adapt1(th[3], G[3], tau[3], Ts, lo[3], hi[3]),
            adapt1(th[4], G[4], tau[4], Ts, lo[4], hi[4]), adapt1(th[5], G[5], tau[5], Ts, lo[5], hi[5]),
            adapt1(th[6], G[6], tau[6], Ts, lo[6], hi[6]), adapt1(th[7], G[7], tau[7], Ts, lo[7], hi[7]))

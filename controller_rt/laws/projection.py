"""Discontinuous projection, eqs. (14)-(17)."""
from __future__ import annotations


def proj(theta_hat, rate, theta_min, theta_max):
    """Proj_theta_hat(rate) of eq. (15): zero each component that would push past its bound."""
    out = []
    for th, r, lo, hi in zip(theta_hat, rate, theta_min, theta_max):
        if (th >= hi and r > 0.0) or (th <= lo and r < 0.0):
            out.append(0.0)
        else:
            out.append(r)
    return tuple(out)


def adapt(theta_hat, Gamma, tau, Ts, theta_min, theta_max):
    """One forward-Euler step of theta_hat_dot = Proj(Gamma tau), eq. (14).

    In continuous time (15) keeps theta_hat in [theta_min, theta_max] (P4). A discrete step can
    overshoot a bound by at most Ts*|Gamma tau|; clipping to the bound is the discrete-time
    counterpart and keeps P4 exactly.
    """
    out = []
    for th, g, t, lo, hi in zip(theta_hat, Gamma, tau, theta_min, theta_max):
        r = g * t
        if (th >= hi and r > 0.0) or (th <= lo and r < 0.0):  # proj, eq. (15)
            r = 0.0
        out.append(min(hi, max(lo, th + Ts * r)))
    return tuple(out)

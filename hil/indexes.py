"""The paper's performance indexes (Section VI.B) computed from a run's per-cycle record."""
from __future__ import annotations

import numpy as np

from .contours import get_contour

SETTLED_FROM_S = 0.5  # every contour starts at rest while the reference moves: skip that transient
WITHIN_UM = 5.0       # "contouring errors are mostly within 5 um" (Section VI.C)


def _rms(a: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(a)))) if a.size else float("nan")


def _max_abs(a: np.ndarray) -> float:
    return float(np.max(np.abs(a))) if a.size else float("nan")


def _window(ec, true_ec, u_x, u_y, mask) -> dict:
    ec_um, true_um = ec[mask] * 1e6, true_ec[mask] * 1e6
    return {
        "ec_rms_um": _rms(ec_um),
        "ec_max_um": _max_abs(ec_um),
        "true_ec_rms_um": _rms(true_um),
        "true_ec_max_um": _max_abs(true_um),
        "u_rms_V": [_rms(u_x[mask]), _rms(u_y[mask])],
        "within_5um_fraction": float(np.mean(np.abs(ec_um) <= WITHIN_UM)) if ec_um.size else float("nan"),
        "samples": int(mask.sum()),
    }


def compute_indexes(cycles: np.ndarray, contour: str, config: dict | None = None) -> dict:
    """indexes.json: eps_c rms/max (eq. (1), from the encoder), the exact geometric error of the
    true position, u rms per axis; over the whole run, the first contour period, and t >= 0.5 s.

    The paper's integrals (1/T) int |.|^2 dt become means over equally spaced samples.
    """
    c = get_contour(contour)
    t = cycles["t"]
    ec = cycles["eps_c"]
    true_ec = c.distance(cycles["x"], cycles["y"], t)
    u_x, u_y = cycles["u_x"], cycles["u_y"]
    everything = np.ones(t.shape, bool)
    out = _window(ec, true_ec, u_x, u_y, everything)
    out["first_period"] = _window(ec, true_ec, u_x, u_y, t < c.period)
    out["first_period"]["period_s"] = c.period
    out["settled"] = _window(ec, true_ec, u_x, u_y, t >= SETTLED_FROM_S)
    out["settled"]["from_s"] = SETTLED_FROM_S
    out["cycles"] = int(t.size)
    th = cycles["theta_hat"]
    out["theta_hat_final"] = [None if np.isnan(v) else float(v) for v in th[-1]] if t.size else []
    if config is not None:
        out["config"] = config
    return out

"""The per-cycle record of a run: one numpy structured row per control period.

The same layout serves the in-process reference (`cycles.npz`) and, later, telemetry batches, so
that runs over different paths compare column by column.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

CYCLE_SCHEMA_VERSION = 1
CYCLE_DTYPE = np.dtype([
    ("k", "<u4"),            # cycle index
    ("t", "<f8"),            # t_k = k Ts [s]
    ("enc_x", "<i4"), ("enc_y", "<i4"),      # encoder counts sampled at t_k
    ("cmd_x", "<i2"), ("cmd_y", "<i2"),      # target torque codes computed in cycle k
    ("u_x", "<f8"), ("u_y", "<f8"),          # the same commands in volts
    ("xd", "<f8"), ("yd", "<f8"),            # desired position at t_k [m]
    ("eps_c", "<f8"), ("eps_t", "<f8"),      # eqs. (1), (2) from the encoder [m]
    ("theta_hat", "<f8", (8,)),              # estimates after cycle k (NaN for PID)
    ("x", "<f8"), ("y", "<f8"), ("vx", "<f8"), ("vy", "<f8"),  # true plant state at t_k
    ("force_x", "<f8"), ("force_y", "<f8"),  # applied motor force over the step before t_k [N]
    ("d_x", "<f8"), ("d_y", "<f8"),          # disturbance applied from t_k [V]
])


def save_cycles(path: Path, cycles: np.ndarray) -> None:
    tmp = Path(path).with_suffix(".tmp.npz")
    np.savez_compressed(tmp, cycles=cycles, schema_version=CYCLE_SCHEMA_VERSION)
    tmp.replace(path)


def load_cycles(path: Path) -> np.ndarray:
    try:
        with np.load(path) as data:
            if int(data["schema_version"]) != CYCLE_SCHEMA_VERSION:
                raise ValueError(f"{path}: cycle schema version {int(data['schema_version'])}, "
                                 f"this bench reads {CYCLE_SCHEMA_VERSION}")
            return data["cycles"]
    except (OSError, KeyError) as exc:
        raise ValueError(f"{path}: not a cycle recording ({exc})") from None


# What each role records of a cycle over the bus; `merge_roles` joins them into CYCLE_DTYPE rows.
CONTROLLER_DTYPE = np.dtype([
    ("k", "<u4"), ("t", "<f8"), ("enc_x", "<i4"), ("enc_y", "<i4"),
    ("cmd_x", "<i2"), ("cmd_y", "<i2"), ("u_x", "<f8"), ("u_y", "<f8"),
    ("xd", "<f8"), ("yd", "<f8"), ("eps_c", "<f8"), ("eps_t", "<f8"), ("theta_hat", "<f8", (8,)),
    ("sync_ns", "<i8"),          # CLOCK_MONOTONIC time the SYNC went out
    ("wake_ns", "<i8"),          # SYNC send time minus its deadline (realtime mode)
    ("compute_ns", "<i8"),       # control law and codec
    ("sync_to_rpdo_ns", "<i8"),  # SYNC out to last RPDO out
    ("overrun", "u1"),           # the cycle's RPDO left after the next deadline
])
PLANT_DTYPE = np.dtype([
    ("k", "<u4"), ("t", "<f8"), ("enc_x", "<i4"), ("enc_y", "<i4"),
    ("x", "<f8"), ("y", "<f8"), ("vx", "<f8"), ("vy", "<f8"),
    ("force_x", "<f8"), ("force_y", "<f8"), ("d_x", "<f8"), ("d_y", "<f8"),
    ("torque_x", "<i2"), ("torque_y", "<i2"),  # torque codes applied from this SYNC
    ("sync_period_s", "<f8"),  # time since the previous SYNC, from receive timestamps
    ("rpdo_late", "u1"),       # no RPDO arrived between the previous SYNC and this one
])


def merge_roles(controller: np.ndarray, plant: np.ndarray) -> np.ndarray:
    """CYCLE_DTYPE rows for the cycles both roles recorded, joined on the cycle index k (the plant
    knows k from the SYNC counter, also after missing a SYNC)."""
    _, ic, ip = np.intersect1d(controller["k"], plant["k"], assume_unique=True, return_indices=True)
    c, p = controller[ic], plant[ip]
    n = c.size
    out = np.zeros(n, CYCLE_DTYPE)
    for name in CYCLE_DTYPE.names:
        # the controller's view (k, t, counts received, commands) wins; the plant adds the truth
        src = c if name in CONTROLLER_DTYPE.names else p
        out[name] = src[name]
    return out

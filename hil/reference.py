"""The reference run: controller and FMU closed in one process, with no bus.

It models exactly what the bus path adds, and nothing else:
- the encoder is sampled at the SYNC instant t_k (counts, 0.5 um);
- the command computed from it is quantised to the 16-bit target-torque code and applied from the
  next SYNC, t_{k+1}: one period of transport delay, as a CiA 402 drive in cyclic synchronous
  torque mode does.
Every later bus and real-time path is checked against this loop, cycle by cycle.

This module closes the loop in one process, so it is the one place in `hil` that imports the
controller and the plant.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

import numpy as np

from .canopen_schedule import torque_to_volts
from .config import RunConfig
from .indexes import compute_indexes
from .record import CYCLE_DTYPE, save_cycles


def resolve_fmu(cfg: RunConfig) -> str:
    """The user's FMU, or ours, built on first use."""
    if cfg.fmu:
        return cfg.fmu
    from plant_fmu.build import ensure_fmu

    return str(ensure_fmu(cfg.fmi_version))


class Interrupted(Exception):
    """Ctrl-C during a run; `cycles` holds every cycle completed before it."""

    def __init__(self, cycles: np.ndarray):
        super().__init__(f"interrupted after {cycles.size} cycles")
        self.cycles = cycles


def run_reference(cfg: RunConfig, progress: Callable[[int], None] | None = None,
                  progress_every: int = 2500) -> np.ndarray:
    """Run one case; returns the per-cycle record (CYCLE_DTYPE). Ctrl-C raises `Interrupted`."""
    from controller_rt.core import ControllerCore
    from plant_fmu.fmu import GantryFMU

    cfg.validate()
    n, Ts = cfg.cycles, cfg.period
    core = ControllerCore(cfg.controller, cfg.contour, Ts, gain_scale=cfg.gain_scale)
    disturbance = cfg.experiment_set.disturbance
    rows = np.zeros(n, CYCLE_DTYPE)
    # commands in flight: one period on the bus, two when the realtime loop is pipelined
    in_flight = [(0, 0)] * (2 if cfg.pipeline else 1)
    k = 0
    with GantryFMU(resolve_fmu(cfg), parameters=cfg.plant_parameter_values()) as fmu:
        try:
            for k in range(n):
                enc_x, enc_y, x, y, vx, vy, fx, fy = fmu.read()
                cx, cy = core.step(k, enc_x, enc_y)
                d_x, d_y = disturbance(k * Ts)
                cmd_prev = in_flight.pop(0)
                fmu.set_inputs(torque_to_volts(cmd_prev[0]), torque_to_volts(cmd_prev[1]), d_x, d_y)
                fmu.do_step(Ts)
                ref = core.ref
                rows[k] = (k, k * Ts, enc_x, enc_y, cx, cy, core.u[0], core.u[1], ref.xd, ref.yd,
                           core.eps[0], core.eps[1], core.theta_hat, x, y, vx, vy, fx, fy, d_x, d_y)
                in_flight.append((cx, cy))
                if progress is not None and (k + 1) % progress_every == 0:
                    progress(progress_every)
        except KeyboardInterrupt:
            raise Interrupted(rows[:k].copy()) from None
    if progress is not None and n % progress_every:
        progress(n % progress_every)
    return rows


def write_run(out: Path, cfg: RunConfig, cycles: np.ndarray, keep_cycles: bool = True) -> dict:
    """DIR/indexes.json (and DIR/cycles.npz); returns the indexes."""
    out.mkdir(parents=True, exist_ok=True)
    indexes = compute_indexes(cycles, cfg.contour, cfg.to_dict())
    if keep_cycles:
        save_cycles(out / "cycles.npz", cycles)
    tmp = out / "indexes.json.tmp"
    tmp.write_text(json.dumps(indexes, indent=2, sort_keys=True) + "\n")
    tmp.replace(out / "indexes.json")
    return indexes

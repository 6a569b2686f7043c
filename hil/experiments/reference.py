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

import contextlib
import itertools
import json
import logging
import signal
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from controller_rt.core import ControllerCore
from controller_rt.laws.gains_file import load_run_gains
from hil.config import RunConfig
from hil.drives import FMU_FORCE_CONSTANT, drive_to_fmu_volts
from hil.errors import ConfigError
from hil.indexes import IndexAccumulator, compute_indexes
from hil.native import NativeBuildError
from hil.record import CHUNK_ROWS, CYCLE_DTYPE, CycleRow, RecordWriter, save_cycles
from plant_fmu.build import resolve_fmu
from plant_fmu.fmu import FMUError, GantryFMU

log = logging.getLogger(__name__)


class Interrupted(Exception):
    """Ctrl-C during a run; `indexes` are those of the cycles completed before it (already written
    to the output directory when the run had one)."""

    def __init__(self, cycles: int, indexes: dict | None = None):
        super().__init__(f"interrupted after {cycles} cycles")
        self.cycles, self.indexes = cycles, indexes


class FMUPool:
    """One open GantryFMU per FMU file, restarted (fmi2Reset) for each case: a campaign worker's
    cases share it instead of extracting and loading the FMU each time. A case that fails with it
    open closes it, so the next case starts from a new instance."""

    def __init__(self):
        self._open: dict[str, GantryFMU] = {}

    @contextlib.contextmanager
    def instance(self, path, parameters: dict) -> Iterator[GantryFMU]:
        key = str(path)
        fmu = self._open.pop(key, None)
        if fmu is not None:
            try:
                fmu.restart(parameters)
            except FMUError:
                fmu.close()
                fmu = None
        if fmu is None:
            fmu = GantryFMU(path, parameters=parameters)
        try:
            yield fmu
        except BaseException:
            fmu.close()
            raise
        self._open[key] = fmu

    def __len__(self) -> int:
        """The instances kept open."""
        return len(self._open)

    def close(self) -> None:
        for fmu in self._open.values():
            fmu.close()
        self._open.clear()


def _plant(cfg: RunConfig, params: dict, fmus: FMUPool | None):
    """The case's FMU: the pool's, restarted, or a new instance closed at the end."""
    return fmus.instance(resolve_fmu(cfg), params) if fmus is not None else GantryFMU(resolve_fmu(cfg), parameters=params)


def iter_reference(cfg: RunConfig, progress: Callable[[int], None] | None = None,
                   progress_every: int = 2500, chunk_rows: int = CHUNK_ROWS,
                   fmus: FMUPool | None = None) -> Iterator[np.ndarray]:
    """One case, as chunks of the per-cycle record (CYCLE_DTYPE), for as long as the case runs
    (duration inf: until Ctrl-C). On Ctrl-C the last, partial chunk comes out, then the
    KeyboardInterrupt. The loop runs in C (reference.c) with the compiled law; where that cannot
    be built (no C compiler, no numba), the same loop in Python, with the same rows. With `fmus`
    the FMU instance comes from that pool and goes back to it."""
    cfg.validate()
    core = ControllerCore(cfg.controller, cfg.contour, cfg.period, units=cfg.drive_description().axes,
                          gain_scale=cfg.gain_scale, gains=load_run_gains(cfg))
    try:
        from .reference_native import NativeReference

        native = NativeReference(core)
    except (NativeBuildError, ImportError) as exc:
        log.warning("reference: the loop runs in Python (its C loop is not available: %s)", exc)
        native = None
    loop = _chunks_native if native is not None else _chunks_python
    yield from loop(cfg, core, native, progress, progress_every, chunk_rows, fmus)


def _plant_side(cfg: RunConfig):
    """The FMU's parameters, the simulated drives' code -> volts, and the set's disturbance."""
    params = cfg.plant_parameter_values()
    to_fmu = [drive_to_fmu_volts(a, params.get("force_constant", FMU_FORCE_CONSTANT))
              for a in cfg.sim_drive_description().axes]
    return params, to_fmu, cfg.experiment_set.disturbance


def _chunks_native(cfg, core, native, progress, progress_every, chunk_rows, fmus=None) -> Iterator[np.ndarray]:
    n = cfg.cycles
    params, _, _ = _plant_side(cfg)
    chunk_rows = max(chunk_rows, progress_every)  # a C call per chunk: fewer, longer ones
    done = 0
    with _plant(cfg, params, fmus) as fmu:
        native.start(cfg, fmu, params)
        while n is None or done < n:
            rows = native.run(fmu, done, chunk_rows if n is None else min(chunk_rows, n - done))
            done += rows.size
            yield rows
            if progress is not None:
                progress(rows.size)


def _chunks_python(cfg, core, native, progress, progress_every, chunk_rows, fmus=None) -> Iterator[np.ndarray]:
    n, Ts = cfg.cycles, cfg.period
    params, to_fmu, disturbance = _plant_side(cfg)
    rows = np.zeros(chunk_rows, CYCLE_DTYPE)
    i = 0
    # commands in flight: one period on the bus, two when the realtime loop is pipelined
    in_flight = [(0, 0)] * (2 if cfg.pipeline else 1)
    with _plant(cfg, params, fmus) as fmu:
        try:
            for k in itertools.count() if n is None else range(n):
                enc_x, enc_y, x, y, vx, vy, fx, fy = fmu.read()
                cx, cy = core.step(k, enc_x, enc_y)
                d_x, d_y = disturbance(k, Ts)
                cmd_prev = in_flight.pop(0)
                fmu.set_inputs(to_fmu[0](cmd_prev[0]), to_fmu[1](cmd_prev[1]), d_x, d_y)
                fmu.do_step(Ts)
                ref = core.ref
                rows[i] = CycleRow(k=k, t=core.t, enc_x=enc_x, enc_y=enc_y, cmd_x=cx, cmd_y=cy, u_x=core.u[0],
                                   u_y=core.u[1], xd=ref.xd, yd=ref.yd, eps_c=core.eps[0], eps_t=core.eps[1],
                                   theta_hat=core.theta_hat, x=x, y=y, vx=vx, vy=vy, force_x=fx, force_y=fy,
                                   d_x=d_x, d_y=d_y)
                i += 1
                in_flight.append((cx, cy))
                if i == chunk_rows:
                    yield rows.copy()
                    i = 0
                if progress is not None and (k + 1) % progress_every == 0:
                    progress(progress_every)
        except KeyboardInterrupt:
            if i:
                yield rows[:i].copy()
            raise
    if i:
        yield rows[:i].copy()
    if progress is not None and n is not None and n % progress_every:
        progress(n % progress_every)


def run_reference(cfg: RunConfig, progress: Callable[[int], None] | None = None,
                  progress_every: int = 2500, fmus: FMUPool | None = None) -> np.ndarray:
    """One case of finite duration, its whole per-cycle record (CYCLE_DTYPE) in memory."""
    if cfg.cycles is None:
        raise ConfigError("duration: a run with no end cannot be held in memory; write it with stream_reference")
    chunks = list(iter_reference(cfg, progress, progress_every, fmus=fmus))
    return np.concatenate(chunks) if chunks else np.zeros(0, CYCLE_DTYPE)


def stream_reference(out: Path, cfg: RunConfig, progress: Callable[[int], None] | None = None,
                     progress_every: int = 2500) -> dict:
    """One case of any length, streamed: DIR/cycles.rec as the cycles complete, then
    DIR/indexes.json (computed chunk by chunk). Ctrl-C writes what was completed and raises
    `Interrupted` with its indexes."""
    out.mkdir(parents=True, exist_ok=True)
    writer = RecordWriter(out / "cycles.rec", CYCLE_DTYPE)
    acc = IndexAccumulator(cfg.contour)
    try:
        for chunk in iter_reference(cfg, progress, progress_every):
            with _ctrl_c_deferred():  # the record and the indexes hold the same cycles
                writer.extend(chunk)
                acc.add(chunk)
    except KeyboardInterrupt:
        writer.close()
        indexes = _write_indexes(out, acc.result(cfg.to_dict()))
        raise Interrupted(acc.cycles, indexes) from None
    writer.close()
    return _write_indexes(out, acc.result(cfg.to_dict()))


@contextlib.contextmanager
def _ctrl_c_deferred():
    """SIGINT held back (it comes, as KeyboardInterrupt, right after the block): a Ctrl-C between
    writing a chunk and counting it made cycles.rec 500 rows longer than indexes.json said.
    Held by a Python handler that notes it, not by the thread's signal mask: a signal the main
    thread blocks goes to another thread of the process, whose C handler trips the main
    thread's Python handler at once."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    came = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: came.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if came and previous is not signal.SIG_IGN:
        if callable(previous):
            previous(signal.SIGINT, None)
        else:
            raise KeyboardInterrupt


def _write_indexes(out: Path, indexes: dict) -> dict:
    tmp = out / "indexes.json.tmp"
    tmp.write_text(json.dumps(indexes, indent=2, sort_keys=True) + "\n")
    tmp.replace(out / "indexes.json")
    return indexes


def write_run(out: Path, cfg: RunConfig, cycles: np.ndarray, keep_cycles: bool = True) -> dict:
    """DIR/indexes.json (and DIR/cycles.rec) of a record in memory; returns the indexes."""
    out.mkdir(parents=True, exist_ok=True)
    indexes = compute_indexes(cycles, cfg.contour, cfg.to_dict())
    if keep_cycles:
        save_cycles(out / "cycles.rec", cycles)
    return _write_indexes(out, indexes)

"""What a Dask worker runs for one case. Plain data in, plain data out: a worker needs only this
package installed (the FMU is built into its own cache on first use)."""
from __future__ import annotations

import atexit
import functools
import os
import socket
import time
import traceback
from pathlib import Path

from hil.errors import HilError


def _worker_address() -> str | None:
    try:
        from distributed import get_worker

        return get_worker().address
    except (ImportError, ValueError):
        return None


@functools.cache
def _fmus():
    """The worker process's FMU instances, kept from case to case (hil.experiments.reference.FMUPool)."""
    from hil.experiments.reference import FMUPool

    pool = FMUPool()
    atexit.register(pool.close)  # the extracted FMUs go with the worker
    return pool


def run_case(spec: dict) -> dict:
    """One case: the in-process reference (default) or `hil run` over a bus. Never raises for a
    failure of the case itself: the outcome says "failed" with the error, so one bad case does not
    stop a campaign (a worker that dies is another matter: Dask reschedules its case)."""
    from hil.config import RunConfig
    from plant_fmu.build import resolve_fmu

    t0 = time.perf_counter()
    started = time.time()
    out = {"id": spec["id"], "outcome": "ok", "error": None, "indexes": None, "trace": None, "fmu": None}
    try:
        cfg = RunConfig.from_dict(dict(spec["config"]))
        cfg.fmu = resolve_fmu(cfg)
        out["fmu"] = cfg.fmu
        if spec["kind"] == "reference":
            from hil.experiments.reference import run_reference
            from hil.indexes import compute_indexes

            cycles = run_reference(cfg, fmus=_fmus())
            out["indexes"] = compute_indexes(cycles, cfg.contour)
            n = spec.get("trace_decimation") or 0
            if n:
                sl = slice(None, None, n)
                out["trace"] = {k: cycles[k][sl].copy() for k in ("t", "eps_c", "x", "y")}
        else:
            out["indexes"] = _run_bus(cfg, spec)
    except HilError as exc:
        out["outcome"], out["error"] = "failed", f"{type(exc).__name__}: {exc}"
    except Exception as exc:  # a bug in a case: recorded with its traceback, the campaign goes on
        out["outcome"] = "failed"
        out["error"] = f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=6)}"
    out.update(compute_s=time.perf_counter() - t0, started=started, finished=time.time(),
               worker=_worker_address(), host=socket.gethostname(), pid=os.getpid())
    return out


def _run_bus(cfg, spec) -> dict:
    from hil.config import BusConfig
    from hil.experiments import run as hilrun

    b = spec["bus"]
    physical = BusConfig(bitrate=b["bitrate"], data_bitrate=b["data_bitrate"])
    bus = BusConfig.parse(b["interface"], bitrate=b["bitrate"], data_bitrate=b["data_bitrate"])
    cfg, busload = hilrun.prepare(cfg, physical, bus)
    run_dir = Path(spec["run_dir"] or f"runs/{spec['id']}")
    try:
        indexes = hilrun.run(cfg, run_dir, busload)
    except hilrun.RunError as exc:
        if exc.indexes is None or exc.outcome not in ("fault", "envelope"):
            raise
        indexes = exc.indexes  # a fault stop is a result (outcome in the indexes), not a failed case
    indexes.pop("config", None)
    return indexes

"""`hil faults`: the standard fault matrix, and the fault grammar.

`hil faults matrix` runs every fault kind of hil.faults against PID, ARC and DCARC, each a short
lockstep `hil run` over the bus (processes, telemetry on), plus each controller's fault-free run,
and writes OUT/matrix.json and OUT/matrix.md: for each fault and controller, whether it was
detected, by whom and how fast, how fast the drives were disabled, the contour error against the
fault-free run, how the drives ended, the telemetry samples lost and whether the recording reads.

`hil faults grammar` prints the fault grammar (the `--fault SPEC` syntax and the scenario file).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import time
from pathlib import Path

from hil import faults as grammar
from hil.config import CONTROLLERS, BusConfig, RunConfig
from hil.errors import ConfigError, RunError
from hil.net import free_port

# One fault of each kind (two for drop and kill, whose variants end differently), at t = 0.3 s
# of a 1 s circle: each strong enough to show its detection and the reaction.
STANDARD = (
    "drop:frames=TPDO,at=0.3,burst=5",
    "drop:frames=TPDO,at=0.3,for=20ms",
    "delay:frames=TPDO,at=0.3,for=10ms,by=100us..400us,seed=1",
    "duplicate:frames=RPDO,at=0.3,for=10ms",
    "corrupt:frames=SYNC,at=0.3,burst=3",
    "busoff:at=0.3,for=20ms",
    "babble:cob=0x001,load=0.3,at=0.3,for=0.2",
    "drive_fault:at=0.3",
    "encoder_glitch:at=0.3,axis=x,counts=200",
    "encoder_freeze:at=0.3,for=50ms,axis=x",
    "torque_derate:at=0.3,factor=0.5",
    "torque_saturate:at=0.3,limit=0.5V",
    "drive_reset:at=0.3",
    "payload_step:at=0.3,kg=20",
    "friction:at=0.3,factor=2",
    "cogging:at=0.3,factor=2",
    "disturbance:at=0.3,axis=y,step=0.3V",
    "stall:role=controller,at=0.3,for=1.2s",
    "stall:role=plant,at=0.3,for=50ms",
    "kill:role=logger,at=0.3",
    "kill:role=hub,at=0.3",
)
DURATION_S = 1.0
# a run spends much of its start-up and end waiting on its processes: one run more than the cores
# keeps them busy
WORKERS = (os.cpu_count() or 1) + 1


def _num(x, digits: int = 2) -> str:
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def run_case(cfg: RunConfig, out: Path) -> dict:
    """One `hil run`; its indexes.json whatever the outcome, or {"failure": ...}."""
    from hil.experiments import run as hilrun  # here: `hil faults grammar` and `--help` need none of a run

    cfg, busload = hilrun.prepare(cfg, BusConfig(), None)
    try:
        return hilrun.run(cfg, out, busload)
    except RunError as exc:
        if exc.indexes is not None and exc.outcome in ("fault", "envelope"):
            return exc.indexes
        return {"failure": str(exc)}


def row_of(spec: str, controller: str, idx: dict, base: dict | None) -> dict:
    if "failure" in idx:
        return {"fault": spec, "controller": controller, "outcome": "bench failure", "failure": idx["failure"]}
    f = idx.get("faults", {})
    rows = f.get("faults", [])
    first = rows[0] if rows else {}
    rec = f.get("recording") or {}
    lost = rec.get("lost_before_the_kill", rec.get("samples_lost"))
    return {"fault": spec, "controller": controller, "outcome": idx.get("outcome"),
            "detected": bool(first.get("detected")),
            "detected_by": first.get("detected_by"), "detected_as": first.get("detected_as"),
            "detection_ms": None if first.get("detection_latency_s") is None else first["detection_latency_s"] * 1e3,
            "reaction_ms": None if first.get("reaction_latency_s") is None else first["reaction_latency_s"] * 1e3,
            "ec_rms_um": idx.get("ec_rms_um"), "ec_max_um": idx.get("ec_max_um"),
            "ec_rms_free_um": base and base.get("ec_rms_um"), "ec_max_free_um": base and base.get("ec_max_um"),
            "cycles": idx.get("cycles"), "drives_disabled": f.get("drives_disabled"),
            "drives_end": f.get("drives_end"), "samples_lost": lost,
            "recording_readable": rec.get("readable"), "stop": (f.get("stop") or {}).get("reason")}


def format_table(rows: list[dict]) -> str:
    head = ("| fault | law | outcome | detected by (as) | detection ms | drives off ms | εc,rms µm (fault-free) "
            "| εcM µm (fault-free) | drives disabled | samples lost | recording |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        if r["outcome"] == "bench failure":
            lines.append(f"| `{r['fault']}` | {r['controller']} | bench failure: {r['failure'][:80]} |" + " |" * 8)
            continue
        seen = f"{r['detected_by']} ({r['detected_as']})" if r["detected"] else "no"
        lines.append(
            f"| `{r['fault']}` | {r['controller']} | {r['outcome']} | {seen} | {_num(r['detection_ms'], 1)} "
            f"| {_num(r['reaction_ms'], 1)} | {_num(r['ec_rms_um'])} ({_num(r['ec_rms_free_um'])}) "
            f"| {_num(r['ec_max_um'])} ({_num(r['ec_max_free_um'])}) | {'yes' if r['drives_disabled'] else 'NO'} "
            f"| {r['samples_lost'] if r['samples_lost'] is not None else '—'} "
            f"| {'reads' if r['recording_readable'] else 'NOT readable' if r['recording_readable'] is False else '—'} |")
    return "\n".join(lines)


def run_matrix(out: Path, specs=STANDARD, controllers=CONTROLLERS, duration: float = DURATION_S,
               console=None, workers: int = WORKERS) -> list[dict]:
    """Each controller fault-free, then with each fault; `workers` runs at a time (each run is its
    own processes, lockstep: its figures do not depend on what runs beside it)."""
    from concurrent.futures import ThreadPoolExecutor, as_completed

    from rich.progress import Progress

    faults = [grammar.parse_spec(s) for s in specs]  # every spec is checked before anything runs
    out = out.resolve()  # before the workers: an FMU's constructor moves the working directory (plant_fmu.fmu)
    out.mkdir(parents=True, exist_ok=True)
    cases = [(c, i, spec, fault) for c in controllers for i, (spec, fault) in enumerate([(None, None), *zip(specs, faults)])]
    results: dict[tuple[str, int], dict] = {}

    def one(c: str, i: int, spec, fault) -> dict:
        name = "fault-free" if spec is None else f"{i:02d}-{fault.kind}"
        cfg = RunConfig(controller=c, contour="circle", set=1, duration=duration, mode="lockstep",
                        # each run's hub on a port of its own, in case the last one lingers
                        telemetry_hub=f"tcp/127.0.0.1:{free_port()}", plots=False,  # the table is the output
                        faults=[] if fault is None else [fault.to_dict()])
        return run_case(cfg, out / c / name)

    with Progress(console=console, transient=True) as bar, ThreadPoolExecutor(max(1, workers)) as pool:
        task = bar.add_task("fault matrix", total=len(cases))
        running = {pool.submit(one, *case): case for case in cases}
        for done in as_completed(running):
            c, i, spec, _ = running[done]
            results[(c, i)] = done.result()
            bar.update(task, advance=1, description=f"{c}: {spec or 'fault-free'}")
    rows = [row_of(spec, c, results[(c, i)], results[(c, 0)]) for c, i, spec, _ in cases if spec is not None]
    (out / "matrix.json").write_text(json.dumps(rows, indent=2, default=str) + "\n")
    (out / "matrix.md").write_text(
        f"Fault matrix: {len(specs)} faults × {', '.join(controllers)}, lockstep, circle, set 1, {duration:g} s, "
        f"fault at t = 0.3 s; measured {time.strftime('%Y-%m-%d')}.\n\n" + format_table(rows) + "\n")
    return rows


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("action", choices=("matrix", "grammar"), help="run the standard matrix, or print the grammar")
    p.add_argument("--out", default="out/faults", help="matrix: output directory (default out/faults)")
    p.add_argument("--controllers", default=",".join(CONTROLLERS), help="matrix: comma separated (default all)")
    p.add_argument("--kinds", default=None, help="matrix: only these fault kinds, comma separated")
    p.add_argument("--duration", type=float, default=DURATION_S, help=f"matrix: seconds per run (default {DURATION_S:g})")
    p.add_argument("--workers", type=int, default=WORKERS,
                   help="matrix: runs at a time (default: the machine's cores and one more)")


def run(args) -> int:
    if args.action == "grammar":
        print(grammar.__doc__)
        return 0
    from rich.console import Console

    controllers = [c.strip() for c in args.controllers.split(",") if c.strip()]
    bad = [c for c in controllers if c not in CONTROLLERS]
    if bad:
        raise ConfigError(f"--controllers: {bad[0]!r} is not one of {', '.join(CONTROLLERS)}")
    specs = list(STANDARD)
    if args.kinds:
        kinds = [k.strip() for k in args.kinds.split(",") if k.strip()]
        unknown = [k for k in kinds if k not in grammar.KINDS]
        if unknown:
            raise ConfigError(f"--kinds: {unknown[0]!r} is not a fault kind (kinds: {', '.join(grammar.KINDS)})")
        specs = [s for s in specs if s.split(":")[0] in kinds]
    if args.duration <= 0.3:
        raise ConfigError(f"--duration {args.duration:g}: the faults start at 0.3 s; give more")
    if args.workers < 1:
        raise ConfigError(f"--workers {args.workers}: at least 1")
    rows = run_matrix(Path(args.out), specs, controllers, args.duration, Console(stderr=True), args.workers)
    print(format_table(rows))
    print(f"{len(rows)} runs -> {Path(args.out) / 'matrix.md'}")
    return 0

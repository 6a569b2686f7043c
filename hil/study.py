"""`hil study period`: what a longer control period costs in contour accuracy.

DCARC on the circle, set 1, in realtime mode over the bus at 0.2, 0.5 and 1.0 ms (1 ms is what a
classical-CAN CiA 402 bus allows, see shared/notes/can-bus-budget.md), with the paper's gains and
with the gains rescaled to the period (controller_rt.laws.gains.rescaled). The in-process
reference (lockstep, same delay and quantisation) is run beside it.
"""
from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

PERIODS = (0.0002, 0.0005, 0.001)


def run_study(out: Path, duration: float = 3.0, bus: str = "udp_multicast", console=None) -> list[dict]:
    from . import run as hilrun
    from .bus import BusConfig
    from .config import RunConfig
    from .indexes import compute_indexes
    from .reference import run_reference

    say = console.print if console else print
    rows = []
    for period in PERIODS:
        for rescale in (False, True):
            if rescale and period == 0.0002:
                continue  # the paper's gains are the 0.2 ms gains
            scale = 0.0002 / period if rescale else 1.0
            base = RunConfig(controller="dcarc", contour="circle", set=1, duration=duration, period=period,
                             gain_scale=scale)
            ref = compute_indexes(run_reference(base), "circle")
            cfg = replace(base, mode="realtime", rt_priority=80, controller_cpu=1, plant_cpu=0,
                          allow_overload=True, telemetry_hub="tcp/127.0.0.1:17695")
            label = f"{period * 1e3:g} ms, {'rescaled' if rescale else 'paper'} gains"
            say(f"study period: {label} ...")
            cfg, busload = hilrun.prepare(cfg, BusConfig(), BusConfig.parse(bus))
            try:
                idx = hilrun.run(cfg, out / f"{period * 1e3:g}ms-{'rescaled' if rescale else 'paper'}", busload)
                err = None
            except hilrun.RunError as exc:
                idx, err = None, str(exc).splitlines()[0]
            rows.append({"period_ms": period * 1e3, "gains": "rescaled" if rescale else "paper",
                         "gain_scale": scale, "reference": ref, "realtime": idx, "error": err})
    (out / "study_period.json").write_text(json.dumps(rows, indent=2, default=str) + "\n")
    (out / "study_period.md").write_text(format_study(rows) + "\n")
    plot_study(out / "study_period.png", rows)
    return rows


def _fig(idx, key):
    return float("nan") if not idx else idx["settled"][key]


def format_study(rows: list[dict]) -> str:
    lines = ["| period | gains | lockstep εc,rms [µm] | lockstep εcM [µm] | realtime εc,rms [µm] | realtime εcM [µm] "
             "| realtime overruns | u rms x/y (lockstep) [V] |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ref, rt = r["reference"], r["realtime"]
        lines.append(f"| {r['period_ms']:g} ms | {r['gains']} (×{r['gain_scale']:g}) | {_fig(ref, 'ec_rms_um'):.2f} "
                     f"| {_fig(ref, 'ec_max_um'):.2f} | {_fig(rt, 'ec_rms_um'):.2f} | {_fig(rt, 'ec_max_um'):.2f} "
                     f"| {rt['overruns'] if rt else r['error']} | {ref['u_rms_V'][0]:.2f}/{ref['u_rms_V'][1]:.2f} |")
    return "\n".join(lines) + "\n\nAll figures over t ≥ 0.5 s (`settled`)."


def plot_study(path: Path, rows: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for gains, marker in (("paper", "o"), ("rescaled", "s")):
        sel = [r for r in rows if r["gains"] == gains or (gains == "rescaled" and r["period_ms"] == 0.2)]
        p = [r["period_ms"] for r in sel]
        ax.plot(p, [_fig(r["reference"], "ec_rms_um") for r in sel], marker + "-", label=f"lockstep, {gains} gains")
        ax.plot(p, [_fig(r["realtime"], "ec_rms_um") for r in sel], marker + "--", label=f"realtime, {gains} gains")
    ax.set_xlabel("control period [ms]")
    ax.set_ylabel("εc,rms, t ≥ 0.5 s [µm]")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("DCARC, circle, set 1: contour error against the period")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("what", choices=["period"])
    p.add_argument("--duration", type=float, default=3.0)
    p.add_argument("--bus", default="udp_multicast")
    p.add_argument("--out", default="results/study")


def run(args) -> int:
    from rich.console import Console

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = run_study(out, args.duration, args.bus, console=Console(stderr=True))
    print(format_study(rows))
    return 0

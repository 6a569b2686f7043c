"""`hil report RECORDING`: indexes, timing, report.md and plots from a logger's MCAP recording.

Everything is recomputed from the file (hil.telemetry.recording.read_recording): `write_report`
joins the roles with hil.record.merge_roles, computes hil.indexes.compute_indexes and
hil.rt.timing.timing_summary, and writes indexes.json, report.md and the PNG figures
(hil.plots) next to it.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from hil.command import module_main
from hil.config import PAPER_PERIOD_S
from hil.errors import RecordingError
from hil.extras import has
from hil.indexes import IndexAccumulator
from hil.plots import PeakTrace, draw_figures, plot_commands, plot_error, plot_theta, plot_xy
from hil.record import CYCLE_DTYPE, merge_roles
from hil.rt.verdict import InvalidReason, Reason, TimingAccumulator, judge_reasons, verdict_line, verdict_reasons
from hil.telemetry.codec import ROLES
from hil.telemetry.recording import Scan


def _period(info: dict, controller: np.ndarray) -> float:
    if info and isinstance(info.get("period"), (int, float)):
        return float(info["period"])
    if controller.size > 1:
        return float(np.median(np.diff(controller["t"])))
    return PAPER_PERIOD_S


def timing_verdict(figures: dict, mode: str, outcome: str, lost: int) -> dict:
    """indexes.json's `timing`: the verdict (hil.rt.verdict) first, then the loop's figures. A
    lockstep run keeps no wall-clock period: only its outcome and recording can make it invalid."""
    if mode != "realtime":
        figures = {"cycles": figures.get("cycles", 0)}
    reasons = judge_reasons(figures, outcome, lost) if figures.get("cycles") else [InvalidReason(Reason.NO_CYCLES)]
    return {"valid": not reasons, **verdict_reasons(reasons), "mode": mode, **figures}


class _Joiner:
    """Joins the two roles' samples, each arriving in k order, into pairs of chunks over the same
    cycles: what one role has and the other not yet waits; what the other skipped is dropped."""

    def __init__(self):
        self.pending = {r: [] for r in ROLES}

    def add(self, role: str, rows: np.ndarray) -> None:
        if rows.size:
            self.pending[role].append(rows)

    def ready(self, final: bool = False):
        c = np.concatenate(self.pending["controller"]) if self.pending["controller"] else None
        p = np.concatenate(self.pending["plant"]) if self.pending["plant"] else None
        if c is None or p is None:
            if final:
                self.pending = {r: [] for r in ROLES}
            return None
        upto = max(int(c["k"][-1]), int(p["k"][-1])) if final else min(int(c["k"][-1]), int(p["k"][-1]))
        ci, pi = int(np.searchsorted(c["k"], upto, side="right")), int(np.searchsorted(p["k"], upto, side="right"))
        self.pending = {"controller": [c[ci:]] if ci < c.size else [], "plant": [p[pi:]] if pi < p.size else []}
        return c[:ci], p[:pi]


def analyse_scan(scan: Scan) -> tuple[dict, np.ndarray]:
    """(indexes as written to indexes.json, the decimated rows the figures are drawn from), from
    one streaming pass over the recording: any length in fixed memory."""
    joiner, trace = _Joiner(), PeakTrace(CYCLE_DTYPE)
    acc = timing = None
    early: list[tuple[np.ndarray, np.ndarray]] = []  # the chunks before the run's info is known

    def consume(c, p):
        nonlocal acc, timing
        if acc is None:
            if scan.info is None and not final:
                early.append((c, p))
                return
            info = scan.info or {}
            acc = IndexAccumulator(info.get("contour", "circle"))
            timing = TimingAccumulator(_period(info, c))
            for ec, ep in early:
                feed(ec, ep)
            early.clear()
        feed(c, p)

    def feed(c, p):
        merged = merge_roles(c, p)
        acc.add(merged)
        timing.add(c, p)
        trace.add(merged)

    final = False
    for role, rows in scan.samples():
        joiner.add(role, rows)
        pair = joiner.ready()
        if pair is not None and pair[0].size:
            consume(*pair)
    final = True
    pair = joiner.ready(final=True)
    if pair is not None:
        consume(*pair)
    elif early:
        consume(*early.pop())
    info = scan.info or {}
    if acc is None:
        acc, timing = IndexAccumulator(info.get("contour", "circle")), TimingAccumulator(_period(info, np.zeros(0)))
    indexes = acc.result(scan.info)
    indexes["lost_samples"] = scan.lost_samples()
    end = [e for e in scan.events if e.get("kind") == "end"]
    outcome = next((e.get("outcome") for e in end if e.get("role") == "controller" and e.get("outcome")),
                   "completed")
    indexes["outcome"] = outcome
    figures = timing.figures()
    indexes["timing"] = timing_verdict(figures, info.get("mode", "lockstep"), outcome,
                                       indexes["lost_samples"]["total"])
    indexes["late_rpdo"] = figures.get("late_rpdo", 0)
    indexes["overruns"] = figures.get("overruns", 0)
    stats = scan.logger_stats() or {}
    indexes["rejected"] = stats.get("rejected", {})
    indexes["recording"] = {
        "path": str(scan.path), "complete": scan.complete, "read_error": scan.error,
        "samples": dict(scan.counts), "duplicates": scan.duplicates, "merged_cycles": acc.cycles,
        "events": len(scan.events), "end_events": [e.get("role") for e in end],
        "queue_high_water": stats.get("queue_high_water"), "end_reason": stats.get("end_reason"),
        "end_check": stats.get("end_check"), "access": stats.get("access"),
        "logger_memory": stats.get("memory"),
    }
    return indexes, trace.rows()


# -- report ----------------------------------------------------------------------------------

def _f(v, fmt="{:.3f}") -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "–"
    if isinstance(v, (bool, int, np.integer)):
        return str(v)
    return fmt.format(v) if isinstance(v, (int, float)) else str(v)


def report_markdown(indexes: dict, info: dict | None, figures: list[str], not_drawn: str | None = None) -> str:
    """report.md: the verdict, the indexes, timing, the recording, the figures (their files, or
    why they were not drawn) and the run's configuration."""
    info = info or {}
    name = f"{info.get('controller', '?')} {info.get('contour', '?')} set {info.get('set', '?')}"
    lines = [f"# Run {info.get('run_id', '')} — {name}".rstrip(), ""]
    timing = indexes.get("timing") or {}
    if "valid" in timing:
        lines += [f"**Verdict: {verdict_line(timing['valid'], timing['invalid_reasons'])}** "
                  f"({timing.get('mode', '?')} run, outcome {indexes.get('outcome', '?')})", ""]
    lines += ["## Performance indexes", "",
              "| window | samples | εc,rms [µm] | εcM [µm] | true εc,rms [µm] | ux,rms [V] | uy,rms [V] | within 5 µm |",
              "|---|---|---|---|---|---|---|---|"]
    for label, w in (("whole run", indexes), ("first period", indexes.get("first_period", {})),
                     ("settled (t ≥ 0.5 s)", indexes.get("settled", {}))):
        u = w.get("u_rms_V") or [None, None]
        frac = w.get("within_5um_fraction")
        lines.append(f"| {label} | {w.get('samples', '–')} | {_f(w.get('ec_rms_um'), '{:.2f}')} | "
                     f"{_f(w.get('ec_max_um'), '{:.2f}')} | {_f(w.get('true_ec_rms_um'), '{:.2f}')} | "
                     f"{_f(u[0])} | {_f(u[1])} | {_f(None if frac is None else 100 * frac, '{:.1f} %')} |")
    lost = indexes.get("lost_samples", {})
    rec = indexes.get("recording", {})
    lines += ["", f"Cycles: {indexes.get('cycles')}; lost samples: controller {lost.get('controller')}, "
              f"plant {lost.get('plant')}, total {lost.get('total')}; late RPDOs "
              f"{indexes.get('late_rpdo')}, overruns {indexes.get('overruns')}.", ""]
    th = indexes.get("theta_hat_final") or []
    if th and any(v is not None for v in th):
        lines += ["Final θ̂: " + ", ".join(_f(v, "{:.4g}") for v in th), ""]
    lines += ["## Timing", ""]
    timing = indexes.get("timing")
    if timing:
        lines += ["| statistic | value |", "|---|---|"]
        for k, v in timing.items():
            if k not in ("valid", "invalid_reasons", "invalid_codes", "invalid_figures"):
                lines.append(f"| {k} | {_f(v, '{:.2f}') if isinstance(v, float) else _f(v)} |")
    else:
        lines.append("No timing in this recording (sync_ns/wake_ns all zero).")
    lines += ["", "## Recording", "",
              f"- file: `{rec.get('path')}` ({'complete' if rec.get('complete') else 'cut short: read up to the last complete chunk'})",
              f"- samples: {rec.get('samples')}, duplicates: {rec.get('duplicates')}, merged cycles: {rec.get('merged_cycles')}",
              f"- end: {rec.get('end_reason')}; end events from: {rec.get('end_events')}; "
              f"logger queue high-water mark: {rec.get('queue_high_water')}"]
    if rec.get("read_error"):
        lines.append(f"- reading stopped at: {rec['read_error']}")
    if figures or not_drawn:
        lines += ["", "## Figures", ""] + [f"![{f}]({f})" for f in figures] + ([not_drawn] if not_drawn else [])
    lines += ["", "## Run configuration", "", "```json", json.dumps(info, indent=2, sort_keys=True,
                                                                     default=str), "```", ""]
    return "\n".join(lines)


def write_report(recording: Path, out_dir: Path, plots: bool = True) -> dict:
    """indexes.json, report.md and (with `plots`) the PNGs in `out_dir`, computed from `recording`;
    returns the indexes."""
    out_dir = Path(out_dir)
    scan = Scan(Path(recording))
    indexes, cycles = analyse_scan(scan)
    if not indexes["cycles"]:
        raise RecordingError(f"{recording}: the recording holds no complete cycle (controller "
                             f"samples {scan.counts['controller']}, plant samples "
                             f"{scan.counts['plant']}): nothing to report")
    out_dir.mkdir(parents=True, exist_ok=True)
    info = scan.info or {}
    contour = info.get("contour", "circle")
    label = str(info.get("controller", "actual"))
    figures: list[str] = []
    not_drawn = None
    if cycles.size and not plots:
        not_drawn = f"not drawn (plots = false): `hil report {recording}` draws them"
    elif cycles.size and not has("plots"):
        not_drawn = "not drawn: the 'plots' extra is not installed (pip install -e '.[plots]')"
    elif cycles.size:
        name = f"{label} {contour} set {info.get('set', '?')}"
        figures = draw_figures([
            ("contour_xy.png", lambda: plot_xy(out_dir / "contour_xy.png", contour, cycles, label)),
            ("contour_error.png", lambda: plot_error(out_dir / "contour_error.png", cycles, f"{name}: contour error")),
            ("commands.png", lambda: plot_commands(out_dir / "commands.png", cycles, f"{name}: commands")),
            # the longest to draw (eight panels), so the one drawn beside the others
            ("theta_hat.png", lambda: plot_theta(out_dir / "theta_hat.png", cycles, f"{name}: θ̂"))])
    tmp = out_dir / "indexes.json.tmp"
    tmp.write_text(json.dumps(indexes, indent=2, sort_keys=True, default=str) + "\n")
    tmp.replace(out_dir / "indexes.json")
    (out_dir / "report.md").write_text(report_markdown(indexes, scan.info, figures, not_drawn))
    return indexes


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", help="a logger's recording.mcap")
    p.add_argument("--out", default=None, help="output directory (default: the recording's)")


def run(args) -> int:
    recording = Path(args.recording)
    if not recording.is_file():
        raise RecordingError(f"{recording}: no such recording")
    out = Path(args.out) if args.out else recording.parent
    idx = write_report(recording, out)
    lost = idx["lost_samples"]
    print(f"{idx['cycles']} cycles; εc,rms {_f(idx['ec_rms_um'], '{:.2f}')} µm, "
          f"εcM {_f(idx['ec_max_um'], '{:.2f}')} µm; lost samples {lost['total']} -> "
          f"{out / 'indexes.json'}, {out / 'report.md'}")
    return 0


def main(argv: list[str] | None = None) -> int:
    return module_main("hil report", __doc__.split("\n\n")[0], add_arguments, run, argv)


if __name__ == "__main__":
    sys.exit(main())

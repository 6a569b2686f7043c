"""`hil report RECORDING`: indexes, timing, report.md and plots from a logger's MCAP recording.

Everything is recomputed from the file: `read_recording` reads the /controller/cycles,
/plant/cycles, /events and /info channels (see hil.logger), tolerating a file cut short (a killed
logger: no summary, no footer, a partial last chunk); `write_report` joins the roles with
hil.record.merge_roles, computes hil.indexes.compute_indexes and hil.timing.timing_summary, and
writes indexes.json, report.md and the PNG figures next to it.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import telemetry as tm
from .record import merge_roles

TOPIC_ROLES = {"/controller/cycles": "controller", "/plant/cycles": "plant"}


@dataclass
class Recording:
    path: Path
    rows: dict[str, np.ndarray]            # role -> TELEMETRY_DTYPES[role], sorted by seq, unique
    events: list[dict] = field(default_factory=list)
    info: dict | None = None
    complete: bool = False                 # the file has its footer (the logger closed it)
    error: str | None = None               # why reading stopped early, if it did
    duplicates: dict[str, int] = field(default_factory=dict)

    @property
    def controller(self) -> np.ndarray:
        return tm.strip_seq(self.rows["controller"], "controller")

    @property
    def plant(self) -> np.ndarray:
        return tm.strip_seq(self.rows["plant"], "plant")

    def lost_samples(self) -> dict:
        """Per role: sequence numbers missing between 0 and the last one the role announced
        (the largest seq seen, or the ``samples`` count of its last event)."""
        out = {}
        for role in tm.ROLES:
            seq = self.rows[role]["seq"]
            announced = max([int(e.get("samples", 0)) for e in self.events
                             if e.get("role") == role and isinstance(e.get("samples"), int)] or [0])
            expected = max(int(seq[-1]) + 1 if seq.size else 0, announced)
            out[role] = int(expected - seq.size)
        out["total"] = sum(out[r] for r in tm.ROLES)
        return out

    def logger_stats(self) -> dict | None:
        for e in reversed(self.events):
            if e.get("kind") == "logger_stats":
                return e
        return None


def _fill(role: str, messages: list[bytes]) -> np.ndarray:
    dtype = tm.TELEMETRY_DTYPES[role]
    out = np.zeros(len(messages), dtype)
    names = dtype.names
    cols: dict[str, list] = {n: [] for n in names}
    for m in messages:
        d = json.loads(m)
        for n in names:
            cols[n].append(d.get(n))
    for n in names:
        sub = dtype.fields[n][0]
        if sub.shape:
            vals = [[math.nan if v is None else v for v in (x or [])] or [math.nan] * sub.shape[0]
                    for x in cols[n]]
            out[n] = np.asarray(vals, dtype=np.float64).reshape((-1,) + sub.shape) if vals else 0
        elif sub.kind == "f":
            out[n] = np.asarray([math.nan if v is None else v for v in cols[n]], dtype=np.float64)
        else:
            out[n] = np.asarray([0 if v is None else v for v in cols[n]], dtype=sub)
    return out


def read_recording(path: Path) -> Recording:
    """Read a logger recording, up to the last complete chunk if the file was cut short."""
    from mcap.records import Channel, Footer, Message, Schema
    from mcap.stream_reader import StreamReader

    path = Path(path)
    channels: dict[int, str] = {}
    raw: dict[str, list[bytes]] = {r: [] for r in tm.ROLES}
    events, infos = [], []
    complete, error = False, None
    with open(path, "rb") as f:
        reader = StreamReader(f, validate_crcs=True)
        try:
            for rec in reader.records:
                if isinstance(rec, Channel):
                    channels[rec.id] = rec.topic
                elif isinstance(rec, Message):
                    topic = channels.get(rec.channel_id)
                    if topic in TOPIC_ROLES:
                        raw[TOPIC_ROLES[topic]].append(rec.data)
                    elif topic == "/events":
                        events.append((rec.log_time, json.loads(rec.data)))
                    elif topic == "/info":
                        infos.append((rec.log_time, json.loads(rec.data)))
                elif isinstance(rec, Footer):
                    complete = True
                elif isinstance(rec, Schema):
                    pass
        except Exception as exc:  # a truncated or damaged tail: keep what was complete
            error = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    complete = complete and error is None  # the footer and the closing magic
    rows, dups = {}, {}
    for role in tm.ROLES:
        a = _fill(role, raw[role])
        a = a[np.argsort(a["seq"], kind="stable")]
        if a.size:
            keep = np.concatenate(([True], np.diff(a["seq"]) != 0))
            dups[role] = int((~keep).sum())
            a = a[keep]
        else:
            dups[role] = 0
        rows[role] = a
    events.sort(key=lambda x: x[0])
    info = infos[-1][1] if infos else None
    return Recording(path, rows, [e for _, e in events], info, complete, error, dups)


def _align(controller: np.ndarray, plant: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The cycles both roles recorded, in k order (a lost batch leaves a hole in one role)."""
    if controller.size == 0 or plant.size == 0:
        return controller[:0], plant[:0]
    c = controller[np.argsort(controller["k"], kind="stable")]
    p = plant[np.argsort(plant["k"], kind="stable")]
    if c.size == p.size and np.array_equal(c["k"], p["k"]):
        return c, p
    common, ic, ip = np.intersect1d(c["k"], p["k"], assume_unique=False, return_indices=True)
    return c[ic], p[ip]


def _period(info: dict, controller: np.ndarray) -> float:
    if info and isinstance(info.get("period"), (int, float)):
        return float(info["period"])
    if controller.size > 1:
        return float(np.median(np.diff(controller["t"])))
    return 0.0002


def analyse(rec: Recording) -> tuple[dict, np.ndarray]:
    """(indexes dict as written to indexes.json, merged CYCLE_DTYPE rows)."""
    from .indexes import compute_indexes
    from .timing import timing_summary

    info = rec.info or {}
    contour = info.get("contour", "circle")
    c, p = _align(rec.controller, rec.plant)
    cycles = merge_roles(c, p)
    indexes = compute_indexes(cycles, contour, rec.info)
    indexes["lost_samples"] = rec.lost_samples()
    n = cycles.size
    if n and (np.any(c["sync_ns"] != 0) or np.any(c["wake_ns"] != 0)):
        indexes["timing"] = timing_summary(
            sync_times_ns=c["sync_ns"], wake_ns=c["wake_ns"], period_s=_period(info, c),
            compute_ns=c["compute_ns"], deadline_misses=int(p["rpdo_late"].sum()),
            overruns=int(c["overrun"].sum()))
    indexes["late_rpdo"] = int(p["rpdo_late"].sum()) if n else 0
    indexes["overruns"] = int(c["overrun"].sum()) if n else 0
    stats = rec.logger_stats() or {}
    end = [e for e in rec.events if e.get("kind") == "end"]
    indexes["recording"] = {
        "path": str(rec.path), "complete": rec.complete, "read_error": rec.error,
        "samples": {r: int(rec.rows[r].size) for r in tm.ROLES},
        "duplicates": rec.duplicates, "merged_cycles": int(n),
        "events": len(rec.events), "end_events": [e.get("role") for e in end],
        "queue_high_water": stats.get("queue_high_water"), "end_reason": stats.get("end_reason"),
    }
    return indexes, cycles


# -- figures ---------------------------------------------------------------------------------

def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_xy(path: Path, contour: str, cycles: np.ndarray, label: str, magnify: float = 1000.0) -> None:
    """Desired contour and the actual one with the normal error magnified."""
    from .plots import contour_xy

    contour_xy(path, contour, {label: {"t": cycles["t"], "eps_c": cycles["eps_c"]}}, magnify,
               title=f"{contour}: X-Y contour (contour error magnified {magnify:g}x)")


def plot_error(path: Path, cycles: np.ndarray, title: str) -> None:
    from .plots import contour_error

    contour_error(path, title, {"run": {"t": cycles["t"], "eps_c": cycles["eps_c"]}})


def plot_commands(path: Path, cycles: np.ndarray, title: str) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8, 3))
    ax.plot(cycles["t"], cycles["u_x"], lw=0.6, label="u_x")
    ax.plot(cycles["t"], cycles["u_y"], lw=0.6, label="u_y")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("u [V]")
    ax.set_title(title)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


THETA_LABELS = ["θ1 Mx", "θ2 My", "θ3 Bx", "θ4 By", "θ5 Ax", "θ6 Ay", "θ7 dnx", "θ8 dny"]


def plot_theta(path: Path, cycles: np.ndarray, title: str) -> bool:
    th = cycles["theta_hat"]
    if th.size == 0 or np.all(np.isnan(th)):
        return False  # PID: no estimates
    plt = _plt()
    fig, axes = plt.subplots(4, 2, figsize=(9, 7), sharex=True)
    for i, ax in enumerate(axes.T.flat):
        ax.plot(cycles["t"], th[:, i], lw=0.7)
        ax.set_ylabel(THETA_LABELS[i], fontsize=8)
        ax.ticklabel_format(axis="y", useOffset=False)
        ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return True


# -- report ----------------------------------------------------------------------------------

def _f(v, fmt="{:.3f}") -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "–"
    if isinstance(v, (bool, int, np.integer)):
        return str(v)
    return fmt.format(v) if isinstance(v, (int, float)) else str(v)


def report_markdown(indexes: dict, info: dict | None, figures: list[str]) -> str:
    info = info or {}
    name = f"{info.get('controller', '?')} {info.get('contour', '?')} set {info.get('set', '?')}"
    lines = [f"# Run {info.get('run_id', '')} — {name}".rstrip(), ""]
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
    if figures:
        lines += ["", "## Figures", ""] + [f"![{f}]({f})" for f in figures]
    lines += ["", "## Run configuration", "", "```json", json.dumps(info, indent=2, sort_keys=True,
                                                                     default=str), "```", ""]
    return "\n".join(lines)


def write_report(recording: Path, out_dir: Path) -> dict:
    """indexes.json, report.md and the PNGs in `out_dir`, computed from `recording`; returns the
    indexes."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rec = read_recording(Path(recording))
    indexes, cycles = analyse(rec)
    info = rec.info or {}
    contour = info.get("contour", "circle")
    label = str(info.get("controller", "actual"))
    figures = []
    if cycles.size:
        name = f"{label} {contour} set {info.get('set', '?')}"
        plot_xy(out_dir / "contour_xy.png", contour, cycles, label)
        plot_error(out_dir / "contour_error.png", cycles, f"{name}: contour error")
        plot_commands(out_dir / "commands.png", cycles, f"{name}: commands")
        figures = ["contour_xy.png", "contour_error.png", "commands.png"]
        if plot_theta(out_dir / "theta_hat.png", cycles, f"{name}: θ̂"):
            figures.append("theta_hat.png")
    tmp = out_dir / "indexes.json.tmp"
    tmp.write_text(json.dumps(indexes, indent=2, sort_keys=True, default=str) + "\n")
    tmp.replace(out_dir / "indexes.json")
    (out_dir / "report.md").write_text(report_markdown(indexes, rec.info, figures))
    return indexes


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", help="a logger's recording.mcap")
    p.add_argument("--out", default=None, help="output directory (default: the recording's)")


def run(args) -> int:
    recording = Path(args.recording)
    if not recording.is_file():
        raise ValueError(f"{recording}: no such recording")
    out = Path(args.out) if args.out else recording.parent
    idx = write_report(recording, out)
    lost = idx["lost_samples"]
    print(f"{idx['cycles']} cycles; εc,rms {_f(idx['ec_rms_um'], '{:.2f}')} µm, "
          f"εcM {_f(idx['ec_max_um'], '{:.2f}')} µm; lost samples {lost['total']} -> "
          f"{out / 'indexes.json'}, {out / 'report.md'}")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="hil report", description=__doc__.split("\n\n")[0])
    add_arguments(p)
    try:
        return run(p.parse_args(argv))
    except (ValueError, OSError) as exc:
        print(f"hil report: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

"""`hil bench --soak [--minutes M]`: a long realtime run, with each role's memory, CPU, lost
samples and timing sampled every few seconds, to show that nothing grows with the run.

Every role streams its record to disk in chunks (hil.record), the logger streams the recording,
and the report is computed in one streaming pass, so a run of any length holds one chunk per
role in memory. The figures: each process's resident memory (VmRSS) and CPU, from /proc; the
telemetry a monitor on the run's hub sees (samples, gaps, the loop's recent wake lateness).
"""
from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np

from hil.config import BusConfig, RunConfig
from hil.errors import RunError
from hil.experiments import run as hilrun
from hil.net import free_port

SAMPLE_EVERY_S = 5.0

# After the first minute (start-up: imports, JIT-free warm-up, the first chunks) a role may grow
# by at most this much over a 30-minute soak: 50 MB, i.e. 1.7 MB a minute.
GROWTH_BUDGET_MB_PER_MIN = 50.0 / 29.0


def proc_figures(pid: int) -> dict | None:
    """VmRSS [MB] and CPU seconds (user + system) of a live process, from /proc."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
        stat = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    rss_kb = next((int(line.split()[1]) for line in status.splitlines() if line.startswith("VmRSS:")), 0)
    ticks = 100.0  # USER_HZ
    return {"rss_mb": rss_kb / 1024.0, "cpu_s": (int(stat[11]) + int(stat[12])) / ticks}


class Sampler:
    """Samples the run's processes every `every_s` seconds, and a monitor's view of its hub."""

    def __init__(self, cfg: RunConfig, every_s: float = SAMPLE_EVERY_S, monitor: bool = True):
        self.cfg, self.every_s, self.monitor = cfg, every_s, monitor
        self.samples: list[dict] = []
        self.procs: dict = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="soak-sampler", daemon=True)
        self.t0 = None

    def on_start(self, procs: dict) -> None:
        self.procs = dict(procs)
        self.t0 = time.monotonic()
        self._thread.start()

    def _loop(self) -> None:
        from hil.telemetry.monitor import Monitor, MonitorState
        from hil.telemetry.session import loopback_session

        try:
            session_cm = (loopback_session("client", [self.cfg.telemetry_hub])
                          if self.cfg.telemetry_hub and self.monitor else None)
        except Exception:  # no hub: sample the processes only
            session_cm = None
        session = session_cm.__enter__() if session_cm else None
        monitor = Monitor(session, self.cfg.run_id, MonitorState(self.cfg.run_id)) if session else None
        try:
            while not self._stop.wait(self.every_s):
                row = {"t_s": time.monotonic() - self.t0}
                for name, proc in self.procs.items():
                    row[name] = proc_figures(proc.pid)
                if monitor is not None:
                    monitor.poll()
                    f = monitor.state.figures()
                    row["telemetry"] = {"samples": f["samples"], "gaps": f["gaps"], "wake_p99_us": f["wake_p99_us"],
                                        "period_jitter_max_us": f["period_jitter_max_us"]}
                self.samples.append(row)
        finally:
            if monitor is not None:
                monitor.close()
            if session_cm is not None:
                session_cm.__exit__(None, None, None)

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(10)


def growth_mb_per_min(samples: list[dict], role: str, after_s: float = 60.0, window_s: float = 10.0) -> float | None:
    """The slope [MB/min] of a role's RSS floor after the first `after_s` seconds, while the run
    goes on (both roles alive: after it the logger writes the report, which is not the run's
    growth). The floor is the least RSS of each `window_s` window, fitted by least squares: a
    leak raises the floor, while the logger's backlog (batches queued while the realtime roles
    hold both CPUs, written and freed seconds later) only raises the peaks."""
    roles = {r for r in ("controller", "plant") if samples and samples[0].get(r)}
    pts = [(s["t_s"], s[role]["rss_mb"]) for s in samples
           if s.get(role) and s["t_s"] >= after_s and all(s.get(r) for r in roles)]
    if len(pts) < 3:
        return None
    t, rss = np.array(pts).T
    window = np.floor((t - t[0]) / window_s)
    floor = [(t[window == w][np.argmin(rss[window == w])], rss[window == w].min()) for w in np.unique(window)]
    if len(floor) >= 3:
        t, rss = np.array(floor).T
    return float(np.polyfit(t / 60.0, rss, 1)[0])


def logger_growth_mb_per_min(memory: list | None, after_s: float, idle_queue: int = 4) -> float | None:
    """The slope [MB/min] of the logger's own RSS samples (its ``logger_memory``: t, RSS, batches
    queued) taken with at most `idle_queue` batches queued, after `after_s`: the memory it keeps,
    without the backlog it has yet to write."""
    pts = [(t, rss) for t, rss, queued in (memory or []) if t >= after_s and rss is not None and queued <= idle_queue]
    if len(pts) < 3:
        return None
    t, rss = np.array(pts).T
    return float(np.polyfit(t / 60.0, rss, 1)[0])


# the communication-loss stop at 0.5 s without a fresh TPDO, the contour and following errors out of reach
SOAK_ENVELOPE = {"stale_cycles": 2500, "contour_error_m": 0.05, "following_error_m": 0.05}


def soak(out: Path, minutes: float = 30.0, bus: BusConfig | None = None, port: int | None = None,
         every_s: float = SAMPLE_EVERY_S, after_s: float = 60.0, console=None, monitor: bool = True,
         period: float = 2e-4) -> dict:
    say = console.print if console else print
    out = Path(out)
    cfg = RunConfig(controller="dcarc", contour="circle", set=1, duration=minutes * 60.0, mode="realtime", period=period,
                    rt_priority=80, controller_cpu=1, plant_cpu=0, telemetry_hub=f"tcp/127.0.0.1:{port or free_port()}",
                    # a soak measures memory, loss and the verdict over half an hour: a stall of
                    # the host (the torque in force integrated for its length) is the verdict's to
                    # name, not a reason to end the run. The travel and speed limits stay: they
                    # stop a run that goes away, whatever the cause.
                    envelope=SOAK_ENVELOPE)
    cfg, busload = hilrun.prepare(cfg, BusConfig(), bus)
    cfg.run_id = cfg.run_id or hilrun.make_run_id(cfg)
    sampler = Sampler(cfg, every_s, monitor)
    say(f"soak: a {minutes:g}-minute realtime run at {period * 1e3:g} ms over {cfg.bus['interface']}, sampled every "
        f"{every_s:g} s ...")
    error = None
    try:
        idx = hilrun.run(cfg, out, busload, on_start=sampler.on_start)
    except RunError as exc:
        error = str(exc).splitlines()[0]
        path = out / "indexes.json"
        idx = json.loads(path.read_text()) if path.exists() else {}
    finally:
        sampler.stop()
    roles = sorted(sampler.procs)
    growth = {r: growth_mb_per_min(sampler.samples, r, after_s) for r in roles}
    # the logger's own samples, where they are: its RSS with nothing left to write
    memory = (idx.get("recording") or {}).get("logger_memory")
    own = logger_growth_mb_per_min(memory, after_s)
    if own is not None:
        growth["logger_with_backlog"] = growth.get("logger")
        growth["logger"] = own
    result = {"date": time.strftime("%Y-%m-%d %H:%M"), "out": str(out), "minutes": minutes, "period_s": period, "bus": cfg.bus["interface"],
              "samples": sampler.samples, "growth_mb_per_min": growth, "budget_mb_per_min": GROWTH_BUDGET_MB_PER_MIN,
              "lost_samples": idx.get("lost_samples"), "timing": idx.get("timing"), "cycles": idx.get("cycles"),
              "error": error, "indexes_match_report": _report_matches(out, idx)}
    _plot(out / "soak_rss.png", sampler.samples, roles, minutes, period)
    (out / "soak.json").write_text(json.dumps(result, indent=2, default=str) + "\n")
    return result


def _report_matches(out: Path, idx: dict) -> bool | None:
    """Whether `hil report` on the recording gives the run's own indexes.json (to 1e-9)."""
    rec = out / "recording.mcap"
    if not rec.exists() or not idx:
        return None
    from hil.telemetry.report import write_report

    again = write_report(rec, out / "report-again")
    keys = ("ec_rms_um", "ec_max_um", "true_ec_rms_um", "cycles")
    return all(abs((again.get(k) or 0) - (idx.get(k) or 0)) <= 1e-9 * max(1.0, abs(idx.get(k) or 0)) for k in keys)


def _plot(path: Path, samples: list[dict], roles: list[str], minutes: float, period: float = 2e-4) -> None:
    from hil.plots import pyplot

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8, 4))
    for role in roles:
        pts = [(s["t_s"] / 60.0, s[role]["rss_mb"]) for s in samples if s.get(role)]
        if pts:
            t, rss = np.array(pts).T
            ax.plot(t, rss, label=role)
    ax.set_xlabel("time [min]")
    ax.set_ylabel("resident memory [MB]")
    ax.set_title(f"Soak: {minutes:g}-minute realtime run at {period * 1e3:g} ms, RSS of each process")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def format_soak(r: dict) -> str:
    roles = sorted(x for x in r["growth_mb_per_min"] if not x.endswith("_with_backlog"))
    lines = [f"{r['minutes']:g}-minute realtime run at {r.get('period_s', 2e-4) * 1e3:g} ms over {r['bus']}, {r.get('cycles')} cycles; lost samples "
             f"{(r.get('lost_samples') or {}).get('total')}; indexes.json equals `hil report` of the recording: "
             f"{r.get('indexes_match_report')}; verdict: "
             f"{'VALID' if (r.get('timing') or {}).get('valid') else 'INVALID ' + str((r.get('timing') or {}).get('invalid_reasons'))}",
             "", "| t [min] | " + " | ".join(f"{x} RSS [MB] | {x} CPU [s]" for x in roles) + " | the live monitor's gaps (a best-effort ring; the recording's losses are above) |",
             "|---|" + "---|---|" * len(roles) + "---|"]
    step = max(1, len(r["samples"]) // 12)
    for s in r["samples"][::step]:
        cells = []
        for x in roles:
            v = s.get(x) or {}
            cells += [f"{v.get('rss_mb', float('nan')):.1f}", f"{v.get('cpu_s', float('nan')):.1f}"]
        gaps = (s.get("telemetry") or {}).get("gaps")
        lines.append(f"| {s['t_s'] / 60:.2f} | " + " | ".join(cells) + f" | {gaps} |")
    lines += ["", "| process | RSS growth after the first minute [MB/min] | budget |", "|---|---|---|"]
    for x, g in sorted(r["growth_mb_per_min"].items()):
        what = "logger, RSS with its backlog (external samples)" if x.endswith("_with_backlog") else x
        lines.append(f"| {what} | {'–' if g is None else f'{g:.3f}'} | {r['budget_mb_per_min']:.2f} |")
    return "\n".join(lines)

"""`hil bench --fidelity`: does a realtime run measure the controller, or the bench?

N realtime runs of one case beside the lockstep reference of the same delay model (one period
of transport delay in-period, two when pipelined), on this machine, in one invocation, with
cyclictest's wake-up latency measured in the same invocation. A realtime figure counts only
beside that reference, with the run's timing verdict (hil.rt.verdict). After each run cyclictest
runs alone on the roles' CPUs for as long as a run: whether the machine itself, with no bench on
it, stalls a loop as long as the verdict's budget (is it the quiet machine the criteria ask for).
"""
from __future__ import annotations

import contextlib
import json
import math
import time
from pathlib import Path

import numpy as np

from hil.config import PAPER_PERIOD_S, BusConfig, EnvelopeLimits, RunConfig
from hil.errors import RecordingError, RunError
from hil.experiments import run as hilrun
from hil.experiments.reference import run_reference, write_run
from hil.net import free_port
from hil.record import load_record
from hil.rt.timing import run_cyclictest, wake_percentiles
from hil.rt.verdict import InvalidReason, Reason, stall_budget_s

CASE = {"controller": "dcarc", "contour": "circle", "set": 1, "duration": 3.0}
# What must hold (docs/realtime.md): settled eps_c rms within 1.2x of lockstep in 9 of 10 runs, the
# valid runs' settled eps_cM within 2x, no run ending in a stop, 9 of 10 valid or invalid by host
# stalls alone, overruns at most 0.5 % (median over the runs), the controller's SYNC->RPDO within
# 30 us at p50 and 60 us at p99 and the plant's SYNC->TPDO within 10 us at p50 in every run,
# wake-lateness p99 within 1.5x of cyclictest's p99, each loop within 25 % of its core.
TARGETS = {"rms_ratio": 1.2, "rms_share": 0.9, "max_ratio": 2.0, "valid_share": 0.9, "overrun_fraction": 0.005,
           "sync_to_rpdo_p50_us": 30.0, "sync_to_rpdo_p99_us": 60.0, "plant_sync_to_tpdo_p50_us": 10.0,
           "wake_p99_ratio": 1.5, "cpu_share": 0.25}


# the reasons' codes (hil.rt.verdict.Reason) that a stall of 2 ms or more gives: of the loop, of
# its samples, and the communication-loss stop (25 held cycles in a row) one of 5 ms ends in
STALL_CODES = frozenset({Reason.STALL.name, Reason.NO_SAMPLE.name, Reason.COMMUNICATION_LOSS.name})


def stalls_only(codes: list[str]) -> bool:
    """Whether a run is invalid by stalls alone, from its reasons' codes (the names of
    hil.rt.verdict.Reason, as a row's `invalid_codes` keeps them): what it kept of its period
    (overruns, held commands, skipped ticks, drift) was within budget, and a stall of its loop or
    of its samples is all it failed on (the machine's, or a role's that the run cannot tell
    apart). The run's ending (ENDED) counts with a communication-loss stop: that stop is a fault
    stop, so the outcome ENDED names is then 'fault'."""
    lost = Reason.COMMUNICATION_LOSS.name in codes
    return bool(codes) and all(c in STALL_CODES or (lost and c == Reason.ENDED.name) for c in codes)


def run_error_reason(exc: RunError, idx: dict) -> InvalidReason:
    """The run's stop or failure as a reason: the first line of its RunError for the message, its
    code from what the run recorded, never from the message: the controller's stop as
    hil.experiments.run.stop_code classified it (indexes.json's `stop`), or FAILED where a
    process failed (no stop of the controller's)."""
    message = str(exc).splitlines()[0]
    if exc.outcome not in hilrun.STOPS.values():
        return InvalidReason(Reason.FAILED, {"message": message})
    return InvalidReason(Reason[(idx.get("stop") or {}).get("code") or Reason.STOPPED.name], {"message": message})


def _cyclictest(**kwargs) -> dict:
    """`run_cyclictest`, or ``{"error": why}`` where it is missing or fails (the table says it)."""
    try:
        return run_cyclictest(**kwargs)
    except Exception as exc:  # any failure: reported in the table
        return {"error": str(exc)}


def machine_alone(period: float, seconds: float, cpus: tuple[int, ...] = (1, 0)) -> dict:
    """cyclictest alone on the roles' CPUs for as long as a run: the stalls the machine itself
    gives a loop at this period, beside the runs. A stall is a wake-up late by the stall budget
    less a period or more (a gap of the budget between two wake-ups, as the verdict measures)."""
    stall_s = stall_budget_s(period)
    at_least = round((stall_s - period) * 1e6)
    cyc = _cyclictest(period_us=round(period * 1e6), loops=round(seconds / period), priority=80,
                      histmax_us=max(20000, at_least), at_least_us=at_least,
                      extra_args=("-t", str(len(cpus)), "-a", ",".join(map(str, cpus))))
    if "error" in cyc:
        return {"error": cyc["error"].splitlines()[0], "seconds": seconds}
    return {"seconds": seconds, "cpus": list(cpus), "stall_ms": stall_s * 1e3, "late_us_at_least": at_least,
            "stalls": cyc["at_least"], "max_us": cyc["max_us"], "thread_max_us": cyc["thread_max_us"]}


def _settled(idx: dict) -> tuple[float, float]:
    st = idx.get("settled", {})
    return float(st.get("ec_rms_um", float("nan"))), float(st.get("ec_max_um", float("nan")))


# The fidelity runs measure the loop: a stall of the VM's vCPU (2-30 ms, docs/realtime.md) is judged
# by the verdict's stall budget, beside the machine alone, not ended by the master's communication-
# loss stop, whose default (25 cycles) is for a drive that went silent. The envelope's other limits
# (contour and following error, speed, travel) stay as they are.
FIDELITY_STALE_S = 0.05


def fidelity_stale_cycles(period: float) -> int:
    return max(EnvelopeLimits().stale_cycles, math.ceil(FIDELITY_STALE_S / period))


def fidelity(out: Path, runs: int = 10, bus: BusConfig | None = None, pipeline: bool = False,
             period: float = PAPER_PERIOD_S, port: int | None = None, console=None, case: dict | None = None) -> dict:
    """`port`: the telemetry hub's for every run; None asks the kernel for a free one per run.
    `case`: RunConfig fields over CASE (another controller, profile, drives, gain scale)."""
    say = console.print if console else print
    out = Path(out)
    case = {**CASE, **(case or {})}
    ref_cfg = RunConfig(**case, period=period, pipeline=pipeline).validate()
    say(f"fidelity: lockstep reference ({'two periods' if pipeline else 'one period'} of delay) ...")
    ref = write_run(out / "reference", ref_cfg, run_reference(ref_cfg), keep_cycles=False)
    ref_rms, ref_max = _settled(ref)
    rows, wakes = [], []
    for i in range(runs):
        envelope = {"stale_cycles": fidelity_stale_cycles(period), **case.get("envelope", {})}
        cfg = RunConfig(**{**case, "envelope": envelope}, period=period, mode="realtime", rt_priority=80,
                        controller_cpu=1, plant_cpu=0, pipeline=pipeline,
                        telemetry_hub=f"tcp/127.0.0.1:{port or free_port()}")
        cfg, busload = hilrun.prepare(cfg, BusConfig(), bus)
        run_dir = out / f"run{i + 1:02d}"
        error = None
        say(f"fidelity: realtime run {i + 1} of {runs} over {cfg.bus['interface']} ...")
        try:
            idx = hilrun.run(cfg, run_dir, busload)
        except RunError as exc:
            path = run_dir / "indexes.json"
            idx = json.loads(path.read_text()) if path.exists() else {}
            error = run_error_reason(exc, idx)
        timing = idx.get("timing", {})
        rms, mx = _settled(idx)
        cycles = max(1, timing.get("cycles", 0) + timing.get("skipped_ticks", 0))
        rows.append({"run": i + 1, "bus": cfg.bus["interface"], "settled_ec_rms_um": rms, "settled_ec_max_um": mx,
                     "rms_ratio": rms / ref_rms, "max_ratio": mx / ref_max,
                     "overruns": timing.get("overruns"), "overrun_fraction": (timing.get("overruns") or 0) / cycles,
                     "skipped_ticks": timing.get("skipped_ticks"), "held": timing.get("held"),
                     "late_rpdo": timing.get("late_rpdo"), "longest_stall_ms": 1e3 * timing.get("longest_stall_s", 0.0),
                     "wake_p99_us": timing.get("wake_p99_us"), "valid": bool(timing.get("valid")) and error is None,
                     "plant_sync_to_tpdo_p50_us": timing.get("plant_sync_to_tpdo_p50_us"),
                     "sync_to_rpdo_p50_us": timing.get("sync_to_rpdo_p50_us"),
                     "sync_to_rpdo_p99_us": timing.get("sync_to_rpdo_p99_us"),
                     "cpu_share": {role: (loop or {}).get("cpu_share")
                                   for role, loop in (idx.get("loops") or {}).items()},
                     # SYNCs that were queued when the plant woke for them: its lead was shorter
                     # than its timer's lateness, and the TPDO waited for the wake-up
                     "plant_at_wake_fraction": _fraction(((idx.get("loops") or {}).get("plant") or {}).get("syncs_at_wake"),
                                                         cycles),
                     "stopped": idx.get("outcome") in ("fault", "envelope"),
                     "tpdo_read_p50_us": timing.get("tpdo_read_p50_us"),
                     "invalid_reasons": timing.get("invalid_reasons", []) + ([error.message] if error else []),
                     # an indexes.json older than the codes has none: its run counts as not by stalls alone
                     "invalid_codes": timing.get("invalid_codes", []) + ([error.code.name] if error else [])})
        with contextlib.suppress(RecordingError):
            wakes.append(np.array(load_record(run_dir / "controller.rec")["wake_ns"]))
        cpus = (cfg.controller_cpu, cfg.plant_cpu)
        say(f"fidelity: cyclictest alone on CPUs {cpus[0]} and {cpus[1]} for {case['duration']:g} s after run {i + 1} ...")
        rows[-1]["machine"] = machine_alone(period, case["duration"], cpus)
    say("fidelity: cyclictest, same invocation ...")
    cyc = _cyclictest(period_us=round(period * 1e6), loops=int(case["duration"] / period), priority=80)
    ours = wake_percentiles(np.concatenate(wakes)) if wakes else {}
    return summarise({"date": time.strftime("%Y-%m-%d %H:%M"), "case": case, "period_s": period,
                      "pipeline": pipeline, "reference": {"settled_ec_rms_um": ref_rms, "settled_ec_max_um": ref_max},
                      "runs": rows, "cyclictest": cyc, "wake": ours})


def _codes(row: dict) -> list[str]:
    """A row's reasons' codes; a row of a run recorded before the codes has none (its messages are
    not read): it counts as invalid, and not by stalls alone."""
    return row.get("invalid_codes") or []


def summarise(r: dict) -> dict:
    rows = r["runs"]
    n = len(rows)
    cyc_p99 = r["cyclictest"].get("p99_us")
    ours_p99 = r["wake"].get("p99_us")
    r["summary"] = {
        "runs_within_rms_ratio": sum(1 for x in rows if x["rms_ratio"] <= TARGETS["rms_ratio"]),
        "runs_within_max_ratio": sum(1 for x in rows if x["max_ratio"] <= TARGETS["max_ratio"]),
        "invalid_runs": sum(1 for x in rows if not x["valid"]),
        "valid_runs_within_both": sum(1 for x in rows if x["valid"] and x["rms_ratio"] <= TARGETS["rms_ratio"]
                                      and x["max_ratio"] <= TARGETS["max_ratio"]),
        "invalid_by_stalls_only": sum(1 for x in rows if not x["valid"] and stalls_only(_codes(x))),
        "machine_windows": sum(1 for x in rows if "stalls" in x.get("machine", {})),
        "machine_windows_with_stall": sum(1 for x in rows if x.get("machine", {}).get("stalls", 0) > 0),
        "median_overrun_fraction": float(np.median([x["overrun_fraction"] for x in rows])) if rows else None,
        "runs_stopped": sum(1 for x in rows if x.get("stopped")),
        "valid_or_stalls": sum(1 for x in rows if x["valid"] or stalls_only(_codes(x))),
        "valid_runs_within_max": sum(1 for x in rows if x["valid"] and x["max_ratio"] <= TARGETS["max_ratio"]),
        "runs_sync_to_rpdo": sum(1 for x in rows if (x.get("sync_to_rpdo_p50_us") or 1e9) <= TARGETS["sync_to_rpdo_p50_us"]
                                 and (x.get("sync_to_rpdo_p99_us") or 1e9) <= TARGETS["sync_to_rpdo_p99_us"]),
        "runs_plant_tpdo": sum(1 for x in rows if (x.get("plant_sync_to_tpdo_p50_us") or 1e9)
                               <= TARGETS["plant_sync_to_tpdo_p50_us"]),
        "max_cpu_share": max((v for x in rows for v in (x.get("cpu_share") or {}).values() if v is not None),
                             default=None),
        "wake_p99_us": ours_p99, "cyclictest_p99_us": cyc_p99,
        "wake_p99_ratio": ours_p99 / cyc_p99 if ours_p99 is not None and cyc_p99 else None,
        "runs": n, "targets": TARGETS,
    }
    s = r["summary"]
    valid = n - s["invalid_runs"]
    s["holds"] = {
        "rms": s["runs_within_rms_ratio"] >= TARGETS["rms_share"] * n,
        "max": s["valid_runs_within_max"] == valid,
        "no_stop": s["runs_stopped"] == 0,
        "valid": s["valid_or_stalls"] >= TARGETS["valid_share"] * n,
        "sync_to_rpdo": s["runs_sync_to_rpdo"] == n,
        "plant_tpdo": s["runs_plant_tpdo"] == n,
        "cpu": s["max_cpu_share"] is not None and s["max_cpu_share"] <= TARGETS["cpu_share"],
        "overruns": s["median_overrun_fraction"] is not None and s["median_overrun_fraction"] <= TARGETS["overrun_fraction"],
        "wake_p99": s["wake_p99_ratio"] is not None and s["wake_p99_ratio"] <= TARGETS["wake_p99_ratio"],
    }
    return r


def _f(v, fmt="{:.2f}") -> str:
    return "–" if v is None or (isinstance(v, float) and np.isnan(v)) else fmt.format(v)


def _machine_cell(m: dict) -> str:
    if "stalls" not in m:
        return m.get("error", "–")
    return f"{m['stalls']}, {m['max_us'] / 1e3:.2f}"


def _fraction(n: int | None, cycles: int) -> float | None:
    return n / cycles if n is not None else None


def _at_wake(x: dict) -> str:
    share = x.get("plant_at_wake_fraction")
    return f" ({100 * share:.0f} %)" if share is not None else ""


def _cpu_cell(x: dict) -> str:
    cpu = x.get("cpu_share") or {}
    return "/".join(_f(100 * v, "{:.0f} %") if v is not None else "–" for v in (cpu.get("controller"), cpu.get("plant")))


def _machine_words(r: dict) -> str:
    s, ms = r["summary"], [x["machine"] for x in r["runs"] if "stalls" in x.get("machine", {})]
    if not ms:
        return ""
    m = ms[0]
    return (f"; cyclictest alone on CPUs {' and '.join(map(str, m['cpus']))}, {m['seconds']:g} s after each run, "
            f"had a gap of {m['stall_ms']:g} ms or more in {s['machine_windows_with_stall']} of {s['machine_windows']} windows")


def format_fidelity(r: dict) -> str:
    ref = r["reference"]
    mode = "pipelined (two periods of delay)" if r["pipeline"] else "in-period (one period of delay)"
    c = {**CASE, **r["case"]}
    lines = [f"{c['controller'].upper()}, {c['contour']}, set {c['set']}, {c.get('profile', 'fd')} profile, "
             f"drives {c.get('drives', 'bench')}, {c['duration']:g} s at {r['period_s'] * 1e3:g} ms, {mode}; "
             f"lockstep reference of the same delay model: settled εc,rms {ref['settled_ec_rms_um']:.2f} µm, "
             f"εcM {ref['settled_ec_max_um']:.2f} µm. Communication-loss stop after "
             f"{fidelity_stale_cycles(r['period_s'])} cycles without a fresh TPDO ({FIDELITY_STALE_S * 1e3:g} ms: "
             "a stall of the VM is judged by the verdict, not stopped).", "",
             "| run | bus | verdict | settled εc,rms [µm] | ÷ lockstep | settled εcM [µm] | ÷ lockstep | overruns "
             "| skipped | held | late RPDO | longest stall [ms] | wake p99 [µs] | SYNC→RPDO p50/p99 [µs] "
             "| plant SYNC→TPDO p50 [µs] (SYNCs it woke to) | CPU controller/plant | machine alone after: gaps ≥ "
             f"{stall_budget_s(r['period_s']) * 1e3:g} ms, max [ms] |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for x in r["runs"]:
        verdict = "valid" if x["valid"] else "INVALID: " + "; ".join(x["invalid_reasons"])
        lines.append(f"| {x['run']} | {x['bus']} | {verdict} | {_f(x['settled_ec_rms_um'])} | {_f(x['rms_ratio'])} "
                     f"| {_f(x['settled_ec_max_um'])} | {_f(x['max_ratio'])} | {x['overruns']} | {x['skipped_ticks']} "
                     f"| {x['held']} | {x['late_rpdo']} | {_f(x['longest_stall_ms'])} | {_f(x['wake_p99_us'], '{:.1f}')} "
                     f"| {_f(x.get('sync_to_rpdo_p50_us'), '{:.1f}')}/{_f(x.get('sync_to_rpdo_p99_us'), '{:.1f}')} "
                     f"| {_f(x.get('plant_sync_to_tpdo_p50_us'), '{:.1f}')}{_at_wake(x)} | {_cpu_cell(x)} "
                     f"| {_machine_cell(x.get('machine', {}))} |")
    s = r["summary"]
    t = s["targets"]
    ok = {True: "holds", False: "NOT met"}
    cyc = r["cyclictest"]
    lines += ["", "| what must hold | here | |", "|---|---|---|",
              f"| settled εc,rms ≤ {t['rms_ratio']}× lockstep in ≥ {t['rms_share']:.0%} of runs | "
              f"{s['runs_within_rms_ratio']} of {s['runs']} | {ok[s['holds']['rms']]} |",
              f"| the valid runs' settled εcM ≤ {t['max_ratio']}× lockstep | {s['valid_runs_within_max']} of "
              f"{s['runs'] - s['invalid_runs']} | {ok[s['holds']['max']]} |",
              f"| no run ends in a stop | {s['runs_stopped']} stopped | {ok[s['holds']['no_stop']]} |",
              f"| ≥ {t['valid_share']:.0%} of runs valid, or invalid by stalls alone | {s['valid_or_stalls']} of {s['runs']} "
              f"({s['invalid_runs']} invalid, {s['invalid_by_stalls_only']} by stalls of 2 ms or more alone)"
              f"{_machine_words(r)} | {ok[s['holds']['valid']]} |",
              f"| SYNC→RPDO ≤ {t['sync_to_rpdo_p50_us']:g} µs p50 and ≤ {t['sync_to_rpdo_p99_us']:g} µs p99 in every run | "
              f"{s['runs_sync_to_rpdo']} of {s['runs']} | {ok[s['holds']['sync_to_rpdo']]} |",
              f"| plant SYNC→TPDO ≤ {t['plant_sync_to_tpdo_p50_us']:g} µs p50 in every run | {s['runs_plant_tpdo']} of "
              f"{s['runs']} | {ok[s['holds']['plant_tpdo']]} |",
              f"| each loop ≤ {t['cpu_share']:.0%} of its core | the most: {_f(100 * (s['max_cpu_share'] or 0), '{:.1f}')} % "
              f"| {ok[s['holds']['cpu']]} |",
              f"| overruns ≤ {100 * t['overrun_fraction']:.1f} % (median) | {_f(100 * (s['median_overrun_fraction'] or 0), '{:.3f}')} % "
              f"| {ok[s['holds']['overruns']]} |",
              f"| wake p99 ≤ {t['wake_p99_ratio']}× cyclictest's | ours {_f(s['wake_p99_us'], '{:.1f}')} µs, cyclictest "
              f"{_f(s['cyclictest_p99_us'], '{:.1f}')} µs{' (' + cyc['error'] + ')' if 'error' in cyc else ''}, "
              f"ratio {_f(s['wake_p99_ratio'])} | {ok[s['holds']['wake_p99']]} |"]
    return "\n".join(lines)

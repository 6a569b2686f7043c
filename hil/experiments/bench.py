"""`hil bench`: figures, not pass/fail.

`--lockstep`: lockstep cycles per second over each available transport, beside a raw python-can
ping-pong on the same transport in the same invocation (the transport's own limit).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from hil import children
from hil.can import netns
from hil.config import CONTROLLERS, PAPER_PERIOD_S, BusConfig, RunConfig
from hil.errors import BusError, ConfigError, RunError
from hil.net import free_port

# The benchmarks' libraries (python-can, the roles, the runner, telemetry) are imported in the
# functions that use them: the CLI's parser imports this module for its arguments.

PING_ID, PONG_ID = 0x100, 0x101


# -- raw ping-pong ---------------------------------------------------------------------------
def echo(bus_cfg: BusConfig, n: int, timeout: float = 30.0, spin_s: float = 0.0) -> None:
    import can

    from hil.can.bus import open_bus, recv_spin

    bus = open_bus(bus_cfg, can_filters=[{"can_id": PING_ID, "can_mask": 0x7FF, "extended": False}])
    try:
        reply = can.Message(arbitration_id=PONG_ID, data=b"\0" * 8, is_extended_id=False)
        end = time.monotonic() + timeout
        done = 0
        while done < n and time.monotonic() < end:
            msg = recv_spin(bus, 1.0, spin_s)
            if msg is not None and msg.arbitration_id == PING_ID:
                reply.data = msg.data
                bus.send(reply)
                done += 1
    finally:
        bus.shutdown()


def ping(bus_cfg: BusConfig, n: int, warmup: int = 200, spin_s: float = 0.0) -> dict:
    import can

    from hil.can.bus import open_bus, recv_spin

    bus = open_bus(bus_cfg, can_filters=[{"can_id": PONG_ID, "can_mask": 0x7FF, "extended": False}])
    try:
        msg = can.Message(arbitration_id=PING_ID, data=b"\0" * 8, is_extended_id=False)
        rtt = np.zeros(n)
        for i in range(n + warmup):
            t0 = time.perf_counter()
            msg.data = i.to_bytes(8, "little")
            bus.send(msg)
            while True:
                r = recv_spin(bus, 2.0, spin_s)
                if r is None:
                    raise BusError(f"ping-pong: no answer to ping {i} within 2 s")
                if r.arbitration_id == PONG_ID and bytes(r.data) == bytes(msg.data):
                    break
            if i >= warmup:
                rtt[i - warmup] = time.perf_counter() - t0
        return {"round_trips_per_s": float(n / rtt.sum()), "rtt_median_us": float(np.median(rtt) * 1e6),
                "rtt_p99_us": float(np.percentile(rtt, 99) * 1e6)}
    finally:
        bus.shutdown()


def _sub(argv: list[str], ns: str | None) -> subprocess.Popen:
    return children.start(children.python_module("hil.experiments.bench", *argv, prefix=netns.prefix(ns)),
                          stderr=subprocess.PIPE)


def pingpong_processes(bus_cfg: BusConfig, n: int, ns: str | None, spin_s: float = 0.0) -> dict:
    spec = json.dumps(bus_cfg.to_dict())
    echo_p = _sub(["_echo", spec, str(n + 200), str(spin_s)], ns)
    try:
        time.sleep(0.5)
        ping_p = _sub(["_ping", spec, str(n), str(spin_s)], ns)
        out, err = ping_p.communicate(timeout=120)
        if ping_p.returncode:
            raise BusError(f"ping-pong over {bus_cfg.spec} failed: {err.strip()}")
        return json.loads(out)
    finally:
        children.stop([echo_p])


def pingpong_threads(bus_cfg: BusConfig, n: int) -> dict:
    t = threading.Thread(target=echo, args=(bus_cfg, n + 200), daemon=True)
    t.start()
    time.sleep(0.1)
    try:
        return ping(bus_cfg, n)
    finally:
        t.join(5)


# -- lockstep ---------------------------------------------------------------------------------
def _rate(controller_rows: np.ndarray) -> float:
    t = controller_rows["sync_ns"]
    return float((t.size - 1) / ((t[-1] - t[0]) / 1e9))


def lockstep_virtual(cycles: int) -> dict:
    from controller_rt.controller import ControllerRole
    from hil.can.bus import open_bus
    from plant_fmu.plant import Plant

    cfg = RunConfig(duration=cycles * PAPER_PERIOD_S, bus=BusConfig(channel="bench").to_dict()).validate()
    plant = Plant(cfg, bus=open_bus(BusConfig(**cfg.bus)))
    plant.open()
    th = threading.Thread(target=plant.serve, kwargs=dict(timeout=600), daemon=True)
    th.start()
    role = ControllerRole(cfg, bus=open_bus(BusConfig(**cfg.bus)), close_bus=True)
    try:
        role.run()
    finally:
        plant.stop_requested = True
        th.join(5)
        plant.close()
    return {"cycles_per_s": _rate(role.cyclic.record())}


def lockstep_processes(bus_cfg: BusConfig, cycles: int, out: Path, poll_us: int = 0, telemetry: bool = False) -> dict:
    """A lockstep `hil run` of `cycles` over `bus_cfg`: its cycles/s. Without `telemetry`, what the
    cycle costs on the bus; with it, beside the logger and the roles' publishers, which share the
    same CPUs."""
    from hil.experiments import run as hilrun
    from hil.record import load_record

    cfg = RunConfig(duration=cycles * PAPER_PERIOD_S, allow_overload=True, poll_us=poll_us,
                    telemetry_hub=f"tcp/127.0.0.1:{free_port()}" if telemetry else None)
    cfg, busload = hilrun.prepare(cfg, BusConfig(), bus_cfg)
    hilrun.run(cfg, out, busload)
    return {"cycles_per_s": _rate(load_record(out / "controller.rec"))}


def bench_lockstep(out: Path, cycles: int = 5000, pings: int = 3000, console=None) -> dict:
    from hil.can.bus import can_interfaces

    say = console.print if console else print
    results = {}
    transports = [("virtual", BusConfig(interface="virtual", channel="bench-pp"), None),
                  ("hostbus", BusConfig(interface="hostbus", channel=f"bench-pp-{os.getpid()}"), None)]
    if netns.can_create():
        transports.append(("udp_multicast", BusConfig.parse("udp_multicast"), "ns"))
    for name in can_interfaces():
        transports.append((f"socketcan:{name}", BusConfig.parse(f"socketcan:{name}"), None))
    for label, bus_cfg, kind in transports:
        say(f"lockstep bench: {label} ...")
        logged = None  # the process transports' lockstep beside the logger
        if bus_cfg.interface == "virtual":
            pp = pingpong_threads(bus_cfg, pings)
            ls = lockstep_virtual(cycles)
        else:
            ns = netns.create() if kind == "ns" else None
            try:
                pp = pingpong_processes(bus_cfg, pings, ns)
                # the bench's own receivers poll for 300 µs before they block: so does this one
                pp_poll = pingpong_processes(bus_cfg, pings, ns, spin_s=300e-6)
            finally:
                if ns:
                    netns.remove(ns)
            ls = lockstep_processes(bus_cfg, cycles, out / f"lockstep-{bus_cfg.interface}")
            logged = lockstep_processes(bus_cfg, cycles, out / f"lockstep-{bus_cfg.interface}-logged", telemetry=True)
            ls_poll = lockstep_processes(bus_cfg, cycles, out / f"lockstep-{bus_cfg.interface}-poll", poll_us=300)
            results[label + " (polling 300 µs)"] = {"pingpong": pp_poll, "lockstep": ls_poll,
                                                    "ratio": ls_poll["cycles_per_s"] / pp_poll["round_trips_per_s"]}
        results[label] = {"pingpong": pp, "lockstep": ls, "ratio": ls["cycles_per_s"] / pp["round_trips_per_s"]}
        if logged is not None:
            results[label]["logged"] = logged
    return results


def bench_reference(console=None) -> dict:
    """The in-process reference (DCARC, circle, set 3, the paper's 6.5 s): cycles/s and the
    real-time factor, the best of three runs after a first that builds and loads everything."""
    from hil.experiments.reference import run_reference

    say = console.print if console else print
    cfg = RunConfig(controller="dcarc", contour="circle", set=3)
    say("reference bench: DCARC circle set 3, 6.5 s ...")
    run_reference(cfg)
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        rows = run_reference(cfg)
        best = min(best, time.perf_counter() - t0)
    return {"cycles": int(rows.size), "seconds": best, "cycles_per_s": rows.size / best,
            "real_time_factor": cfg.duration / best}


ROBUSTNESS = Path(__file__).resolve().parents[2] / "campaigns" / "robustness.toml"


def bench_campaign(out: Path, plants: int = 20, console=None) -> dict:
    """`hil paper` (18 cases, 2 workers) per case, and the robustness study's first `plants`
    plants (6 cases each) on 1 worker and on 2, without figures: each wall time as a user sees
    it, the local cluster's start included."""
    import tomllib

    from hil.experiments.campaigns.engine import run_campaign
    from hil.experiments.campaigns.schema import parse_campaign
    from hil.experiments.paper import run_paper

    say = console.print if console else print
    say("campaign bench: hil paper on 2 workers ...")
    t0 = time.perf_counter()
    run_paper(RunConfig(), out / "paper", jobs=2, console=console)
    paper_s = time.perf_counter() - t0
    data = tomllib.loads(ROBUSTNESS.read_text())
    data["draws"]["plants"] = plants
    campaign = parse_campaign(data, str(ROBUSTNESS), base=ROBUSTNESS.parent)
    runs = {}
    for workers in (1, 2):
        say(f"campaign bench: {plants} plants of the robustness study on {workers} worker(s) ...")
        t0 = time.perf_counter()
        result = run_campaign(campaign, out / f"robustness-{workers}", workers=workers, fresh=True, console=console,
                              plots=False, command="hil bench --campaign")
        wall = time.perf_counter() - t0
        if result.failed:
            raise RunError(f"campaign bench: {len(result.failed)} case(s) failed, e.g. {result.failed[0]}")
        runs[workers] = {"cases": len(result.cases), "seconds": wall, "cases_per_s": len(result.cases) / wall}
    return {"paper": {"cases": 18, "seconds": paper_s, "per_case_s": paper_s / 18}, "robustness": runs,
            "speedup_2_over_1": runs[2]["cases_per_s"] / runs[1]["cases_per_s"]}


def format_campaign(r: dict) -> str:
    p, runs = r["paper"], r["robustness"]
    lines = ["| campaign | cases | workers | wall [s] | cases/s | s per case |", "|---|---|---|---|---|---|",
             f"| `hil paper` | {p['cases']} | 2 | {p['seconds']:.1f} | {p['cases'] / p['seconds']:.2f} "
             f"| {p['per_case_s']:.2f} |"]
    for workers, run in sorted(runs.items()):
        lines.append(f"| robustness study, first {run['cases'] // 6} plants | {run['cases']} | {workers} "
                     f"| {run['seconds']:.1f} | {run['cases_per_s']:.2f} | {run['seconds'] / run['cases']:.2f} |")
    lines += ["", f"2 workers ÷ 1: {r['speedup_2_over_1']:.2f}× the cases/s."]
    return "\n".join(lines)


def format_reference(r: dict) -> str:
    return ("| case | cycles | wall [s] | cycles/s | × real time |\n|---|---|---|---|---|\n"
            f"| DCARC circle set 3, 6.5 s | {r['cycles']} | {r['seconds']:.3f} | {r['cycles_per_s']:.0f} "
            f"| {r['real_time_factor']:.1f} |")


def format_lockstep(results: dict) -> str:
    lines = ["| transport | ping-pong round trips/s | RTT median µs | lockstep cycles/s | lockstep ÷ ping-pong "
             "| with the logger: cycles/s | ÷ ping-pong |",
             "|---|---|---|---|---|---|---|"]
    for label, r in sorted(results.items()):
        pp = r["pingpong"]
        logged = r.get("logged")
        with_logger = (f"{logged['cycles_per_s']:.0f} | {logged['cycles_per_s'] / pp['round_trips_per_s']:.2f}"
                       if logged else "— | —")
        lines.append(f"| {label} | {pp['round_trips_per_s']:.0f} | {pp['rtt_median_us']:.0f} "
                     f"| {r['lockstep']['cycles_per_s']:.0f} | {r['ratio']:.2f} | {with_logger} |")
    return "\n".join(lines)


# -- the real-time loop ---------------------------------------------------------------------
def _realtime(out: Path, cycles: int, telemetry: bool, pipeline: bool = True,
              port: int | None = None) -> tuple[dict, np.ndarray]:
    """`port`: the telemetry hub's; None asks the kernel for a free one."""
    from hil.experiments import run as hilrun
    from hil.experiments.fidelity import fidelity_stale_cycles
    from hil.record import load_record

    # a VM's stall is what the figures judge, not a reason to stop (as hil bench --fidelity)
    cfg = RunConfig(duration=cycles * PAPER_PERIOD_S, mode="realtime", rt_priority=80, controller_cpu=1, plant_cpu=0,
                    pipeline=pipeline, envelope={"stale_cycles": fidelity_stale_cycles(PAPER_PERIOD_S)},
                    telemetry_hub=f"tcp/127.0.0.1:{port or free_port()}" if telemetry else None)
    cfg, busload = hilrun.prepare(cfg, BusConfig(), None)  # the bus hil run chooses: its cyclic paths in C
    idx = hilrun.run(cfg, out, busload)
    return idx, load_record(out / "controller.rec")


def _pct(a) -> dict:
    a = np.asarray(a, float)
    return {"p50_us": float(np.median(a)), "p99_us": float(np.percentile(a, 99))}


def cpu_budget(n: int = 20000) -> dict:
    """Per-cycle costs measured one by one in this process [µs]: control law, FMU step, telemetry push."""
    from controller_rt.core import ControllerCore
    from hil.record import ControllerRow
    from hil.telemetry.publisher import Publisher
    from hil.telemetry.session import loopback_session
    from plant_fmu.build import resolve_fmu
    from plant_fmu.fmu import GantryFMU

    out = {}
    core = ControllerCore("dcarc", "circle", PAPER_PERIOD_S)
    t = np.zeros(n)
    for k in range(n):
        t0 = time.perf_counter_ns()
        core.step(k, k, -k)
        t[k] = time.perf_counter_ns() - t0
    out["control_law"] = _pct(t / 1e3)
    with GantryFMU(resolve_fmu(RunConfig())) as fmu:
        for k in range(n):
            t0 = time.perf_counter_ns()
            fmu.set_inputs(0.1, 0.1, 0.0, 0.0)
            fmu.do_step(PAPER_PERIOD_S)
            fmu.read()
            t[k] = time.perf_counter_ns() - t0
    out["fmu_step"] = _pct(t / 1e3)

    ep = f"tcp/127.0.0.1:{free_port()}"
    with loopback_session("router", [ep]), loopback_session("client", [ep]) as client:
        pub = Publisher(client, "bench", "controller")
        row = ControllerRow(**{name: 0 for name in ControllerRow._fields})._replace(theta_hat=(0.0,) * 8)
        for k in range(n):
            t0 = time.perf_counter_ns()
            pub.push(row)
            t[k] = time.perf_counter_ns() - t0
            if k % 50 == 0:
                time.sleep(PAPER_PERIOD_S)  # paced like a 5 kHz loop, in 50-sample batches
        pub.close()
    out["telemetry_push"] = _pct(t / 1e3)
    return out


def bench_timing(out: Path, cycles: int = 10000, console=None) -> dict:
    from hil.rt.timing import CyclictestMissing, ratios, run_cyclictest, wake_percentiles

    say = console.print if console else print
    res: dict = {}
    say("timing bench: realtime run, pipelined, with telemetry ...")
    idx, c = _realtime(out / "realtime", cycles, telemetry=True)
    say("timing bench: realtime run, pipelined, without telemetry ...")
    _idx0, c0 = _realtime(out / "realtime-no-telemetry", cycles, telemetry=False)
    say("timing bench: realtime run, waiting for the TPDO in the cycle, with telemetry ...")
    idx1, c1 = _realtime(out / "realtime-unpipelined", cycles, telemetry=True, pipeline=False)
    ours = wake_percentiles(c["wake_ns"])
    res["ours"] = {"wake": ours, "timing": idx["timing"]}
    res["unpipelined"] = {"wake": wake_percentiles(c1["wake_ns"]), "timing": idx1["timing"]}
    try:
        say("timing bench: cyclictest ...")
        cyc = run_cyclictest(period_us=200, loops=cycles, priority=80)
        res["cyclictest"] = cyc
        res["wake_ratio"] = ratios(ours, cyc)
    except (CyclictestMissing, RuntimeError) as exc:
        res["cyclictest"] = {"error": str(exc)}
    res["telemetry_cost"] = {
        "sync_to_rpdo_with": _pct(c["sync_to_rpdo_ns"] / 1e3),
        "sync_to_rpdo_without": _pct(c0["sync_to_rpdo_ns"] / 1e3),
        "overruns_with": int(c["overrun"].sum()), "overruns_without": int(c0["overrun"].sum())}
    say("timing bench: per-cycle CPU budget ...")
    budget = cpu_budget()
    budget["can_send_receive"] = _pct((c["sync_to_rpdo_ns"] - c["compute_ns"]) / 1e3)
    budget["law_and_rpdo_send"] = _pct(c["compute_ns"] / 1e3)
    used = sum(budget[k]["p50_us"] for k in ("law_and_rpdo_send", "can_send_receive", "telemetry_push"))
    budget["idle_controller"] = {"p50_us": 200.0 - used}
    res["cpu_budget_us"] = budget
    _histogram(out / "wake_histogram.png", c["wake_ns"] / 1e3, res.get("cyclictest"))
    return res


def _histogram(path: Path, ours_us: np.ndarray, cyc: dict | None) -> None:
    from hil.plots import pyplot

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4))
    bins = np.logspace(-2, 4, 120)
    ax.hist(np.maximum(ours_us, 0.011), bins=bins, histtype="step", label="hil controller loop (wake lateness)")
    if cyc and "histogram" in cyc:
        h = np.asarray(cyc["histogram"], float)
        us = np.arange(h.size) + 0.5
        ax.hist(us, bins=bins, weights=h, histtype="step", label="cyclictest -m -p 80 -i 200")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("wake lateness [µs]")
    ax.set_ylabel("cycles")
    ax.legend(fontsize=8)
    ax.set_title("Wake lateness at 0.2 ms, same machine, same invocation")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# the realtime figures (hil.rt.verdict) that split a cycle, in the order the cycle runs
CYCLE_PARTS = (("plant_sync_read", "SYNC waited in the plant's socket (its wake-up; from the SYNC's receive stamp)"),
               ("plant_sync_to_tpdo", "SYNC received to TPDO sent by the plant (wake-up, FMU step, send)"),
               ("tpdo_in", "SYNC out to the last TPDO received by the controller"),
               ("tpdo_read", "SYNC out to the TPDOs read by the controller"),
               ("sync_to_rpdo", "SYNC out to the last RPDO sent"))


def format_timing(r: dict) -> str:
    w = r["ours"]["wake"]
    lines = ["| wake lateness [µs] | p50 | p99 | p99.9 | max |", "|---|---|---|---|---|",
             f"| hil controller loop | {w['p50_us']:.1f} | {w['p99_us']:.1f} | {w['p999_us']:.1f} | {w['max_us']:.1f} |"]
    cyc = r.get("cyclictest", {})
    if "p50_us" in cyc:
        lines.append(f"| cyclictest | {cyc['p50_us']:.1f} | {cyc['p99_us']:.1f} | {cyc['p999_us']:.1f} | {cyc['max_us']:.1f} |")
        ra = r["wake_ratio"]
        fmt = lambda v: "–" if v is None else f"{v:.2f}"
        lines.append(f"| ratio ours / cyclictest | {fmt(ra.get('p50_us'))} | {fmt(ra.get('p99_us'))} | "
                     f"{fmt(ra.get('p999_us'))} | {fmt(ra.get('max_us'))} |")
    else:
        lines.append(f"| cyclictest | {cyc.get('error', 'not run')} | | | |")
    u = r["unpipelined"]["wake"]
    lines.insert(3, f"| hil loop, not pipelined | {u['p50_us']:.1f} | {u['p99_us']:.1f} | {u['p999_us']:.1f} | "
                    f"{u['max_us']:.1f} |")
    lines += ["", "| SYNC period, 0.2 ms, plant + logger | mean µs | \\|jitter\\| p50 | p99 | p99.9 | max | overruns "
              "| plant deadline misses |", "|---|---|---|---|---|---|---|---|"]
    for label, t in (("pipelined", r["ours"]["timing"]), ("not pipelined", r["unpipelined"]["timing"])):
        lines.append(f"| {label} | {t['period_mean_us']:.3f} | {t['jitter_p50_us']:.1f} | "
                     f"{t['jitter_p99_us']:.1f} | {t['jitter_p999_us']:.1f} | {t['jitter_max_us']:.1f} | "
                     f"{t['overruns']} | {t['deadline_misses']} |")
    tc = r["telemetry_cost"]
    lines += ["", "| SYNC to RPDO [µs] | p50 | p99 | overruns |", "|---|---|---|---|",
              f"| with telemetry | {tc['sync_to_rpdo_with']['p50_us']:.1f} | {tc['sync_to_rpdo_with']['p99_us']:.1f} | {tc['overruns_with']} |",
              f"| without telemetry | {tc['sync_to_rpdo_without']['p50_us']:.1f} | {tc['sync_to_rpdo_without']['p99_us']:.1f} | {tc['overruns_without']} |"]
    t = r["unpipelined"]["timing"]
    lines += ["", "| where a cycle's time goes, from SYNC out (not pipelined) [µs] | p50 | p99 |", "|---|---|---|"]
    for key, label in CYCLE_PARTS:
        if f"{key}_p50_us" in t:
            lines.append(f"| {label} | {t[f'{key}_p50_us']:.1f} | {t[f'{key}_p99_us']:.1f} |")
    b = r["cpu_budget_us"]
    lines += ["", "| per-cycle budget [µs] | p50 | p99 |", "|---|---|---|"]
    for k in ("control_law", "law_and_rpdo_send", "can_send_receive", "telemetry_push", "fmu_step", "idle_controller"):
        v = b[k]
        lines.append(f"| {k.replace('_', ' ')} | {v['p50_us']:.1f} | {v.get('p99_us', float('nan')):.1f} |")
    return "\n".join(lines)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--lockstep", action="store_true", help="lockstep cycles/s per transport vs raw ping-pong")
    p.add_argument("--reference", action="store_true", help="the in-process reference's cycles/s and real-time factor")
    p.add_argument("--timing", action="store_true",
                   help="the 0.2 ms loop beside cyclictest, telemetry's cost, the per-cycle CPU budget (root)")
    p.add_argument("--fidelity", action="store_true",
                   help="N realtime runs beside the lockstep reference of the same delay model, with verdicts (root)")
    p.add_argument("--runs", type=int, default=10, help="--fidelity: realtime runs (default 10)")
    p.add_argument("--bus", default=None, help="--fidelity: the bus (default: what hil run would choose)")
    p.add_argument("--pipeline", action="store_true", help="--fidelity: the pipelined loop (two periods of delay)")
    p.add_argument("--controller", choices=CONTROLLERS, default="dcarc", help="--fidelity: the law (default dcarc)")
    p.add_argument("--profile", choices=("fd", "classical"), default="fd", help="--fidelity: the CAN profile")
    p.add_argument("--drives", default="bench", metavar="NAME|FILE",
                   help="--fidelity: the drive description (drive-1ms for 1 ms classical)")
    p.add_argument("--rescale-gains", action="store_true",
                   help="--fidelity: the paper's gains scaled to the period (bandwidth x 0.2 ms / period)")
    p.add_argument("--campaign", action="store_true",
                   help="hil paper's time per case, and robustness-study cases/s on 1 and 2 workers")
    p.add_argument("--soak", action="store_true",
                   help="a long realtime run, each process's RSS, CPU, lost samples and timing sampled (root)")
    p.add_argument("--minutes", type=float, default=30.0, help="--soak: how long (default 30)")
    p.add_argument("--period", type=float, default=2e-4,
                   help="--soak, --fidelity: the control period [s] (default 0.0002)")
    p.add_argument("--cycles", type=int, default=20000)
    p.add_argument("--out", default="results/bench")
    p.add_argument("--to-docs", action="store_true",
                   help="also write the tables, with the machine, the commit and the command, to "
                        "docs/benchmarks/DATE-SUBJECT.md of the source tree (a new file; never overwritten)")


def run(args) -> int:
    from rich.console import Console

    from hil.experiments.fidelity import fidelity, format_fidelity
    from hil.experiments.soak import format_soak, soak

    console = Console(stderr=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    report: dict = {"machine": _machine(), "date": time.strftime("%Y-%m-%d")}
    md = [f"# hil bench, {report['date']}, {report['machine']}", ""]
    if args.soak:
        if not args.minutes > 0:
            raise ConfigError(f"--minutes: {args.minutes} must be positive")
        report["soak"] = soak(out / "soak", minutes=args.minutes, console=console, period=args.period)
        md += ["## Soak: memory over a long run", "", format_soak(report["soak"]), "",
               "![RSS against time](soak/soak_rss.png)", ""]
    if not (args.lockstep or args.timing or args.fidelity or args.soak or args.reference or args.campaign):
        args.lockstep = args.timing = args.reference = args.campaign = True
    if args.reference:
        report["reference"] = bench_reference(console=console)
        md += ["## The in-process reference", "", format_reference(report["reference"]), ""]
    if args.campaign:
        report["campaign"] = bench_campaign(out / "campaign", console=console)
        md += ["## Experiment matrices and campaigns", "", format_campaign(report["campaign"]), ""]
    if args.fidelity:
        if args.runs < 1:
            raise ConfigError(f"--runs: {args.runs} must be at least 1")
        bus = BusConfig.parse(args.bus) if args.bus else None
        case = {"controller": args.controller, "profile": args.profile, "drives": args.drives,
                "gain_scale": 2e-4 / args.period if args.rescale_gains else 1.0}
        report["fidelity"] = fidelity(out / "fidelity", runs=args.runs, bus=bus, pipeline=args.pipeline,
                                      period=args.period, console=console, case=case)
        md += ["## Realtime beside lockstep (fidelity)", "", format_fidelity(report["fidelity"]), ""]
    if args.lockstep:
        report["lockstep"] = bench_lockstep(out, cycles=args.cycles, console=console)
        md += ["## Lockstep over each transport", "", format_lockstep(report["lockstep"]), ""]
    if args.timing:
        report["timing"] = bench_timing(out, cycles=max(args.cycles, 10000), console=console)
        md += ["## The 0.2 ms real-time loop", "", format_timing(report["timing"]), "",
               "![wake histogram](wake_histogram.png)", ""]
    (out / "bench.json").write_text(json.dumps(report, indent=2, default=str) + "\n")
    (out / "bench.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    if args.to_docs:
        print(f"wrote {write_benchmark_doc(md, args)}", file=sys.stderr)
    return 0


SUBJECTS = ("reference", "campaign", "lockstep", "timing", "fidelity", "soak")
DOCS_BENCHMARKS = Path(__file__).resolve().parents[2] / "docs" / "benchmarks"


def write_benchmark_doc(md: list[str], args, where: Path = DOCS_BENCHMARKS) -> Path:
    """docs/benchmarks/DATE-SUBJECT[-N].md: the run's tables under its machine, commit and command.
    The files are append-only history: a second run of the day gets the next free name."""
    import shlex

    subject = "-".join(s for s in SUBJECTS if getattr(args, s, False))
    try:
        commit = subprocess.run(["git", "-C", str(where), "describe", "--always", "--dirty"], capture_output=True,
                                text=True, timeout=10).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        commit = "unknown"
    stem = f"{time.strftime('%Y-%m-%d')}-{subject}"
    path, n = where / f"{stem}.md", 1
    while path.exists():
        n += 1
        path = where / f"{stem}-{n}.md"
    command = "hil bench " + " ".join(shlex.quote(a) for a in sys.argv[2:]) if sys.argv[1:2] == ["bench"] else \
        "hil bench"
    head = [md[0], "", f"- machine: {_machine()}", f"- commit: {commit}", f"- command: `{command}`", ""]
    where.mkdir(parents=True, exist_ok=True)
    body = [_keep_figures(line, Path(getattr(args, "out", ".")), where, path.stem) for line in md[2:]]
    path.write_text("\n".join(head + body) + "\n")
    return path


def _keep_figures(line: str, out: Path, where: Path, stem: str) -> str:
    """A figure the tables name (`![..](file)`, relative to the run's --out) goes beside the file,
    as STEM-NAME.png, and the link with it: the run's folder is not part of the repository."""
    import re
    import shutil

    m = re.fullmatch(r"!\[(.*)\]\((.+)\)", line.strip())
    if not m:
        return line
    figure = out / m[2]
    if not figure.is_file():
        return f"({m[1]}: not drawn)"
    kept = f"{stem}-{figure.name}"
    shutil.copyfile(figure, where / kept)
    return f"![{m[1]}]({kept})"


def _machine() -> str:
    model = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{os.cpu_count()} cores, {model or 'unknown CPU'}"


def _main(argv: list[str]) -> int:
    """Internal entry points for the ping-pong processes."""
    cmd, spec, n, spin = argv[0], BusConfig(**json.loads(argv[1])), int(argv[2]), float(argv[3])
    if cmd == "_echo":
        echo(spec, n, spin_s=spin)
    elif cmd == "_ping":
        print(json.dumps(ping(spec, n, spin_s=spin)))
    return 0


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))

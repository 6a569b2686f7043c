"""`hil run`: plant and controller as separate processes on one CAN bus, supervised.

The plant starts first and says when its drives are on the bus; then the controller boots them
and runs the cycles. If either process dies, the other gets SIGTERM at once (it disables the drives
on the way out) and SIGKILL if it is not gone soon after; the run names the process and its last
words and exits non-zero. No process outlives the run, and a namespace made for udp_multicast is
removed, whatever happened.

Telemetry is never in the control path: when the logger (or the hub) dies, the run goes on, and
indexes.json comes from the roles' own records, naming the telemetry lost. With process faults or
a babbling node (hil.faults), a fault injector (hil.experiments.injector) joins the bus.
"""
from __future__ import annotations

import contextlib
import itertools
import json
import os
import queue
import signal
import subprocess
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from controller_rt.laws import law_label
from hil import children
from hil.can import netns
from hil.can.bus import check_socketcan, choose_bus
from hil.can.busload import ScheduleError, check_schedule
from hil.config import BusConfig, RunConfig
from hil.errors import ConfigError, RecordingError, RunError
from hil.faults import Fault, summarize
from hil.indexes import IndexAccumulator
from hil.record import CYCLE_DTYPE, RecordWriter, iter_merged, load_record
from hil.role import EXIT_FAULT_STOP, EXIT_PROTECTIVE_STOP
from hil.rt.verdict import Reason, TimingAccumulator
from hil.telemetry import auth
from hil.telemetry.recording import Scan
from hil.telemetry.report import timing_verdict
from hil.telemetry.session import remove_unix_socket, unix_endpoint
from plant_fmu.build import resolve_fmu
from plant_fmu.fmu import GantryFMU

POLL_S = 0.005
TERM_GRACE_S = 0.05  # SIGTERM, then SIGKILL: the survivors are gone within 100 ms of a death
READY_TIMEOUT_S = 60.0
LOGGER_GRACE_S = 120.0  # to drain, close the recording and write the report (slow under emulation)
# ... plus the report's pass over the recording: about 8 MB/s here; 2 MB/s leaves room for a slow
# machine (a 30-minute run at 0.5 ms records 1.06 GB and took the logger more than 120 s)
REPORT_BYTES_PER_S = 2e6
PLANT_EXIT_S = 2.0
STOPS = {EXIT_PROTECTIVE_STOP: "envelope", EXIT_FAULT_STOP: "fault"}  # the controller stopped the drives


@dataclass
class Role:
    name: str
    proc: subprocess.Popen
    log_path: Path
    events: queue.Queue[dict] = field(default_factory=queue.Queue)
    last: dict = field(default_factory=dict)
    reader: threading.Thread | None = None

    def tail(self, n: int = 8) -> str:
        try:
            lines = self.log_path.read_text(errors="replace").strip().splitlines()
        except OSError:
            return ""
        return "\n".join("    " + line for line in lines[-n:])


def _reader(role: Role) -> None:
    for line in role.proc.stdout:
        try:
            event = json.loads(line)
        except json.JSONDecodeError:
            continue
        role.last[event.get("event")] = event
        role.events.put(event)


def _start(name: str, argv: list[str], out: Path, stdin=subprocess.DEVNULL) -> Role:
    log_path = out / f"{name}.log"
    with open(log_path, "w") as log_file:
        proc = children.start(argv, stdin=stdin, stderr=log_file)
    role = Role(name, proc, log_path)
    role.reader = threading.Thread(target=_reader, args=(role,), daemon=True)
    role.reader.start()
    return role


def _stop(roles: list[Role]) -> None:
    children.stop([r.proc for r in roles], grace=TERM_GRACE_S)
    for r in roles:  # their last status lines (the `done` events) are read
        r.reader.join(timeout=2.0)


def _describe_exit(role: Role, when: str = "") -> str:
    tail = role.tail()
    return children.describe_exit(role.name, role.proc.returncode) + when + (
        f"; its last words:\n{tail}" if tail else "")


def prepare(cfg: RunConfig, physical: BusConfig, bus: BusConfig | None):
    """Check the arguments, the FMU and the schedule first, then choose a transport if none is
    given (probing buses only once everything else is known to be right).

    Returns the configuration to run and the schedule's worst-case budget."""
    cfg.validate()
    ours = not cfg.fmu and not cfg.plant_parameters  # built from this checkout, with our own parameters
    cfg.fmu = resolve_fmu(cfg)
    if not ours:
        GantryFMU(cfg.fmu, parameters=cfg.plant_parameter_values()).close()  # a bad FMU or --param fails here, by name
    split = bus is not None and "," in bus.channel
    if split and (cfg.profile != "classical" or len(bus.channel.split(",")) != 2):
        raise ConfigError(f"bus {bus.spec}: one bus per axis takes two channels and the classical profile "
                          "(one node per axis)")
    try:
        # one bus per axis: each carries SYNC and one axis's PDOs
        budget = check_schedule(cfg.profile, cfg.period, physical.bitrate,
                                physical.data_bitrate if cfg.profile == "fd" else None, n_axes=1 if split else 2)
    except ScheduleError as exc:
        if not cfg.allow_overload:
            raise ConfigError(f"{exc}. For vcan experiments that will never meet a real bus, "
                              "pass --allow-overload.") from None
        budget = exc.budget
    if bus is None:
        bus = choose_bus(fd=physical.fd, bitrate=physical.bitrate, data_bitrate=physical.data_bitrate)
    if bus.interface == "virtual":
        raise ConfigError("bus: virtual works inside one process only; hil run needs socketcan or udp_multicast")
    if bus.interface == "socketcan":
        for channel in bus.channel.split(","):
            check_socketcan(channel)
    cfg.bus = bus.to_dict()
    return cfg, {"total_us": budget.total_us, "load": budget.load, "fits": budget.fits}


_RUNS = itertools.count(1)


def make_run_id(cfg: RunConfig) -> str:
    """Unique on this machine, also for runs side by side in one process (hil faults matrix's
    workers): the run's hostbus channels, telemetry keys and sockets are named after it."""
    return (f"{time.strftime('%Y%m%d-%H%M%S')}-{law_label(cfg.controller)}-{cfg.contour}-{cfg.set}-"
            f"{os.getpid() % 10000}-{next(_RUNS)}")


@dataclass
class _Started:
    """What one run has started and made so far, for its clean-up however far it got."""
    ns: str | None = None  # the network namespace made for udp_multicast
    secrets: Path | None = None  # the private directory of the telemetry credentials
    roles: list[Role] = field(default_factory=list)  # plant, controller, injector, in that order
    plant: Role | None = None
    controller: Role | None = None
    logger: Role | None = None
    hub: Role | None = None
    lost: list[str] = field(default_factory=list)  # telemetry lost during the run (a dead logger or hub)
    noticed: list[dict] = field(default_factory=list)  # what the supervisor itself detected

    def telemetry(self) -> list[Role]:
        """The logger and the hub, those of them started."""
        return [t for t in (self.logger, self.hub) if t]


def run(cfg: RunConfig, out: Path, busload: dict | None = None, progress=None, on_start=None) -> dict:
    """Run one case over the bus; returns indexes. Raises RunError naming a process that died."""
    out = _clear_out(cfg, out)
    cfg.run_id = cfg.run_id or make_run_id(cfg)
    started = _Started()
    failure = None
    config_path = out / "config.json"
    try:
        unix = _own_bus_and_credentials(cfg, started)
        config_path.write_text(json.dumps(cfg.to_dict(), indent=2, sort_keys=True) + "\n")
        prefix = netns.prefix(started.ns)
        if cfg.telemetry_hub:
            _start_telemetry(cfg, out, started, config_path, unix)
        _start_roles(cfg, out, started, config_path, prefix, ready=started.logger)
        if on_start:
            on_start({r.name: r.proc for r in started.roles + ([started.logger] if started.logger else [])})
        failure = _supervise(started.plant, started.controller, progress, started.telemetry(), started.lost,
                             started.noticed)
    except KeyboardInterrupt:
        failure = "interrupted (Ctrl-C)"
    except RunError as exc:
        failure = str(exc)
    finally:
        failure = _clean_up(cfg, out, started, failure)
    stop, outcome = _controller_stop(failure, started.controller)
    indexes = _collect(cfg, out, busload, outcome or "completed",
                       {r.name: r.last.get("done", {}) for r in started.roles}, started.lost, started.noticed)
    if failure or stop:
        raise RunError((failure or stop) + (f" (the {indexes['cycles']} completed cycles and indexes.json are in {out})"
                                            if indexes else ""), outcome=outcome or "failed", indexes=indexes)
    return indexes


def _clear_out(cfg: RunConfig, out: Path) -> Path:
    """The run's output directory, absolute and made, without the files of an earlier run."""
    cfg.out = str(out)
    out = Path(cfg.absolute_paths().out)  # the roles run in another working directory (hil.children)
    out.mkdir(parents=True, exist_ok=True)
    for stale in ("controller.rec", "plant.rec", "cycles.rec", "indexes.json", "recording.mcap"):
        (out / stale).unlink(missing_ok=True)
    return out


def _own_bus_and_credentials(cfg: RunConfig, started: _Started) -> str | None:
    """The run's own bus (a namespace for udp_multicast, channels of its own on hostbus) and, with
    telemetry, the roles' credentials; returns the hub's unix endpoint (None without telemetry)."""
    if cfg.bus["interface"] == "udp_multicast":
        started.ns = cfg.bus["netns"] = netns.create()
    if cfg.bus["interface"] == "hostbus":
        cfg.bus["channel"] = _own_channels(cfg.bus["channel"], cfg.run_id)
    if not cfg.telemetry_hub:
        return None
    # only the roles may publish: they log in with the run's credentials on the hub's unix
    # socket (which also crosses into a namespace); telemetry_hub is the read-only side
    started.secrets = auth.private_dir()
    cfg.telemetry_credentials = str(auth.make_credentials(cfg.run_id, started.secrets))
    unix = auth.hub_endpoint(started.secrets)
    cfg.telemetry_connect = [unix]
    return unix


def _start_telemetry(cfg: RunConfig, out: Path, started: _Started, config_path: Path, unix: str) -> None:
    """The hub (where a fault kills it), ready, and the logger, started (_start_roles waits for it)."""
    where = ["--listen", cfg.telemetry_hub, unix]
    if _kills(cfg, "hub"):  # the hub in a process of its own, so that it can die alone
        started.hub = _start("hub", children.python_module(
            "hil.telemetry.hub", "--run", cfg.run_id, *where, "--credentials", cfg.telemetry_credentials), out)
        _wait_for(started.hub, "ready", READY_TIMEOUT_S)
        where = ["--connect", unix]
    started.logger = _start("logger", children.python_module(
        "hil.telemetry.logger", "--run", cfg.run_id, "--out", str(out), *where,
        "--config", str(config_path)), out)


def _start_roles(cfg: RunConfig, out: Path, started: _Started, config_path: Path, prefix: list[str],
                 ready: Role | None = None) -> None:
    """The plant, the controller and, for process faults or a babbling node, the injector,
    started while `ready` (the logger) gets ready: the plant's FMU and drives take as long as the
    hub, and its telemetry waits for the hub (open_client_when_up); the controller loads its
    modules meanwhile, and builds itself and boots the drives once told (a line on its stdin),
    with the logger subscribed, the plant's drives on the bus and the injector ready."""
    started.plant = _start("plant", children.python_module(
        "plant_fmu", "--config", str(config_path), prefix=prefix), out)
    started.roles.append(started.plant)
    started.controller = _start("controller", children.python_module(
        "controller_rt", "--config", str(config_path), "--start-on-stdin", prefix=prefix), out,
        stdin=subprocess.PIPE)
    started.roles.append(started.controller)
    injector = None
    if _needs_injector(cfg):
        pids = [f"{r.name}={r.proc.pid}" for r in started.roles + started.telemetry()]
        injector = _start("injector", children.python_module(
            "hil.experiments.injector", "--config", str(config_path),
            *[a for p in pids for a in ("--pid", p)], prefix=prefix), out)
        started.roles.append(injector)
    for role in (ready, started.plant, injector):
        if role is not None:
            _wait_for(role, "ready", READY_TIMEOUT_S)
    _tell_to_start(started.controller)


def _tell_to_start(role: Role) -> None:
    """The line a role started with --start-on-stdin waits for; one that died before it is found
    by the supervision that follows."""
    with contextlib.suppress(BrokenPipeError, OSError):
        role.proc.stdin.write("start\n")
        role.proc.stdin.close()


def _clean_up(cfg: RunConfig, out: Path, started: _Started, failure: str | None) -> str | None:
    """Stop every process the run started and remove what it made, whatever happened; returns the
    run's failure, or the logger's where the run had none."""
    _stop(started.roles)
    if started.logger is not None:
        failure = _finish_logger(started.logger, failure, started.lost, out / "recording.mcap") or failure
    if started.hub is not None:
        _stop([started.hub])
        remove_unix_socket(unix_endpoint(cfg.run_id))  # a killed logger leaves it behind
    if started.ns:
        netns.remove(started.ns)
    auth.remove_private_dir(started.secrets)  # the credentials, and the sockets of a killed logger
    return failure


def _controller_stop(failure: str | None, controller: Role | None) -> tuple[str | None, str | None]:
    """(what the controller's stop was, the outcome: "envelope" or "fault") where the run did not
    fail but the controller stopped the drives; (None, None) otherwise."""
    stop = outcome = None
    if not failure and controller is not None and controller.proc.returncode in STOPS:
        outcome = STOPS[controller.proc.returncode]
        done = controller.last.get("done", {})
        stop = f"outcome {outcome}: " + (done.get("reason") or "the controller stopped the drives")
        if done.get("stop_cycle") is not None:
            stop = f"outcome {outcome} at cycle {done['stop_cycle']}: {done.get('reason')}"
    return stop, outcome


def _own_channels(channel: str, run_id: str) -> str:
    """hostbus channels of the run's own ("hil" -> "run-<id>", "x,y" -> "run-<id>-x,run-<id>-y"),
    whatever else runs on this machine."""
    parts = channel.split(",")
    if parts == ["hil"]:
        return f"run-{run_id}"
    return ",".join(f"run-{run_id}-{p}" if len(parts) > 1 else p for p in parts)


def dry_run(cfg: RunConfig, out: Path) -> dict:
    """`hil run --dry-run`: the plant (the simulated drives), then the controller in dry-run mode
    (boot, read and check the drives, say what it would set, enable nothing). Returns its report."""
    cfg.out, cfg.telemetry_hub = str(out), None
    out = Path(cfg.absolute_paths().out)  # the roles run in another working directory (hil.children)
    out.mkdir(parents=True, exist_ok=True)
    cfg.run_id = cfg.run_id or make_run_id(cfg)
    if cfg.bus["interface"] == "hostbus":
        cfg.bus["channel"] = _own_channels(cfg.bus["channel"], cfg.run_id)
    config_path = out / "config.json"
    roles: list[Role] = []
    ns = None
    try:
        if cfg.bus["interface"] == "udp_multicast":
            ns = cfg.bus["netns"] = netns.create()
        config_path.write_text(json.dumps(cfg.to_dict(), indent=2, sort_keys=True) + "\n")
        prefix = netns.prefix(ns)
        plant = _start("plant", children.python_module("plant_fmu", "--config", str(config_path), prefix=prefix), out)
        roles.append(plant)
        _wait_for(plant, "ready", READY_TIMEOUT_S)
        controller = _start("controller", children.python_module(
            "controller_rt", "--config", str(config_path), "--dry-run", prefix=prefix), out)
        roles.append(controller)
        report = _wait_for(controller, "dry_run", cfg.boot_timeout * 2 + READY_TIMEOUT_S)
    finally:
        _stop(roles)
        if ns:
            netns.remove(ns)
    return report


def _kills(cfg: RunConfig, role: str) -> bool:
    return any(f["kind"] == "kill" and f["params"].get("role") == role for f in cfg.faults)


def _needs_injector(cfg: RunConfig) -> bool:
    return any(Fault.from_dict(f).category == "process" or f["kind"] == "babble" for f in cfg.faults)


def _finish_logger(logger: Role, failure: str | None, lost: list[str], recording: Path | None = None) -> str | None:
    """The logger ends by itself once the roles' end events are in; on a failure, or when
    telemetry was lost (it will never see them all), it gets SIGTERM. Either way it closes the
    recording and writes the report, which takes longer the longer the run. Returns a failure of
    its own."""
    if (failure or lost) and logger.proc.poll() is None:
        logger.proc.send_signal(signal.SIGTERM)
    try:
        size = recording.stat().st_size if recording is not None else 0
    except OSError:
        size = 0
    grace = LOGGER_GRACE_S + size / REPORT_BYTES_PER_S
    try:
        logger.proc.wait(timeout=grace)
    except subprocess.TimeoutExpired:
        logger.proc.kill()
        logger.proc.wait(5)
        return f"logger did not finish within {grace:.0f} s of the end of the run"
    if logger.proc.returncode != 0 and not failure and not lost:
        return _describe_exit(logger)
    return None


def _wait_for(role: Role, event: str, timeout: float) -> dict:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            ev = role.events.get(timeout=POLL_S * 4)
            if ev.get("event") == event:
                return ev
        except queue.Empty:
            pass
        if role.proc.poll() is not None:
            raise RunError(_describe_exit(role))
    raise RunError(f"{role.name} did not report {event!r} within {timeout:g} s")


def _wait_exit(role: Role, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while role.proc.poll() is None and time.monotonic() < end:
        time.sleep(POLL_S)
    return role.proc.poll() is not None


def _supervise(plant: Role, controller: Role, progress, telemetry: list[Role] = (),
               lost: list[str] | None = None, noticed: list[dict] | None = None) -> str | None:
    """Watch the roles until the run ends; returns a failure, or None. `telemetry`: the logger
    (and the hub): when one dies the run goes on (telemetry is not in the control path), and
    `lost` and `noticed` say so."""
    noticed = [] if noticed is None else noticed
    lost = [] if lost is None else lost
    gone: set[str] = set()
    while True:
        for t in telemetry:
            if t.name not in gone and t.proc.poll() not in (None, 0):  # 0: the logger finished
                gone.add(t.name)
                lost.append(_describe_exit(t, " during the run") + "; the recording ends there, the indexes come "
                            "from the roles' own records")
                noticed.append({"by": "supervisor", "what": "telemetry_lost", "cycle": None, "t_wall": time.time(),
                                "process": t.name})
        for role in (controller, plant):
            while True:
                try:
                    ev = role.events.get_nowait()
                except queue.Empty:
                    break
                if progress and ev.get("event") == "progress":
                    progress(ev["cycle"])
        c, p = controller.proc.poll(), plant.proc.poll()
        if c in STOPS:  # the envelope or a fault stopped it, and it shut the drives down
            c = 0
        if c is not None and c != 0:
            return _describe_exit(controller)
        if p is not None and p != 0:
            return _describe_exit(plant, "" if c is not None else " before the run ended")
        if p == 0 and c is None:
            # the plant leaves on NMT stop, which the controller sends as it finishes
            end = time.monotonic() + 2.0
            while controller.proc.poll() is None and time.monotonic() < end:
                time.sleep(POLL_S)
            c = controller.proc.poll()
            if c is None:
                return "plant exited while the controller was still running"
            if c != 0 and c not in STOPS:
                return _describe_exit(controller)
        if c == 0:
            if not _wait_exit(plant, PLANT_EXIT_S):  # the plant leaves once NMT stop reached it
                # it missed the NMT stop (a stall, a lost frame): its drives are disabled (the
                # master's quick stop, or its heartbeat consumer), so it may go
                plant.proc.send_signal(signal.SIGTERM)
                if not _wait_exit(plant, PLANT_EXIT_S):
                    return "plant did not leave within 2 s of SIGTERM at the end of the run"
                return None
            if plant.proc.returncode != 0:
                return _describe_exit(plant)
            return None
        time.sleep(POLL_S)


def _collect(cfg: RunConfig, out: Path, busload, outcome: str = "completed", done: dict | None = None,
             lost: list[str] | None = None, noticed: list[dict] | None = None) -> dict | None:
    """cycles.rec from the roles' own records (merged chunk by chunk); indexes.json from the
    logger's recording, or from the roles' records when there is no telemetry or it was lost;
    with the run's bus figures and, where faults were injected or telemetry lost, the `faults`
    section. `done`: each process's last status line."""
    try:
        c, p = load_record(out / "controller.rec"), load_record(out / "plant.rec")
    except RecordingError:
        return None
    writer = RecordWriter(out / "cycles.rec", CYCLE_DTYPE)
    acc, timing = IndexAccumulator(cfg.contour), TimingAccumulator(cfg.period)
    late_rpdo = overruns = 0
    for cc, pp, merged in iter_merged(c, p):
        writer.extend(merged)
        acc.add(merged)
        timing.add(cc, pp)
        late_rpdo += int(pp["rpdo_late"].sum())
        overruns += int(cc["overrun"].sum())
    writer.close()
    logged = out / "indexes.json"
    if cfg.telemetry_hub and logged.exists() and not lost:
        indexes = json.loads(logged.read_text())
    else:  # no recording, or one cut short: the same figures from the roles' own records
        indexes = acc.result(cfg.to_dict())
        indexes["timing"] = timing_verdict(timing.figures(), cfg.mode, outcome, 0)
    if outcome == "completed" and not indexes["timing"].get("valid", True):
        outcome = "invalid"  # a realtime run whose timing does not hold: its figures do not count
    indexes["outcome"] = outcome
    indexes.update({"late_rpdo": late_rpdo, "overruns": overruns, "busload": busload, "bus": cfg.bus})
    c_done, p_done = (done or {}).get("controller", {}), (done or {}).get("plant", {})
    indexes["stop"] = ({"cycle": c_done["stop_cycle"], "reason": c_done.get("reason"), "code": stop_code(c_done).name}
                       if c_done.get("stop_cycle") is not None else None)
    indexes["drives_end"] = p_done.get("drive_states")
    # the master's own view of the end: every drive's TPDO confirmed it left OPERATION ENABLED
    indexes["drives_confirmed_disabled"] = c_done.get("confirmed_disabled")
    # the boot's record: optional objects a drive lacks (with the abort), notes, how TPDOs are matched
    indexes["drives_setup"] = c_done.get("setup")
    indexes["plant_counts"] = p_done.get("counts")  # the drives' simulator's counters (SYNCs missed, overtaken, ...)
    # where each role's cycle ran (C or Python) and, in C, its thread's share of its core
    indexes["loops"] = {"controller": c_done.get("loop"), "plant": p_done.get("loop")}
    if cfg.faults or lost:
        indexes["faults"] = fault_record(cfg, done or {}, outcome, lost or [], noticed or [])
    tmp = out / "indexes.json.tmp"
    tmp.write_text(json.dumps(indexes, indent=2, sort_keys=True) + "\n")
    tmp.replace(logged)
    return indexes


def stop_code(done: dict) -> Reason | None:
    """What kind of stop the controller's was, from its last status line (`done`; None where it
    did not stop the drives): Reason.COMMUNICATION_LOSS where it detected the loss of the drives'
    TPDOs ("tpdo_lost") in the cycle it stopped in, Reason.STOPPED otherwise. The one place a stop
    is classified, from the controller's detections, never from its message: indexes.json's
    `stop` keeps the code's name (`code`), which hil.experiments.fidelity reads."""
    k = done.get("stop_cycle")
    if k is None:
        return None
    lost = any(d.get("what") == "tpdo_lost" and d.get("cycle") == k for d in done.get("detections") or [])
    return Reason.COMMUNICATION_LOSS if lost else Reason.STOPPED


def _recording_check(cfg: RunConfig, done: dict, cut: int | None) -> dict | None:
    """Whether the logger's recording reads, and how many of the roles' samples it lacks (both
    roles' records hold every cycle); with `cut` (the cycle the logger or hub was killed in),
    how many of the samples before it."""
    if not cfg.telemetry_hub:
        return None
    path = Path(cfg.out) / "recording.mcap"
    n = before = 0
    try:
        for _, rows in Scan(path).samples():
            n += len(rows)
            if cut is not None:
                before += int((rows["k"] < cut).sum())
    except (RecordingError, OSError) as exc:
        return {"readable": False, "error": str(exc), "samples": 0}
    published = sum(done.get(r, {}).get("cycles", 0) for r in ("controller", "plant"))
    out = {"readable": True, "samples": n, "samples_lost": max(0, published - n)}
    if cut is not None:
        out["lost_before_the_kill"] = max(0, 2 * cut - before)  # each role has one sample per cycle
    return out


def fault_record(cfg: RunConfig, done: dict, outcome: str, lost: list[str], noticed: list[dict]) -> dict:
    """What was injected (by the roles' bus layers, the drive simulator, the injector), what the
    roles detected, and how they reacted, from their last status lines."""
    c, p, inj = done.get("controller", {}), done.get("plant", {}), done.get("injector", {})
    injected = [dict(e, by=f"{role}'s bus") for role, d in (("controller", c), ("plant", p))
                for e in d.get("bus_faults", []) if e.get("cycle") is not None]
    injected += p.get("injected", []) + inj.get("injected", [])
    stop = None
    if c.get("stop_cycle") is not None:
        stop = {"cycle": c["stop_cycle"], "reason": c.get("reason"), "by": "controller", "quick_stop": True}
    faults = [Fault.from_dict(f) for f in cfg.faults]
    record = summarize(faults, injected, c.get("detections", []) + p.get("detections", []) + noticed, cfg.period,
                       outcome,
                       stop, p.get("disabled_at"), p.get("drive_states", []),
                       bus_errors=c.get("bus_errors", 0) + p.get("bus_errors", 0),
                       telemetry_lost="; ".join(lost) or None, realtime=cfg.mode == "realtime")
    kills = [r["cycle"] for r in record["faults"] if r["kind"] == "kill" and r["cycle"] is not None]
    record["recording"] = _recording_check(cfg, done, min(kills) if kills else None)
    for row in record["faults"]:
        errors = [e["error"] for e in injected if e.get("fault") == row["index"] and e.get("error")]
        if errors:
            row["error"] = errors[0]
        if row.get("resumed_cycle") is not None:
            row.update(stall_recovery(Path(cfg.out), row["cycle"], row["resumed_cycle"], row.get("role")))
    return record


def stall_recovery(out: Path, stalled: int, resumed: int, role: str | None) -> dict:
    """How the loop came back from a stall: the periods to the first cycle with a fresh sample,
    counted from SIGCONT, or for a stalled plant from the SYNC it answered first on waking, with
    how long its FMU took to integrate the gap before that answer (the physics of the whole gap,
    which no loop can skip)."""
    try:
        c = load_record(out / "controller.rec")
        p = load_record(out / "plant.rec") if role == "plant" else None
    except (RecordingError, OSError):
        return {}
    found, start = {}, resumed
    if p is not None:
        near = (p["k"] >= stalled) & (p["k"] <= resumed + 100) & (p["sync_to_tpdo_ns"] > 0)
        if near.any():
            work = (p["sync_to_tpdo_ns"][near] - p["sync_read_ns"][near]).astype(np.int64)
            i = int(np.argmax(work))
            start = int(p["k"][near][i])
            found.update(plant_catch_up_s=float(work[i]) / 1e9, plant_woke_cycle=start)
    k = c["k"].astype(np.int64)
    fresh = (k >= start) & (c["held"] == 0)
    found["in_step_after_periods"] = int(k[fresh][0] - start) if fresh.any() else None
    return found

"""`hil run`: plant and controller as separate processes on one CAN bus, supervised.

The plant starts first and says when its drives are on the bus; then the controller boots them
and runs the cycles. If either process dies, the other gets SIGTERM at once (it disables the drives
on the way out) and SIGKILL if it is not gone soon after; the run names the process and its last
words and exits non-zero. No process outlives the run, and a namespace made for udp_multicast is
removed, whatever happened.
"""
from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import netns
from .busload import ScheduleError, check_schedule
from .bus import BusConfig, choose_bus
from .config import ConfigError, RunConfig
from .record import merge_roles
from .reference import resolve_fmu, write_run

ROOT = Path(__file__).resolve().parents[1]
POLL_S = 0.005
TERM_GRACE_S = 0.08  # SIGTERM, then SIGKILL: the survivors are gone within 100 ms of a death
READY_TIMEOUT_S = 60.0
LOGGER_GRACE_S = 120.0  # to drain, close the recording and write the report (slow under emulation)


class RunError(RuntimeError):
    pass


@dataclass
class Role:
    name: str
    proc: subprocess.Popen
    log_path: Path
    events: "queue.Queue[dict]" = field(default_factory=queue.Queue)
    last: dict = field(default_factory=dict)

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


def _start(name: str, argv: list[str], out: Path) -> Role:
    log_path = out / f"{name}.log"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    log_file = open(log_path, "w")
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=log_file, stdin=subprocess.DEVNULL,
                            text=True, cwd=ROOT, env=env, start_new_session=True)
    log_file.close()
    role = Role(name, proc, log_path)
    threading.Thread(target=_reader, args=(role,), daemon=True).start()
    return role


def _stop(roles: list[Role]) -> None:
    """SIGTERM every live role, SIGKILL what is left after the grace time; reap all."""
    live = [r for r in roles if r.proc.poll() is None]
    for r in live:
        try:
            r.proc.send_signal(signal.SIGTERM)
        except ProcessLookupError:
            pass
    end = time.monotonic() + TERM_GRACE_S
    while time.monotonic() < end and any(r.proc.poll() is None for r in live):
        time.sleep(POLL_S)
    for r in live:
        if r.proc.poll() is None:
            r.proc.kill()
    for r in roles:
        try:
            r.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            pass


def _describe_exit(role: Role, when: str = "") -> str:
    rc = role.proc.returncode
    how = f"was killed by {signal.Signals(-rc).name}" if rc < 0 else f"exited with code {rc}"
    tail = role.tail()
    return f"{role.name} {how}{when}" + (f"; its last words:\n{tail}" if tail else "")


def prepare(cfg: RunConfig, physical: BusConfig, bus: BusConfig | None):
    """Check the schedule against the physical bus, choose a transport if none is given, build the FMU.

    Returns the configuration to run and the schedule's worst-case budget."""
    try:
        budget = check_schedule(cfg.profile, cfg.period, physical.bitrate,
                                physical.data_bitrate if cfg.profile == "fd" else None)
    except ScheduleError as exc:
        if not cfg.allow_overload:
            raise ConfigError(f"{exc}. For vcan experiments that will never meet a real bus, "
                              "pass --allow-overload.") from None
        budget = exc.budget
    if bus is None:
        bus = choose_bus(fd=physical.fd, bitrate=physical.bitrate, data_bitrate=physical.data_bitrate)
    if bus.interface == "virtual":
        raise ConfigError("bus: virtual works inside one process only; hil run needs socketcan or udp_multicast")
    cfg.bus = bus.to_dict()
    cfg.fmu = resolve_fmu(cfg)
    from plant_fmu.fmu import GantryFMU

    GantryFMU(cfg.fmu, parameters=cfg.plant_parameter_values()).close()  # a bad FMU fails here, by name
    return cfg, {"total_us": budget.total_us, "load": budget.load, "fits": budget.fits}


def make_run_id(cfg: RunConfig) -> str:
    return f"{time.strftime('%Y%m%d-%H%M%S')}-{cfg.controller}-{cfg.contour}-{cfg.set}-{os.getpid() % 10000}"


def run(cfg: RunConfig, out: Path, busload: dict | None = None, progress=None, on_start=None) -> dict:
    """Run one case over the bus; returns indexes. Raises RunError naming a process that died."""
    out.mkdir(parents=True, exist_ok=True)
    for stale in ("controller.npy", "plant.npy", "indexes.json", "recording.mcap"):
        (out / stale).unlink(missing_ok=True)
    cfg.out = str(out)
    cfg.run_id = cfg.run_id or make_run_id(cfg)
    ns = None
    roles: list[Role] = []
    logger = None
    failure = None
    config_path = out / "config.json"
    try:
        if cfg.bus["interface"] == "udp_multicast":
            ns = netns.create()
        if cfg.telemetry_hub:
            from . import telemetry as tm

            unix = tm.unix_endpoint(cfg.run_id)
            # a namespaced role reaches the hub in the host's namespace through the unix socket
            cfg.telemetry_connect = [unix] if ns else [cfg.telemetry_hub]
        config_path.write_text(json.dumps(cfg.to_dict(), indent=2, sort_keys=True) + "\n")
        prefix = netns.prefix(ns)
        py = [sys.executable, "-m"]
        if cfg.telemetry_hub:
            logger = _start("logger", py + ["hil.logger", "--run", cfg.run_id, "--out", str(out), "--listen",
                                            cfg.telemetry_hub, unix, "--config", str(config_path)], out)
            _wait_for(logger, "ready", READY_TIMEOUT_S)
        plant = _start("plant", prefix + py + ["plant_fmu", "--config", str(config_path)], out)
        roles.append(plant)
        _wait_for(plant, "ready", READY_TIMEOUT_S)
        controller = _start("controller", prefix + py + ["controller_rt", "--config", str(config_path)], out)
        roles.append(controller)
        if on_start:
            on_start({r.name: r.proc for r in roles + ([logger] if logger else [])})
        failure = _supervise(plant, controller, progress, logger)
    except KeyboardInterrupt:
        failure = "interrupted (Ctrl-C)"
    except RunError as exc:
        failure = str(exc)
    finally:
        _stop(roles)
        if logger is not None:
            failure = _finish_logger(logger, failure) or failure
            from . import telemetry as tm

            tm.remove_unix_socket(tm.unix_endpoint(cfg.run_id))  # a killed logger leaves it behind
        if ns:
            netns.remove(ns)
    indexes = _collect(cfg, out, busload)
    if failure:
        raise RunError(failure + (f" (the {indexes['cycles']} completed cycles are in {out})" if indexes else ""))
    return indexes


def _finish_logger(logger: Role, failure: str | None) -> str | None:
    """The logger ends by itself once the roles' end events are in; on a failure it gets SIGTERM.
    Either way it closes the recording and writes the report. Returns a failure of its own."""
    if failure and logger.proc.poll() is None:
        logger.proc.send_signal(signal.SIGTERM)
    try:
        logger.proc.wait(timeout=LOGGER_GRACE_S)
    except subprocess.TimeoutExpired:
        logger.proc.kill()
        logger.proc.wait(5)
        return f"logger did not finish within {LOGGER_GRACE_S:g} s of the end of the run"
    if logger.proc.returncode != 0 and not failure:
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


def _supervise(plant: Role, controller: Role, progress, logger: Role | None = None) -> str | None:
    while True:
        if logger is not None and logger.proc.poll() is not None:
            return _describe_exit(logger, " during the run")
        for role in (controller, plant):
            while True:
                try:
                    ev = role.events.get_nowait()
                except queue.Empty:
                    break
                if progress and ev.get("event") == "progress":
                    progress(ev["cycle"])
        c, p = controller.proc.poll(), plant.proc.poll()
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
            if c != 0:
                return _describe_exit(controller)
        if c == 0:
            end = time.monotonic() + 5.0  # the plant leaves once NMT stop reached it
            while plant.proc.poll() is None and time.monotonic() < end:
                time.sleep(POLL_S)
            if plant.proc.poll() not in (0, None):
                return _describe_exit(plant)
            return None
        time.sleep(POLL_S)


def _collect(cfg: RunConfig, out: Path, busload) -> dict | None:
    """cycles.npz from the roles' own records; indexes.json from the logger's recording (the
    roles' records when there is no telemetry), with the run's bus figures added."""
    try:
        c = np.load(out / "controller.npy")
        p = np.load(out / "plant.npy")
    except OSError:
        return None
    cycles = merge_roles(c, p)
    from .record import save_cycles

    save_cycles(out / "cycles.npz", cycles)
    logged = out / "indexes.json"
    if cfg.telemetry_hub and logged.exists():
        indexes = json.loads(logged.read_text())
    else:
        indexes = write_run(out, cfg, cycles, keep_cycles=False)
    indexes.update({"late_rpdo": int(p["rpdo_late"][: cycles.size].sum()) if cycles.size else 0,
                    "overruns": int(c["overrun"][: cycles.size].sum()) if cycles.size else 0,
                    "busload": busload, "bus": cfg.bus})
    logged.write_text(json.dumps(indexes, indent=2, sort_keys=True) + "\n")
    return indexes

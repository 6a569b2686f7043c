"""The controller role: boot the drives, run the cycles, shut the drives down."""
from __future__ import annotations

import logging
import sys
from pathlib import Path

from hil.can import schedule as cs
from hil.can.bus import open_bus
from hil.can.canio import canio_for
from hil.can.faults import wrap
from hil.config import BusConfig, RunConfig
from hil.faults import Fault
from hil.native import NativeBuildError
from hil.rt.clock import DeadlineClock, NaiveClock
from hil.rt.setup import (
    GIL_SWITCH_S,
    format_setup,
    helpers_off_loop_cpu,
    restore,
    setup_realtime,
)
from hil.telemetry.publisher import RoleTelemetry

from .core import ControllerCore
from .cyclic import CyclicMaster, EnvelopeStop
from .envelope import Limits
from .laws.gains_file import load_run_gains
from .master import DriveMaster, DrivesLeftEnabled
from .native import NativeMaster

log = logging.getLogger("hil.controller")


def native_cycle_applies(cfg: RunConfig) -> bool:
    """Whether the cycle runs in C: everywhere but the deliberately broken loops of the timing
    tests (a naive or catch-up clock, a slow law), which are Python's."""
    return cfg.clock == "deadline" and not cfg.slow_every


class ControllerRole:
    """Build with the configuration (and a bus, for in-process use); `run()` may raise, and
    `cyclic` keeps every cycle completed before that. The bus is shut down at the end of `run`
    if the role opened it, or if `close_bus` says so."""

    def __init__(self, cfg: RunConfig, bus=None, close_bus: bool | None = None, dry_run: bool = False):
        self.cfg = cfg
        self.profile = cs.make_profile(cfg.profile, cfg.node_ids, stamped=cfg.tpdo_stamp)
        self.bus_config = BusConfig(**cfg.bus)
        self.close_bus = bus is None if close_bus is None else close_bus
        self.bus = open_bus(self.bus_config, node_ids=self.profile.node_ids) if bus is None else bus
        self.faults = [Fault.from_dict(f) for f in cfg.faults]
        self.bus, self.bus_faults = wrap(self.bus, self.faults, cfg.period, cfg.mode == "lockstep",
                                         on_event=lambda kind, **f: self.telemetry.event(kind, **f))
        self.drives = cfg.drive_description()
        self.master = DriveMaster(self.bus, self.profile, cfg.period, heartbeat_ms=cfg.heartbeat_ms,
                                  consumer_timeout_ms=cfg.consumer_timeout_ms, drives=self.drives,
                                  lockstep=cfg.mode == "lockstep")
        self.core = ControllerCore(cfg.controller, cfg.contour, cfg.period, units=self.drives.axes,
                                   gain_scale=cfg.gain_scale, gains=load_run_gains(cfg))
        helpers_off_loop_cpu(cfg, cfg.controller_cpu)
        try:
            io = canio_for(self.bus) if native_cycle_applies(cfg) else None
        except NativeBuildError as exc:
            log.warning("controller: the cyclic path runs in Python (its C loop is not available: %s)", exc)
            io = None
        # the loop in C takes no GIL: the role's Python threads stay off real-time priorities
        # annotated: the bus faults' on_event above refers to it before it exists
        self.telemetry: RoleTelemetry = RoleTelemetry(cfg, "controller", loop_in_python=io is None)
        record_path = Path(cfg.out) / "controller.rec" if cfg.out and not dry_run else None
        limits = Limits.from_dict({**self.drives.envelope, **cfg.envelope})
        heartbeat_every = max(1, round(cfg.heartbeat_ms * 1e-3 / cfg.period))
        self.cycle_in = "python"
        cyclic: NativeMaster | CyclicMaster | None = None
        if io is not None:
            try:
                cyclic = NativeMaster(io, self.profile, self.core, cfg.cycles, poll_us=cfg.poll_us,
                                      publish_rows=self.telemetry.push_rows, limits=limits,
                                      record_path=record_path,
                                      heartbeat_id=DriveMaster.heartbeat_message().arbitration_id,
                                      heartbeat_every=heartbeat_every,
                                      realtime_setup=lambda: setup_realtime(priority=cfg.rt_priority or None,
                                                                            cpu=cfg.controller_cpu),
                                      # the loop sends the heartbeat from its first SYNC on
                                      on_start=lambda: self.master.stop_heartbeat())
                self.cycle_in = "c"
            except (NativeBuildError, ImportError) as exc:
                log.warning("controller: the cyclic path runs in Python (its C loop is not available: %s)", exc)
        if cyclic is None:
            # polling pays across processes; between threads of one process it only fights for the GIL
            spin_s = 0.0 if self.bus_config.in_process else cfg.poll_us * 1e-6
            cyclic = CyclicMaster(self.bus, self.profile, self.core, cfg.cycles, spin_s=spin_s,
                                  record_path=record_path, publish=self.telemetry.push, limits=limits)
            cyclic.slow_every, cyclic.slow_us = cfg.slow_every, cfg.slow_us
            cyclic.heartbeat = DriveMaster.heartbeat_message()
            cyclic.heartbeat_every = heartbeat_every
        self.cyclic: NativeMaster | CyclicMaster = cyclic
        self.cyclic.detections.on_event = lambda **record: self.telemetry.event("detected", **record)
        self.setup_report = ""
        self.outcome = "completed"
        self.stop_reason: str | None = None
        self.stop_cycle: int | None = None

    def done_report(self) -> dict:
        """What the controller tells `hil run` at the end: counts, outcome, its stop, what it
        detected, what its bus layer injected."""
        return {"cycles": self.cyclic.k, "counts": self.cyclic.counts, "outcome": self.outcome,
                "reason": self.stop_reason, "stop_cycle": self.stop_cycle,
                "detections": self.cyclic.detections.to_list(),
                "confirmed_disabled": self.master.confirmed_disabled,
                "setup": self.master.setup_record(),
                "loop": {"cycle_in": self.cycle_in, "cpu_share": getattr(self.cyclic, "cpu_share", None)},
                "bus_faults": self.bus_faults.stats() if self.bus_faults else [],
                "bus_errors": self.bus_faults.bus_errors if self.bus_faults else 0}

    def dry_run(self) -> dict:
        """Boot, read and check the drives, say what would be set; enable nothing (hil run
        --dry-run). Returns the report, JSON-ready."""
        try:
            report = self.master.dry_run(self.cfg.boot_timeout)
        finally:
            self.telemetry.close()
            if self.close_bus:
                self.bus.shutdown()
        for entry in report["found"]:
            for ax in entry["axes"]:
                ax["objects"] = {f"0x{i:04X}:{s:02X}": v for (i, s), v in ax["objects"].items()}
        return report

    def _run_native_realtime(self, loop: NativeMaster, progress) -> None:
        try:
            if self.cfg.pipeline:
                loop.run_pipelined(progress=progress)
            else:
                loop.run_realtime(progress=progress)
        finally:
            self.setup_report = loop.setup_report
            log.info("real-time setup of the loop's thread:\n%s", self.setup_report)
            self.master.start_heartbeat()

    def _run_python_realtime(self, loop: CyclicMaster, progress) -> None:
        cfg = self.cfg
        self.setup_report = format_setup(setup_realtime(priority=cfg.rt_priority or None, cpu=cfg.controller_cpu))
        log.info("real-time setup:\n%s", self.setup_report)
        interval = sys.getswitchinterval()
        sys.setswitchinterval(GIL_SWITCH_S)
        # SYNC k is due at t0 + k Ts; ticks missed in a stall are skipped, never sent in a burst
        clock = (NaiveClock(cfg.period) if cfg.clock == "naive"
                 else DeadlineClock(cfg.period, catch_up=cfg.clock == "catchup"))
        # the loop sends the master's heartbeat itself (CyclicMaster._ticks): python-can's
        # periodic-send thread would take this process's GIL from the loop, and if preempted on
        # the plant's CPU while holding it, stall the loop for as long
        self.master.stop_heartbeat()
        try:
            if cfg.pipeline:
                loop.run_pipelined(clock, progress=progress)
            else:
                loop.run_realtime(clock, progress=progress)
        finally:
            # a role in a process of its own ends with it; one in a test's process must leave it
            # as it found it (the gc on, the scheduler, the GIL's interval)
            restore()
            sys.setswitchinterval(interval)
            self.master.start_heartbeat()

    def run(self, progress=None, on_enabled=None) -> None:
        cfg, bus = self.cfg, self.bus
        clean = booted = False
        left_enabled = None
        tel = self.telemetry
        try:
            tel.event("boot", nodes=list(self.profile.node_ids), bus=cfg.bus.get("interface"))
            self.master.boot(cfg.boot_timeout)
            booted = True
            self.cyclic.set_profile(self.master.profile)  # what the drives were configured with
            tel.event("state", state="OPERATION ENABLED", nodes=list(self.profile.node_ids),
                      tpdo_stamped=self.master.profile.stamped)
            if on_enabled:
                on_enabled()
            if self.bus_config.kernel_filters:
                bus.set_filters(cs.controller_can_filters(self.profile))
            if cfg.mode == "realtime" and isinstance(self.cyclic, NativeMaster):  # the loop in C, cycle_in "c"
                self._run_native_realtime(self.cyclic, progress)
            elif cfg.mode == "realtime" and isinstance(self.cyclic, CyclicMaster):
                self._run_python_realtime(self.cyclic, progress)
            else:
                self.cyclic.run_lockstep(progress=progress)
            clean = True
        except EnvelopeStop as exc:
            self.outcome, self.stop_reason, self.stop_cycle = "envelope", str(exc), exc.k
            tel.event("envelope", cycle=exc.k, reason=exc.reason)
            raise
        except Exception as exc:
            self.outcome, self.stop_reason = "fault", getattr(exc, "reason", str(exc))
            self.stop_cycle = getattr(exc, "k", None)
            tel.event("fault", error=str(exc), cycle=self.stop_cycle)
            raise
        finally:
            self.master.cycles_done = self.cyclic.last_k + 1
            if booted or not clean:
                try:
                    ended = getattr(self.cyclic, "end_confirmed", None)
                    self.master.shutdown(verify=clean, ended_by_loop=ended is not None, end_phase=booted)
                    if ended is not None:
                        self.master.confirmed_disabled = ended
                except DrivesLeftEnabled as exc:
                    left_enabled = exc
                except Exception as exc:  # the drives may be gone already
                    log.warning("shutdown: %s", exc)
            try:
                tel.event("end", cycles=self.cyclic.k, clean=clean, counts=self.cyclic.counts,
                          outcome=self.outcome)
                self.telemetry_stats = tel.close()
            except Exception as exc:  # telemetry must never keep the drives enabled
                log.warning("telemetry: %s", exc)
            if self.close_bus:
                self.bus.shutdown()
        if left_enabled is not None:
            self.outcome, self.stop_reason = "left_enabled", str(left_enabled)
            raise left_enabled

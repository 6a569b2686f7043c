"""The controller role: boot the drives, run the cycles, shut the drives down."""
from __future__ import annotations

import logging

from hil import canopen_schedule as cs
from hil.bus import BusConfig, open_bus
from hil.config import RunConfig
from hil.role import Telemetry

from .core import ControllerCore
from .cyclic import CyclicMaster
from .master import DriveMaster

log = logging.getLogger("hil.controller")


class ControllerRole:
    """Build with the configuration (and a bus, for in-process use); `run()` may raise, and
    `cyclic` keeps every cycle completed before that."""

    def __init__(self, cfg: RunConfig, bus=None):
        self.cfg = cfg
        self.profile = cs.make_profile(cfg.profile, cfg.node_ids)
        self.own_bus = bus is None
        self.bus = open_bus(BusConfig(**cfg.bus)) if bus is None else bus
        self.master = DriveMaster(self.bus, self.profile, cfg.period, heartbeat_ms=cfg.heartbeat_ms,
                                  consumer_timeout_ms=cfg.consumer_timeout_ms)
        self.core = ControllerCore(cfg.controller, cfg.contour, cfg.period)
        self.telemetry = Telemetry(cfg, "controller")
        self.cyclic = CyclicMaster(self.bus, self.profile, self.core, cfg.cycles, spin_s=cfg.poll_us * 1e-6,
                                   publish=self.telemetry.push)
        self.setup_report = ""

    def run(self, progress=None, on_enabled=None) -> None:
        cfg, bus = self.cfg, self.bus
        clean = booted = False
        tel = self.telemetry
        try:
            tel.event("boot", nodes=list(self.profile.node_ids), bus=cfg.bus.get("interface"))
            self.master.boot(cfg.boot_timeout)
            booted = True
            tel.event("state", state="OPERATION ENABLED", nodes=list(self.profile.node_ids))
            if on_enabled:
                on_enabled()
            bus.set_filters(cs.controller_can_filters(self.profile))
            if cfg.mode == "realtime":
                from hil.realtime import DeadlineClock, format_setup, setup_realtime

                self.setup_report = format_setup(setup_realtime(priority=cfg.rt_priority, cpu=cfg.controller_cpu))
                log.info("real-time setup:\n%s", self.setup_report)
                self.cyclic.run_realtime(DeadlineClock(cfg.period), progress=progress)
            else:
                self.cyclic.run_lockstep(progress=progress)
            clean = True
        except Exception as exc:
            tel.event("fault", error=str(exc))
            raise
        finally:
            if booted or not clean:
                try:
                    self.master.shutdown(verify=clean)
                except Exception as exc:  # the drives may be gone already
                    log.warning("shutdown: %s", exc)
            try:
                tel.event("end", cycles=self.cyclic.k, clean=clean, counts=self.cyclic.counts)
                self.telemetry_stats = tel.close()
            except Exception as exc:  # telemetry must never keep the drives enabled
                log.warning("telemetry: %s", exc)
            if self.own_bus:
                self.bus.shutdown()

"""The controller role: boot the drives, run the cycles, shut the drives down."""
from __future__ import annotations

import logging
import sys

from hil import canopen_schedule as cs
from hil.bus import BusConfig, open_bus
from hil.config import RunConfig
from hil.role import Telemetry, helpers_off_loop_cpu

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
        self.core = ControllerCore(cfg.controller, cfg.contour, cfg.period, gain_scale=cfg.gain_scale)
        helpers_off_loop_cpu(cfg, cfg.controller_cpu)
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
            # kernel filters where the kernel filters (socketcan); elsewhere python-can would filter in
            # Python, and a recv(0) that meets a filtered frame (udp_multicast loops our own frames
            # back) returns None with more frames queued behind it: the cyclic path filters itself
            if cfg.bus.get("interface") == "socketcan":
                bus.set_filters(cs.controller_can_filters(self.profile))
            if cfg.mode == "realtime":
                from hil.realtime import GIL_SWITCH_S, DeadlineClock, NaiveClock, format_setup, setup_realtime

                self.setup_report = format_setup(setup_realtime(priority=cfg.rt_priority or None,
                                                                cpu=cfg.controller_cpu))
                log.info("real-time setup:\n%s", self.setup_report)
                sys.setswitchinterval(GIL_SWITCH_S)
                # The n-th SYNC is due at t0 + n Ts: after a stall the late ones go out at once
                clock = NaiveClock(cfg.period) if cfg.clock == "naive" else DeadlineClock(cfg.period, catch_up=True)
                if cfg.pipeline:
                    self.cyclic.run_pipelined(clock, progress=progress)
                else:
                    self.cyclic.run_realtime(clock, progress=progress)
            else:
                self.cyclic.run_lockstep(progress=progress)
            clean = True
        except Exception as exc:
            tel.event("fault", error=str(exc))
            raise
        finally:
            self.master.cycles_done = self.cyclic.last_k + 1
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

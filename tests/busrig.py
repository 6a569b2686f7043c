"""In-process rig: plant and controller on a python-can `virtual` bus, plus a listener."""
from __future__ import annotations

import threading
import uuid

from controller_rt.controller import ControllerRole
from hil.bus import BusConfig, open_bus
from hil.config import RunConfig
from hil.record import merge_roles
from plant_fmu.plant import Plant


class Rig:
    def __init__(self, cfg: RunConfig, listen: bool = False):
        cfg.bus = BusConfig(interface="virtual", channel=f"rig-{uuid.uuid4().hex[:8]}").to_dict()
        self.cfg = cfg.validate()
        self.plant = Plant(cfg, bus=open_bus(BusConfig(**cfg.bus)))
        self.listener = open_bus(BusConfig(**cfg.bus)) if listen else None
        self.role = None
        self.thread = None

    def __enter__(self):
        self.plant.open()
        self.thread = threading.Thread(target=self.plant.serve, kwargs=dict(timeout=120), daemon=True)
        self.thread.start()
        return self

    def run_controller(self, **kw) -> ControllerRole:
        self.role = ControllerRole(self.cfg, bus=open_bus(BusConfig(**self.cfg.bus)), **kw)
        self.role.own_bus = True
        self.role.run()
        return self.role

    def frames(self) -> list:
        out = []
        while self.listener is not None:
            msg = self.listener.recv(0)
            if msg is None:
                break
            out.append(msg)
        return out

    def cycles(self):
        return merge_roles(self.role.cyclic.record(), self.plant.record())

    def __exit__(self, *exc):
        self.plant.stop_requested = True
        if self.thread is not None:
            self.thread.join(5)
        self.plant.close()
        if self.listener is not None:
            self.listener.shutdown()

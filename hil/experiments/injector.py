"""The fault injector of `hil run`: the process faults, and the babbling node.

A node on the run's bus. It counts the SYNCs it hears (their counter says when it missed some),
so a fault's `at` / `cycle` means the same cycle as for the bus and drive faults. At each
fault's cycle it stalls a role (SIGSTOP, SIGCONT `for` later), kills the logger or the telemetry
hub (SIGKILL), or starts babbling: frames with the fault's COB-ID at its share of the physical
bus's bit rate. It signals only the PIDs `hil run` gives it, which `hil run` started.

Status lines on stdout, as the roles': `ready`, one `injected` per fault, `done`.
"""
from __future__ import annotations

import argparse
import contextlib
import os
import signal
import sys
import time

import can

from hil.can import cia
from hil.can import schedule as cs
from hil.can.bus import open_bus
from hil.can.busload import frame_time_classical
from hil.command import exit_now
from hil.config import BusConfig, load_config
from hil.errors import HilError, Terminated
from hil.faults import Fault
from hil.role import emit, install_signal_handlers
from hil.rt.setup import setup_realtime

BABBLE_DLC = 8


class Injector:
    def __init__(self, faults: list[Fault], period: float, pids: dict[str, int], bitrate: float,
                 realtime: bool = False):
        self.period, self.pids, self.bitrate, self.realtime = period, pids, bitrate, realtime
        self._heard_wall = 0.0  # when the last SYNC heard was sent (its receive timestamp)
        self.todo = [(i, f) for i, f in enumerate(faults) if f.category == "process" or f.kind == "babble"]
        self.k = -1
        self._expected = 0
        self.injected: list[dict] = []
        self.stalled: dict[int, tuple[int, float, dict]] = {}  # fault -> (pid, monotonic time to resume, record)
        self.babbling: dict[int, dict] = {}  # fault -> {"msg", "interval", "due", "end", "record"}

    def on_sync(self, data: bytes, timestamp: float = 0.0) -> None:
        counter = data[0] if len(data) == 1 else None
        if self.realtime and self.k >= 0 and timestamp:
            # realtime, after a sleep: the time stamps say roughly how many SYNCs passed, the
            # counter exactly (the nearest cycle that carries it)
            guess = self.k + round((timestamp - self._heard_wall) / self.period)
            if counter is not None:
                guess += (counter - cs.sync_counter(guess) + cs.SYNC_COUNTER_OVERFLOW // 2) \
                    % cs.SYNC_COUNTER_OVERFLOW - cs.SYNC_COUNTER_OVERFLOW // 2
            self.k = max(self.k, guess)
        elif counter is None:
            self.k += 1
        elif self.k >= 0 and counter == cs.sync_counter(self.k):
            return
        else:
            self.k = self._expected + cs.syncs_missed(self._expected, counter)
        self._heard_wall = timestamp
        self._expected = self.k + 1

    def now_k(self) -> int:
        """The cycle now: the last SYNC heard, and in realtime the periods since it was sent (a
        frame may wait in this process's queue, or the queue drop the newest ones)."""
        if not self.realtime or self.k < 0 or not self._heard_wall:
            return self.k
        return self.k + max(0, int((time.time() - self._heard_wall) / self.period))

    def act(self, bus: can.BusABC) -> None:
        """Start what is due by now; resume what has stalled long enough; babble."""
        now = time.monotonic()
        k = self.now_k()
        for i, f in [t for t in self.todo if k >= t[1].start_cycle(self.period)]:
            self.todo.remove((i, f))
            self._start(i, f, now, k)
        for i, (pid, until, record) in list(self.stalled.items()):
            if now >= until:
                self._resume(pid, record)
                del self.stalled[i]
        for i, b in list(self.babbling.items()):
            if b["end"] is not None and now >= b["end"]:
                del self.babbling[i]
                continue
            while b["due"] <= now:
                try:
                    bus.send(b["msg"])
                    b["record"]["frames"] += 1
                except can.CanError:
                    b["record"]["dropped"] += 1
                b["due"] += b["interval"]

    def _start(self, i: int, f: Fault, now: float, k: int) -> None:
        record = {"fault": i, "kind": f.kind, "cycle": k, "t_wall": time.time(), "by": "injector"}
        if f.kind == "babble":
            cob, load = f.params["cob"], f.params["load"]
            interval = frame_time_classical(BABBLE_DLC, self.bitrate) / load
            msg = can.Message(arbitration_id=cob, data=bytes(BABBLE_DLC), is_extended_id=False)
            record.update(cob_id=cob, frames_per_s=1 / interval, frames=0, dropped=0)
            self.babbling[i] = {"msg": msg, "interval": interval, "due": now, "record": record,
                                "end": None if f.duration_s is None else now + f.duration_s}
        else:
            role = f.params["role"]
            pid = self.pids.get(role)
            if pid is None:
                record["error"] = f"no {role} process in this run"
            elif f.kind == "stall":
                self._signal(pid, signal.SIGSTOP)
                self.stalled[i] = (pid, now + f.duration_s, record)
                record.update(pid=pid, role=role, for_s=f.duration_s)
            else:
                self._signal(pid, signal.SIGKILL)
                record.update(pid=pid, role=role)
            # the cycle the signal went out in: this process may be scheduled out between the
            # cycle it acted on (`cycle`) and the signal, on a busy machine
            record["signalled_cycle"] = self.now_k()
        self.injected.append(record)
        emit(event="injected", **record)

    def _resume(self, pid: int, record: dict) -> None:
        """SIGCONT, and the cycle it came at (the roles' recovery is counted from it)."""
        self._signal(pid, signal.SIGCONT)
        record.update(resumed_cycle=self.now_k(), resumed_t_wall=time.time())

    @staticmethod
    def _signal(pid: int, sig: int) -> None:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, sig)

    def next_wake(self) -> float:
        """Seconds until the next thing to do: a babble frame, a resume, or (realtime, once a
        SYNC was heard) the next fault's cycle on the SYNC grid."""
        now = time.monotonic()
        dues = [b["due"] for b in self.babbling.values()] + [t for _, t, _ in self.stalled.values()]
        if self.realtime and self.k >= 0 and self.todo:
            first = min(f.start_cycle(self.period) for _, f in self.todo)
            dues.append(now + max(0, first - self.now_k()) * self.period)
        return max(0.0, min(dues, default=now + 0.05) - now)

    def sleeps(self) -> bool:
        """Realtime, once the grid is known: sleep to the next action instead of hearing every
        SYNC (hearing 5000 frames/s would cost the roles CPU on a small machine)."""
        return self.realtime and self.k >= 0

    def finish(self) -> list[dict]:
        """Resume every role still stalled; what was injected (babble: with its frame count)."""
        for pid, _, record in self.stalled.values():
            self._resume(pid, record)
        self.stalled.clear()
        self.babbling.clear()
        return self.injected


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m hil.experiments.injector", description=__doc__)
    p.add_argument("--config", required=True, help="the run's configuration, as `hil run` writes it")
    p.add_argument("--pid", action="append", default=[], metavar="ROLE=PID",
                   help="a process this run started, which a fault may stall or kill")
    args = p.parse_args(argv)
    try:
        cfg = load_config(args.config)
        pids = {}
        for item in args.pid:
            role, _, pid = item.partition("=")
            pids[role] = int(pid)
        bus_cfg = BusConfig(**cfg.bus)
        inj = Injector([Fault.from_dict(f) for f in cfg.faults], cfg.period, pids, bus_cfg.bitrate,
                       realtime=cfg.mode == "realtime")
        bus = open_bus(bus_cfg, can_filters=[{"can_id": cia.SYNC, "can_mask": 0x7FF}])
    except (HilError, ValueError) as exc:
        print(f"injector: error: {exc}", file=sys.stderr)
        return 2
    install_signal_handlers()
    if cfg.mode == "realtime" and cfg.rt_priority:
        # above the logger, below the roles: it must act on time, never delay them
        setup_realtime(priority=max(1, cfg.rt_priority - 2), lock_memory=False, freeze_gc=False)
    emit(event="ready")
    try:
        while True:
            if inj.sleeps():
                time.sleep(min(inj.next_wake(), 0.25))
                msg = bus.recv(0.0)
            else:
                msg = bus.recv(inj.next_wake())
            while msg is not None:  # everything queued: the newest SYNC says where the run is
                if msg.arbitration_id == cia.SYNC:
                    inj.on_sync(bytes(msg.data), msg.timestamp)
                msg = bus.recv(0.0)
            inj.act(bus)
    except Terminated:
        pass
    finally:
        emit(event="done", injected=inj.finish())
        bus.shutdown()
    return 0


if __name__ == "__main__":
    exit_now(main())

"""The cyclic path of the CANopen master: SYNC out, TPDOs in, control law, RPDOs out.

Raw python-can frames with kernel filters and the precompiled codecs of hil.canopen_schedule;
no canopen Notifier thread. Two modes:
- lockstep: SYNC k+1 goes out as soon as cycle k's RPDOs are out (virtual time, deterministic);
- realtime: SYNC k goes out at the absolute deadline t0 + k Ts (CLOCK_MONOTONIC).
"""
from __future__ import annotations

import logging
import time

import can
import numpy as np

from hil import canopen_schedule as cs
from hil.bus import recv_spin
from hil.record import CONTROLLER_DTYPE

from .core import ControllerCore

log = logging.getLogger("hil.controller")

CW_ENABLE_OPERATION = 0x000F
CW_FAULT_BIT = 0x0008  # statusword bit 3


class CyclicError(RuntimeError):
    pass


class CyclicMaster:
    def __init__(self, bus: can.BusABC, profile, core: ControllerCore, cycles: int,
                 tpdo_timeout: float = 2.0, spin_s: float = 0.0, publish=None):
        self.bus = bus
        self.profile = profile
        self.core = core
        self.cycles = cycles
        self.tpdo_timeout = tpdo_timeout
        # polling pays across processes; between threads of one process it only fights for the GIL
        self.spin_s = 0.0 if type(bus).__name__ == "VirtualBus" else spin_s
        self.rows = np.zeros(cycles, CONTROLLER_DTYPE)
        self.k = 0  # rows recorded
        self.last_k = -1  # cycle index of the last SYNC sent
        self.counts = {"late_tpdo": 0, "stale_tpdo": 0, "emcy": 0, "overruns": 0, "unexpected": 0}
        self.tpdo_ids = set(profile.tpdo_cob_ids)
        fd = isinstance(profile, cs.FdProfile)  # the FD profile's SYNC is an FD frame too (hil.busload)
        self._sync = can.Message(arbitration_id=cs.SYNC, data=b"\x01", is_extended_id=False,
                                 is_fd=fd, bitrate_switch=fd)
        self._sync_data = [bytes([cs.sync_counter(k)]) for k in range(cs.SYNC_COUNTER_OVERFLOW)]
        self._n_tpdo = len(profile.tpdo_cob_ids)
        self._rpdo_msgs: dict[int, can.Message] = {}
        self.publish = publish  # telemetry push(row), never blocking; None for no telemetry
        self.stop_requested = False

    def _send_rpdo(self, cx: int, cy: int) -> None:
        send, msgs = self.bus.send, self._rpdo_msgs
        for cob_id, data in self.profile.encode_rpdo(CW_ENABLE_OPERATION, cx, cy):
            msg = msgs.get(cob_id)
            if msg is None:  # built once per COB-ID, then only its data changes
                msg = msgs[cob_id] = can.Message(arbitration_id=cob_id, data=data, is_extended_id=False,
                                                 is_fd=len(data) > 8, bitrate_switch=len(data) > 8)
            else:
                msg.data = data
            send(msg)

    def _send_sync(self, k: int) -> int:
        """SYNC of cycle k, with its counter; returns the CLOCK_MONOTONIC time it went out [ns]."""
        sync = self._sync
        sync.data = self._sync_data[k % cs.SYNC_COUNTER_OVERFLOW]
        t_sync = time.monotonic_ns()
        self.bus.send(sync)
        self.last_k = k
        return t_sync

    def _decode_tpdo_into(self, msg, enc: list[int]) -> None:
        """Position actual of a TPDO into enc; a drive reporting FAULT ends the run."""
        axis, sw, pos = self.profile.decode_tpdo(msg.arbitration_id, msg.data)
        if axis is None:
            enc[0], enc[1] = pos
            words = sw
        else:
            enc[axis] = pos
            words = (sw,)
        for w in words:
            if w & CW_FAULT_BIT:
                raise CyclicError(f"cycle {self.last_k}: a drive reports FAULT (statusword 0x{w:04X})")

    def _receive_tpdos(self, deadline_ns: int, enc: list[int]) -> bool:
        """Collect this cycle's TPDOs into enc; False if they were not all in by deadline_ns."""
        need = self._n_tpdo
        got = 0
        bus = self.bus
        while got < need:
            left = (deadline_ns - time.monotonic_ns()) / 1e9
            msg = recv_spin(bus, left, self.spin_s) if left > 0 else bus.recv(0.0)
            if msg is None:
                return False
            cob_id = msg.arbitration_id
            if cob_id in self.tpdo_ids:
                self._decode_tpdo_into(msg, enc)
                got += 1
            elif cs.EMCY_BASE < cob_id < cs.EMCY_BASE + 0x80:
                self.counts["emcy"] += 1
                code = int.from_bytes(bytes(msg.data[:2]), "little") if len(msg.data) >= 2 else 0
                log.warning("EMCY from node %d: error code 0x%04X", cob_id - cs.EMCY_BASE, code)
            elif not cs.HEARTBEAT_BASE <= cob_id < cs.HEARTBEAT_BASE + 0x80:
                self.counts["unexpected"] += 1
        return True

    def _drain(self) -> None:
        recv = self.bus.recv
        while True:
            msg = recv(0.0)
            if msg is None:
                return
            if msg.arbitration_id in self.tpdo_ids:
                self.counts["stale_tpdo"] += 1

    def _record(self, i, k, enc_x, enc_y, cmd, t_sync, wake, compute, t_rpdo, deadline=None) -> None:
        """Row i of the record (CONTROLLER_DTYPE order), also published as telemetry. The cycle
        overran if its RPDO left after `deadline`, the next SYNC's (realtime only)."""
        overrun = deadline is not None and t_rpdo > deadline
        if overrun:
            self.counts["overruns"] += 1
        core = self.core
        ref = core.ref
        row = (k, k * core.Ts, enc_x, enc_y, cmd[0], cmd[1], core.u[0], core.u[1],
               ref.xd if ref else 0.0, ref.yd if ref else 0.0, core.eps[0], core.eps[1],
               core.theta_hat, t_sync, wake, compute, t_rpdo - t_sync, overrun)
        self.rows[i] = row
        if self.publish is not None:
            self.publish(row)
        self.k = i + 1

    def run_lockstep(self, progress=None, progress_every: int = 2500) -> None:
        enc = [0, 0]
        core = self.core
        timeout_ns = int(self.tpdo_timeout * 1e9)
        for k in range(self.cycles):
            if self.stop_requested:
                break
            t_sync = self._send_sync(k)
            if not self._receive_tpdos(t_sync + timeout_ns, enc):
                raise CyclicError(f"cycle {k}: no TPDO from the drives within {self.tpdo_timeout:g} s of SYNC")
            t0 = time.monotonic_ns()
            cmd = core.step(k, enc[0], enc[1])
            self._send_rpdo(*cmd)
            t1 = time.monotonic_ns()
            self._record(k, k, enc[0], enc[1], cmd, t_sync, 0, t1 - t0, t1)
            if progress is not None and (k + 1) % progress_every == 0:
                progress(k + 1)

    def _ticks(self, clock, progress, progress_every: int):
        """(row, tick k, wake lateness [ns], next SYNC's deadline [ns]) for each tick `clock`
        serves, until the run's cycles are done or a stop is requested."""
        clock.start()
        for i in range(self.rows.size):
            if self.stop_requested:
                return
            wake = clock.wait()
            k = clock.served_k
            if k >= self.cycles:
                return
            yield i, k, wake, clock.deadline_ns
            if progress is not None and (i + 1) % progress_every == 0:
                progress(k)

    def run_realtime(self, clock, progress=None, progress_every: int = 2500) -> None:
        """SYNC on the deadlines of `clock` (hil.realtime.DeadlineClock): the SYNC of tick k is due
        at t0 + k Ts; after a stall the late SYNCs go out at once (catch-up)."""
        enc = [0, 0]
        core = self.core
        period_ns = clock.period_ns
        cmd = (0, 0)
        # Waiting for the TPDO ends this long before the next SYNC is due, to leave time for the
        # law and the RPDO. A late loop (catching up after a stall) does not wait at all: it
        # takes a TPDO only if one is queued, and otherwise keeps the previous command.
        margin_ns = 80_000
        for i, k, wake, deadline in self._ticks(clock, progress, progress_every):
            t_sync = self._send_sync(k)
            on_time = self._receive_tpdos(min(t_sync + period_ns, deadline) - margin_ns, enc)
            t0 = time.monotonic_ns()
            if on_time:
                cmd = core.step(k, enc[0], enc[1])
            else:
                self.counts["late_tpdo"] += 1
            self._send_rpdo(*cmd)
            t1 = time.monotonic_ns()
            # in the slack before the next deadline: a TPDO still queued answers an earlier SYNC and
            # must not pass for the next one's (and udp_multicast's echoes of our own frames go too)
            self._drain()
            self._record(i, k, enc[0], enc[1], cmd, t_sync, wake, t1 - t0, t1, deadline)
        self.counts["skipped_ticks"] = clock.skipped
        self.counts["clock_overruns"] = clock.overruns

    def run_pipelined(self, clock, progress=None, progress_every: int = 2500) -> None:
        """Realtime with no wait in the cycle: at SYNC k the law uses the TPDO that answered SYNC k-1
        (it came during the last period), so the command acts two periods after its sample
        instead of one. On a host where SYNC -> TPDO takes most of a period this keeps the SYNCs
        on time; `hil reference --pipeline` models the same delay."""
        enc = [0, 0]
        prev = None  # counts of the newest TPDO that answered an earlier SYNC
        pending = None  # a TPDO that arrived after SYNC k was sent: it answers SYNC k
        bus, core = self.bus, self.core
        cmd = (0, 0)
        for i, k, wake, deadline in self._ticks(clock, progress, progress_every):
            if pending is not None:
                prev, pending = pending, None
            t_wall = time.time()  # receive timestamps are wall-clock
            t_sync = self._send_sync(k)
            t0 = time.monotonic_ns()
            # everything queued: TPDOs received before this SYNC answer an earlier one
            while (msg := bus.recv(0.0)) is not None:
                if msg.arbitration_id in self.tpdo_ids:
                    self._decode_tpdo_into(msg, enc)
                    if msg.timestamp < t_wall:
                        prev = (enc[0], enc[1])
                    else:
                        pending = (enc[0], enc[1])
            if prev is not None and k > 0:
                cmd = core.step(k - 1, prev[0], prev[1])
                prev = None
            else:
                self.counts["late_tpdo"] += k > 0
            self._send_rpdo(*cmd)
            t1 = time.monotonic_ns()
            self._record(i, k, *core.last_counts, cmd, t_sync, wake, t1 - t0, t1, deadline)
        self.counts["clock_overruns"] = clock.overruns

    def record(self) -> np.ndarray:
        return self.rows[: self.k]

"""The cyclic path of the CANopen master: SYNC out, TPDOs in, control law, RPDOs out.

Raw python-can frames with the precompiled codecs of hil.can.schedule; no canopen Notifier
thread. The time model (README, "Time model"):

- lockstep: SYNC k+1 goes out as soon as cycle k's RPDOs are out; virtual time, t_k = k Ts.
- realtime: SYNC k is due at t0 + k Ts on CLOCK_MONOTONIC. A tick whose deadline has passed by
  more than a period is skipped on the grid and counted; the SYNCs are never sent in a burst to
  catch up, so the grid never drifts and the drives never see SYNCs microseconds apart.
- Each TPDO is matched to the SYNC it answers: by the SYNC counter the drive echoes in it
  (0x2100, where it maps one), else by its receive time (a TPDO received before SYNC k was sent
  answers an earlier SYNC). A TPDO that answers an earlier SYNC is stale and dropped.
- The law runs at the sample's own time: the drive's latch time stamp (0x1013, µs) where the
  TPDO carries one, else the time the SYNC went out. It differentiates and adapts over the
  real interval between two samples.
- in-period (default): the command computed from the TPDO of SYNC k goes out before SYNC k+1
  and takes effect at SYNC k+1: one period of delay. A TPDO that has not come by the next
  deadline less the time the law needs leaves the drives' last command in force ("held").
- pipelined: at SYNC k the law uses the TPDO of SYNC k-1, so nothing waits in the cycle; the
  command takes effect two periods after its sample.

The safety envelope (controller_rt.envelope) is checked every cycle before the RPDO goes out; a
violation sends quick stop to every axis in the same cycle and ends the run (EnvelopeStop).
"""
from __future__ import annotations

import itertools
import logging
import time

import can
import numpy as np

from hil.can import cia
from hil.can import schedule as cs
from hil.can.bus import recv_spin
from hil.errors import DriveError
from hil.faults import Detections
from hil.record import CONTROLLER_DTYPE, ControllerRow, RecordWriter
from hil.role import EXIT_FAULT_STOP, EXIT_PROTECTIVE_STOP

from .core import ControllerCore
from .envelope import Limits, violation
from .master import emcy_note, note_emcy, state_of

log = logging.getLogger("hil.controller")

COMMUNICATION_LOSS = "no fresh TPDO for"  # how the communication-loss stop's message begins
COMPUTE_GUARD_NS = 60_000  # realtime: the TPDO wait ends this long before the next deadline
# Lockstep: how long a cycle waits for its TPDOs before it counts as held (a frame lost to a
# fault: the drives keep the last command). Virtual time is deterministic only while no TPDO that
# is coming takes longer than this.
LOCKSTEP_TPDO_WAIT_S = 0.5
# ... and at least this long, and 20 times the slowest answer so far: a lost TPDO costs 0.1 s of
# wall time, not 0.5 s, where the answers come within a few ms
LOCKSTEP_TPDO_WAIT_MIN_S = 0.1
LOCKSTEP_WAIT_FACTOR = 20
# Communication loss is watched once the drives answer in time, `stale_cycles` fresh TPDOs in a
# row, and at the latest from this long into the run on: before, the drives' simulator may still
# be warming up (its first SYNCs took 300-600 µs on a 2-core VM, and it then needed up to 1.6 s
# to work off the backlog), and the master holds for up to this long in a row. The settled
# indexes start at 0.5 s too (hil.config.SETTLED_FROM_S)
START_TPDO_WAIT_S = 0.5
STAMP_WRAP_US = 1 << 32     # 0x1013 is U32 µs: it wraps every 71.6 minutes


class CyclicError(DriveError):
    """The run cannot go on (a drive reports FAULT, resets, or its TPDOs stop): `k` is the cycle
    the controller saw it in, after quick stop went to every axis."""

    role_exit_code = EXIT_FAULT_STOP

    def __init__(self, k: int, reason: str):
        super().__init__(f"cycle {k}: {reason}")
        self.k, self.reason = k, reason


class EnvelopeStop(DriveError):
    """The envelope stopped the run: quick stop went to every axis in the cycle of `k`."""

    role_exit_code = EXIT_PROTECTIVE_STOP

    def __init__(self, k: int, reason: str):
        super().__init__(f"cycle {k}: safety envelope: {reason}; quick stop sent to every axis")
        self.k, self.reason = k, reason


class _Sample:
    """The TPDOs of one SYNC, gathered: positions, and the drive's latch time stamp if any."""

    __slots__ = ("enc", "nodes", "stamp_us", "t_in")

    def __init__(self):
        self.enc = [0, 0]
        self.stamp_us: int | None = None
        self.nodes: set[int] = set()
        self.t_in = 0.0  # receive timestamp of the last of them (wall clock, s)


class CyclicMaster:
    def __init__(self, bus: can.BusABC, profile, core: ControllerCore, cycles: int | None,
                 tpdo_timeout: float = LOCKSTEP_TPDO_WAIT_S, spin_s: float = 0.0, publish=None, limits: Limits | None = None,
                 record_path=None):
        self.bus = bus
        self.core = core
        self.cycles = cycles
        self.tpdo_timeout = tpdo_timeout
        self.spin_s = spin_s
        self.limits = limits or Limits()
        self.rows = RecordWriter(record_path, CONTROLLER_DTYPE)  # streams to disk as cycles complete
        self.k = 0  # rows recorded
        self.last_k = -1  # cycle index of the last SYNC sent
        self.detections = Detections("controller")
        self._last_cmd = (0, 0)
        self.last_emcy: dict[int, list[int]] = {}  # node -> its recent EMCY codes (master.note_emcy)
        self.counts = {"late_tpdo": 0, "stale_tpdo": 0, "emcy": 0, "overruns": 0, "unexpected": 0,
                       "skipped_ticks": 0}
        self.publish = publish  # telemetry push(row), never blocking; None for no telemetry
        self.stop_requested = False
        self.set_profile(profile)
        self._t_first_sync_ns: int | None = None
        self._stamp_first: int | None = None
        self._stamp_last: int | None = None
        self._stamp_total_us = 0
        self._t_sync_wall = 0.0
        self._stale_run = 0
        self._fresh_run = 0  # fresh samples in a row
        self._in_step = False  # the drives have answered in time: communication loss is watched
        self._last_t = 0.0
        self.slow_every = self.slow_us = 0  # a deliberately slow law (timing tests)
        # realtime: the master's heartbeat also goes out from the loop, every `heartbeat_every`
        # ticks (set by the controller): python-can's periodic-send thread runs SCHED_OTHER on the
        # plant's CPU, where the plant's SCHED_FIFO loop starved it for 1 s in a slow hour of this
        # VM (the drives' heartbeat consumers then faulted them)
        self.heartbeat: can.Message | None = None
        self.heartbeat_every = 0

    def set_profile(self, profile) -> None:
        """The profile the drives were configured with at boot (whether TPDOs are stamped)."""
        self.profile = profile
        self.tpdo_ids = set(profile.tpdo_cob_ids)
        self._own_ids = {cia.SYNC, *profile.rpdo_cob_ids}  # a transport that echoes our frames
        self.node_ids = set(profile.node_ids)
        self._sync = profile.sync_message(0)
        self._sync_data = [bytes([cs.sync_counter(k)]) for k in range(cs.SYNC_COUNTER_OVERFLOW)]
        self._n_tpdo = len(profile.tpdo_cob_ids)
        self._rpdo_frames = cs.CyclicFrames(profile.message)

    # -- frames ---------------------------------------------------------------------------------
    def _send_rpdo(self, cx: int, cy: int, controlword: int = cia.CONTROLWORD_ENABLE_OPERATION) -> None:
        send, frame = self.bus.send, self._rpdo_frames
        for cob_id, data in self.profile.encode_rpdo(controlword, cx, cy):
            send(frame(cob_id, data))

    def _send_sync(self, k: int) -> int:
        """SYNC of cycle k, with its counter; returns the CLOCK_MONOTONIC time it went out [ns]."""
        sync = self._sync
        sync.data = self._sync_data[k % cs.SYNC_COUNTER_OVERFLOW]
        self._t_sync_wall = time.time()  # receive timestamps are wall-clock
        t_sync = time.monotonic_ns()
        self.bus.send(sync)
        self.last_k = k
        if self._t_first_sync_ns is None:
            self._t_first_sync_ns = t_sync
        return t_sync

    def _other_frame(self, msg) -> None:
        cob_id = msg.arbitration_id
        if cia.in_range(cob_id, cia.EMCY_BASE):
            self.counts["emcy"] += 1
            code = int.from_bytes(bytes(msg.data[:2]), "little") if len(msg.data) >= 2 else 0
            note_emcy(self.last_emcy, cob_id - cia.EMCY_BASE, code)
            if self.detections.saw("emcy", self.last_k, episode=False, node=cob_id - cia.EMCY_BASE, code=code):
                log.warning("EMCY from node %d: error code 0x%04X", cob_id - cia.EMCY_BASE, code)
        elif cia.in_range(cob_id, cia.HEARTBEAT_BASE) and cob_id - cia.HEARTBEAT_BASE in self.node_ids:
            state = msg.data[0] if len(msg.data) == 1 else None
            if state in (cia.BOOTUP, cia.PRE_OPERATIONAL, cia.STOPPED):
                self.detections.saw("drive_reset" if state == cia.BOOTUP else "drive_state", self.last_k,
                                    node=cob_id - cia.HEARTBEAT_BASE, state=state)
                self.quick_stop()
                what = {cia.BOOTUP: "sent its boot-up message (it reset)", cia.PRE_OPERATIONAL: "is pre-operational",
                        cia.STOPPED: "is stopped"}[state]
                raise CyclicError(self.last_k, f"node {cob_id - cia.HEARTBEAT_BASE} {what}; quick stop sent "
                                               "to every axis")
        elif not (cob_id in self._own_ids or cob_id == cia.HEARTBEAT_BASE
                  or cia.in_range(cob_id, cia.HEARTBEAT_BASE)):
            self.counts["unexpected"] += 1
            if self.detections.saw("unexpected_frames", self.last_k, cob_id=cob_id):
                log.warning("frames with an unexpected COB-ID 0x%03X on the bus", cob_id)

    def _answers(self, t: cs.Tpdo, msg, candidates) -> int | None:
        """Which of the SYNCs `candidates` [(k, wall-clock send time), oldest first] the TPDO
        answers, or None (it is stale): by the echoed SYNC counter where the drive maps one, else
        by the receive time (the newest SYNC sent before the TPDO was received)."""
        if t.counter is not None:
            for k, _ in candidates:
                if t.counter == cs.sync_counter(k):
                    return k
            return None
        answer = None
        for k, wall in candidates:
            if msg.timestamp >= wall:
                answer = k
        return answer

    def _fill(self, t: cs.Tpdo, cob_id: int, k: int, sample: _Sample, msg_time: float) -> None:
        if t.axis is None:
            sample.enc[0], sample.enc[1] = t.position
            words = t.statusword
        else:
            sample.enc[t.axis] = t.position
            words = (t.statusword,)
        if t.stamp_us is not None:
            sample.stamp_us = t.stamp_us
        sample.nodes.add(cob_id)
        sample.t_in = max(sample.t_in, msg_time)
        for a, w in enumerate(words):
            if w & cia.SW_FAULT:
                self.detections.saw("drive_fault", k, statusword=w)
                self.quick_stop()
                node = cia.tpdo_node(cob_id)
                raise CyclicError(k, f"node {node} reports FAULT (statusword 0x{w:04X}"
                                     f"{emcy_note(self.last_emcy, node)}); quick stop sent to every axis")
            if not cia.operation_enabled(w):
                # the drive stopped itself without the fault bit: a quick stop by 0x6007 (SYNC loss,
                # RPDO deadline, heartbeat), a disable; the master must not go on commanding it
                self.detections.saw("drive_state", k, statusword=w)
                self.quick_stop()
                axis, node = "xy"[a if t.axis is None else t.axis], cia.tpdo_node(cob_id)
                raise CyclicError(k, f"node {node} axis {axis} left OPERATION ENABLED: {state_of(w)} (statusword "
                                     f"0x{w:04X}{emcy_note(self.last_emcy, node)}); quick stop sent to every axis")

    def _collect(self, k: int, deadline_ns: int) -> _Sample | None:
        """The TPDOs that answer SYNC k, by deadline_ns; None if they were not all in by then."""
        sample = _Sample()
        bus, ids, decode = self.bus, self.tpdo_ids, self.profile.decode_tpdo
        candidates = ((k, self._t_sync_wall),)
        while len(sample.nodes) < self._n_tpdo:
            left = (deadline_ns - time.monotonic_ns()) / 1e9
            msg = recv_spin(bus, left, self.spin_s) if left > 0 else bus.recv(0.0)
            if msg is None:
                return None
            cob_id = msg.arbitration_id
            if cob_id in ids:
                t = decode(cob_id, msg.data)
                if self._answers(t, msg, candidates) is None:
                    self.counts["stale_tpdo"] += 1
                    self.detections.saw("tpdo_stale", k)
                else:
                    self._fill(t, cob_id, k, sample, msg.timestamp)
            else:
                self._other_frame(msg)
        return sample

    # -- time -----------------------------------------------------------------------------------
    def _sample_time_ns(self, sample: _Sample, t_sync: int) -> int:
        """When the sample was taken, ns since the first one: the drive's latch stamp if it sends
        one (unwrapped), else the time the SYNC went out."""
        if sample.stamp_us is None:
            assert self._t_first_sync_ns is not None  # _send_sync set it before any sample
            return t_sync - self._t_first_sync_ns
        if self._stamp_first is None or self._stamp_last is None:  # both None until the first stamp
            self._stamp_first = self._stamp_last = sample.stamp_us
        self._stamp_total_us += (sample.stamp_us - self._stamp_last) % STAMP_WRAP_US
        self._stamp_last = sample.stamp_us
        return self._stamp_total_us * 1000

    @staticmethod
    def _tpdo_times(sample: _Sample, t_sync: int, t_sync_wall: float, t_read: int) -> tuple[int, int]:
        """(SYNC out to the sample's last TPDO received, to it read) [ns]: the first on the
        receive timestamps' wall clock, the second on CLOCK_MONOTONIC."""
        return int((sample.t_in - t_sync_wall) * 1e9), t_read - t_sync

    # -- one cycle's command and record ---------------------------------------------------------
    def _command(self, k: int, sample: _Sample, t_ns: int | None) -> tuple[int, int]:
        core = self.core
        cmd = core.step(k, sample.enc[0], sample.enc[1], t_ns)
        self._stale_run = 0
        self._fresh_run += 1
        if self._fresh_run >= self.limits.stale_cycles:
            self._in_step = True
        self.detections.cleared("tpdo_missing")
        self.detections.cleared("tpdo_stale")
        ref = core.ref
        assert ref is not None  # core.step set it
        x, y = core.q
        reason = violation(self.limits, x, y, core.v[0], core.v[1], ref.xd, ref.yd, core.eps[0])
        if reason:
            self.detections.saw("envelope", k, reason=reason)
            self.quick_stop()
            raise EnvelopeStop(k, reason)
        self._send_rpdo(*cmd)
        self._last_cmd = cmd
        return cmd

    def _slow(self, k: int) -> None:
        if self.slow_every and k % self.slow_every == 0:
            end = time.monotonic_ns() + self.slow_us * 1000
            while time.monotonic_ns() < end:
                pass

    def _held(self, k: int) -> tuple[int, int]:
        """No fresh TPDO for cycle k: the RPDO goes out with the last command (the drives keep
        it), or with zero torque until the drives have answered in time `stale_cycles` cycles in a
        row: a command held for cycles on end without feedback can run a cold start away before
        the envelope next looks (docs/architecture.md). After `stale_cycles` of them in
        a row (25: 5 ms at 0.2 ms, CiA 402's "communication loss" as the master sees it) the master
        quick-stops every axis and ends the run with outcome `fault`; in the run's first
        START_TPDO_WAIT_S, until the drives are in step, only after that long in a row. Returns
        the command sent."""
        self.counts["late_tpdo"] += 1
        self._stale_run += 1
        self._fresh_run = 0
        self.detections.saw("tpdo_missing", k)
        limit = self.limits.stale_cycles
        start = round(START_TPDO_WAIT_S / self.core.Ts)
        if not self._in_step and k < start:
            limit = max(limit, start)
        if self._stale_run > limit:
            self.detections.saw("tpdo_lost", k, cycles=self._stale_run)
            self.quick_stop()
            first = "" if self._in_step else " (the drives never answered in time for " \
                                              f"{self.limits.stale_cycles} cycles in a row)"
            raise CyclicError(k, f"{COMMUNICATION_LOSS} {self._stale_run} cycles in a row{first} (limit "
                                 f"{limit}); quick stop sent to every axis")
        cmd = self._last_cmd if self._in_step else (0, 0)
        self._send_rpdo(*cmd)  # the RPDO is cyclic: it goes out
        return cmd

    def quick_stop(self) -> None:
        """Quick stop (controlword 0x0002) with zero torque to every axis, at once."""
        self._send_rpdo(0, 0, cia.CONTROLWORD_QUICK_STOP)

    def _record(self, i, k, t, cmd, t_sync, wake, compute, t_rpdo, held, deadline=None, tpdo=(0, 0)) -> None:
        """Row i of the record, also published as telemetry. The cycle overran if its RPDO left
        after `deadline`, the next SYNC's (realtime only). `tpdo`: (SYNC out to the last TPDO
        received, to it read) [ns] of the sample the command came from."""
        overrun = deadline is not None and t_rpdo > deadline
        if overrun:
            self.counts["overruns"] += 1
        core = self.core
        ref = core.ref
        enc_x, enc_y = core.last_counts
        # ControllerRow's fields come from CONTROLLER_DTYPE's names, which mypy cannot read
        row = ControllerRow(k=k, t=t, enc_x=enc_x, enc_y=enc_y, cmd_x=cmd[0], cmd_y=cmd[1],  # type: ignore[call-arg]
                            u_x=core.u[0], u_y=core.u[1], xd=ref.xd if ref else 0.0, yd=ref.yd if ref else 0.0,
                            eps_c=core.eps[0], eps_t=core.eps[1], theta_hat=core.theta_hat, sync_ns=t_sync,
                            wake_ns=wake, compute_ns=compute, sync_to_rpdo_ns=t_rpdo - t_sync, tpdo_in_ns=tpdo[0],
                            tpdo_read_ns=tpdo[1], overrun=overrun, held=held)
        self.rows.append(row)
        if self.publish is not None:
            self.publish(row)
        self.k = i + 1

    # -- the loops ------------------------------------------------------------------------------
    def run_lockstep(self, progress=None, progress_every: int = 2500) -> None:
        core = self.core
        cmd = (0, 0)
        cap_ns = int(self.tpdo_timeout * 1e9)
        floor_ns = min(cap_ns, int(LOCKSTEP_TPDO_WAIT_MIN_S * 1e9))
        slowest_ns = 0
        for k in itertools.count() if self.cycles is None else range(self.cycles):
            if self.stop_requested:
                break
            t_sync = self._send_sync(k)
            wait_ns = min(cap_ns, max(floor_ns, LOCKSTEP_WAIT_FACTOR * slowest_ns))
            sample = self._collect(k, t_sync + wait_ns)
            t0 = time.monotonic_ns()
            tpdo = (0, 0)
            if sample is not None:
                slowest_ns = max(slowest_ns, t0 - t_sync)
                tpdo = self._tpdo_times(sample, t_sync, self._t_sync_wall, t0)
                cmd = self._command(k, sample, None)  # virtual time: the sample of cycle k is at k Ts
            else:  # a TPDO lost (a fault): the drives keep the last command
                cmd = self._held(k)
            t1 = time.monotonic_ns()
            self._record(k, k, core.t if sample is not None else k * core.Ts, cmd, t_sync, 0, t1 - t0, t1,
                         sample is None, tpdo=tpdo)
            if progress is not None and (k + 1) % progress_every == 0:
                progress(k + 1)

    def _ticks(self, clock, progress, progress_every: int):
        """(row, tick k, wake lateness [ns], next SYNC's deadline [ns]) for each tick `clock`
        serves, until the run's cycles are done or a stop is requested. Ticks the clock skipped
        after a stall are counted, never served late in a burst."""
        clock.start()
        next_heartbeat = 0
        try:
            for i in itertools.count():
                if self.stop_requested:
                    return
                wake = clock.wait()
                k = clock.served_k
                if self.cycles is not None and k >= self.cycles:
                    return
                yield i, k, wake, clock.deadline_ns
                if self.heartbeat_every and k >= next_heartbeat:  # on the grid, skipped ticks or not
                    assert self.heartbeat is not None  # the controller sets it with heartbeat_every
                    self.bus.send(self.heartbeat)
                    next_heartbeat = k + self.heartbeat_every
                if progress is not None and (i + 1) % progress_every == 0:
                    progress(k)
        finally:
            self.counts["skipped_ticks"] = clock.skipped

    def _time_of_held(self, t_sync: int) -> float:
        """The record's time of a cycle without a sample: its SYNC's time, on the samples' base."""
        if not self._last_sync_ns:
            assert self._t_first_sync_ns is not None  # _send_sync set it
            return (t_sync - self._t_first_sync_ns) / 1e9
        return self._last_t + (t_sync - self._last_sync_ns) / 1e9

    def run_realtime(self, clock, progress=None, progress_every: int = 2500) -> None:
        """SYNC on the grid of `clock` (hil.rt.clock.DeadlineClock, skipping missed ticks); the
        TPDOs of SYNC k give the command that goes out before SYNC k+1."""
        cmd = (0, 0)
        core = self.core
        self._last_sync_ns = 0
        for i, k, wake, deadline in self._ticks(clock, progress, progress_every):
            t_sync = self._send_sync(k)
            sample = self._collect(k, deadline - COMPUTE_GUARD_NS)
            t0 = time.monotonic_ns()
            tpdo = (0, 0)
            if sample is not None:
                cmd = self._command(k, sample, self._sample_time_ns(sample, t_sync))
                tpdo = self._tpdo_times(sample, t_sync, self._t_sync_wall, t0)  # after the RPDO is out
                t = self._last_t = core.t
                self._last_sync_ns = t_sync
            else:
                cmd = self._held(k)
                t = self._time_of_held(t_sync)
            self._slow(k)
            t1 = time.monotonic_ns()
            self._record(i, k, t, cmd, t_sync, wake, t1 - t0, t1, sample is None, deadline, tpdo)

    def run_pipelined(self, clock, progress=None, progress_every: int = 2500) -> None:
        """Realtime with no wait in the cycle: at SYNC k the law uses the TPDO that answered SYNC
        k-1 (it came during the last period), so the command takes effect two periods after its
        sample instead of one. `hil reference --pipeline` models the same delay."""
        cmd = (0, 0)
        core, bus, ids, decode = self.core, self.bus, self.tpdo_ids, self.profile.decode_tpdo
        self._last_sync_ns = 0
        prev = None  # (k, monotonic send time, wall-clock send time) of the previous SYNC
        filling: dict[int, _Sample] = {}
        for i, k, wake, deadline in self._ticks(clock, progress, progress_every):
            t_sync = self._send_sync(k)
            t0 = time.monotonic_ns()
            candidates = ((prev[0], prev[2]), (k, self._t_sync_wall)) if prev else ((k, self._t_sync_wall),)
            filling = {kk: filling.get(kk) or _Sample() for kk, _ in candidates}
            while (msg := bus.recv(0.0)) is not None:  # everything queued, without waiting
                cob_id = msg.arbitration_id
                if cob_id in ids:
                    t = decode(cob_id, msg.data)
                    answer = self._answers(t, msg, candidates)
                    if answer is None:
                        self.counts["stale_tpdo"] += 1
                        self.detections.saw("tpdo_stale", k)
                    else:
                        self._fill(t, cob_id, answer, filling[answer], msg.timestamp)
                else:
                    self._other_frame(msg)
            sample = filling.pop(prev[0]) if prev else None
            tpdo = (0, 0)
            if sample is not None and len(sample.nodes) == self._n_tpdo:
                t_read = time.monotonic_ns()
                cmd = self._command(prev[0], sample, self._sample_time_ns(sample, prev[1]))
                tpdo = self._tpdo_times(sample, prev[1], prev[2], t_read)
                t = self._last_t = core.t
                self._last_sync_ns = prev[1]
                held = False
            else:
                if prev is not None:
                    cmd = self._held(k)
                t = self._time_of_held(t_sync) if prev is not None else 0.0
                held = prev is not None
            prev = (k, t_sync, self._t_sync_wall)
            self._slow(k)
            t1 = time.monotonic_ns()
            self._record(i, k, t, cmd, t_sync, wake, t1 - t0, t1, held, deadline, tpdo)

    def record(self) -> np.ndarray:
        return self.rows.rows()

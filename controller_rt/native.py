"""The master's cyclic path in native code (src/cycle.c), and the Python around it.

Python sets the loop up (the frames' layout from the profile, the compiled law, the limits),
runs it in a thread of its own, which ctypes runs without the GIL, and meanwhile takes what
the loop hands it through two rings: every cycle's record (to the record file and the
telemetry) and the frames that are not the cycle's (EMCY, heartbeats, unexpected ones: logged
and counted as detections). Nothing Python does delays a frame. The end of the run (Shutdown,
or quick stop after a stop, repeated until the drives confirm it) is the loop's too.

`NativeMaster` has CyclicMaster's interface (controller_rt.cyclic): the role runs either.
"""
from __future__ import annotations

import ctypes
import enum
import logging
import os
import threading
import time
from pathlib import Path
from typing import TypedDict

import numpy as np

from hil import native
from hil.can import cia
from hil.can.canio import CanIo
from hil.faults import Detections
from hil.record import CONTROLLER_DTYPE, RecordWriter
from hil.rt.ring import Ring
from hil.rt.setup import format_setup

from .core import ControllerCore
from .cyclic import COMMUNICATION_LOSS, START_TPDO_WAIT_S, CyclicError, EnvelopeStop
from .envelope import Limits, describe, limits_tuple
from .laws.compiled import compile_law
from .master import emcy_note, note_emcy, state_of

log = logging.getLogger("hil.controller")

HERE = Path(__file__).resolve().parent
SOURCES = [HERE / "src" / "cycle.c"]
MAX_PDO = 4
ROW_RING = 1 << 14      # 3.3 s of a 5 kHz loop that Python may fall behind by (lost rows are counted)
EVENT_RING = 4096
GUARD_NS = 20_000       # realtime: the TPDO wait ends this long before the next deadline
LEAD_NS = 20_000        # realtime: the loop sleeps to this long before its deadline, then spins
TICK_AFTER_SYNC = 0.5  # realtime: the kernel's tick this share of a period after a SYNC (src/cycle.c ctl_first_deadline)
LOCKSTEP_TPDO_WAIT_S = 0.5
LOCKSTEP_TPDO_WAIT_MIN_S = 0.1
LOCKSTEP_WAIT_FACTOR = 20
END_S = 0.1             # the end phase (Shutdown or quick stop until confirmed) at most ...
END_MIN_CYCLES = 50     # ... and at least this many cycles
DRAIN_S = 0.005         # how often Python takes the rings' contents

EVENT_DTYPE = np.dtype([("k", "<i8"), ("stamp_ns", "<i8"), ("can_id", "<u4"), ("kind", "<i4"), ("len", "u1"),
                        ("data", "u1", (64,)), ("pad", "u1", (7,))])
EV_FRAME, EV_STALE = 1, 2
COUNTS = ("late_tpdo", "stale_tpdo", "emcy", "overruns", "unexpected", "skipped_ticks", "rows", "send_lost",
          "end_cycles", "cpu_ns")


class _FrameTime(TypedDict, total=False):
    """The frame's own time for a detection, where the loop stamped it (else saw() takes time.time())."""

    t_wall: float


class Stop(enum.IntEnum):
    """Why the loop ended (src/cycle.c STOP_*)."""

    NONE = 0
    DONE = 1
    REQUESTED = 2
    COMMUNICATION_LOSS = 3
    FAULT = 4
    LEFT_ENABLED = 5
    ENVELOPE = 6
    NAN = 7
    NMT = 8
    BUS = 9


class Mode(enum.IntEnum):
    LOCKSTEP = 0
    REALTIME = 1
    PIPELINED = 2


_i32, _i64, _u32, _d, _p = ctypes.c_int32, ctypes.c_int64, ctypes.c_uint32, ctypes.c_double, ctypes.c_void_p
_pair = _i32 * 2


class _Ctl(ctypes.Structure):
    """`ctl` of src/cycle.c, field for field."""

    _fields_ = [("io_ctx", _p), ("io_send", _p), ("io_recv", _p), ("io_recv_batch", _p),
                ("mode", _i32), ("period_ns", _i64), ("cycles", _i64), ("Ts", _d),
                ("lead_ns", _i64), ("guard_ns", _i64), ("poll_ns", _i64), ("tick_after_sync_ns", _i64),
                ("lockstep_cap_ns", _i64), ("lockstep_floor_ns", _i64), ("lockstep_factor", _i64),
                ("stale_cycles", _i64), ("start_wait_cycles", _i64),
                ("heartbeat_every", _i64), ("heartbeat_id", _u32), ("end_cycles", _i64),
                ("fd", _i32), ("n_tpdo", _i32), ("tpdo_id", _u32 * MAX_PDO), ("tpdo_len", _i32 * MAX_PDO),
                ("sw_off", _pair * MAX_PDO), ("pos_off", _pair * MAX_PDO), ("tpdo_axis", _pair * MAX_PDO),
                ("stamp_off", _i32 * MAX_PDO), ("echo_off", _i32 * MAX_PDO),
                ("n_rpdo", _i32), ("rpdo_id", _u32 * MAX_PDO), ("rpdo_len", _i32 * MAX_PDO),
                ("cw_off", _pair * MAX_PDO), ("tq_off", _pair * MAX_PDO), ("rpdo_axis", _pair * MAX_PDO),
                ("n_nodes", _i32), ("node_id", _u32 * MAX_PDO),
                ("law", _p), ("k", _p), ("g", _p), ("s", _p),
                ("rows", _p), ("events", _p),
                ("stop_request", _i32), ("stop_reason", _i32), ("stop_node", _i32), ("stop_axis", _i32),
                ("stop_k", _i64), ("stop_word", _u32), ("stop_value", _d),
                ("end_confirmed", _i32), ("end_command", _i32),
                ("counts", _i64 * 16), ("last_k", _i64)]


def _load():
    lib = native.load("controller_cycle", SOURCES)
    lib.ctl_run.argtypes = (ctypes.POINTER(_Ctl),)
    lib.ctl_first_deadline.argtypes = (ctypes.c_int64, ctypes.c_int64, ctypes.c_int64)
    lib.ctl_first_deadline.restype = ctypes.c_int64
    if lib.ctl_size() != ctypes.sizeof(_Ctl):
        raise native.NativeBuildError(f"{SOURCES[0]}: ctl is {lib.ctl_size()} bytes in C, {ctypes.sizeof(_Ctl)} here")
    if lib.ctl_row_size() != CONTROLLER_DTYPE.itemsize or lib.ctl_event_size() != EVENT_DTYPE.itemsize:
        raise native.NativeBuildError(f"{SOURCES[0]}: a row of {lib.ctl_row_size()} bytes, {CONTROLLER_DTYPE.itemsize} "
                                      "expected")
    return lib


def tick_after_sync_ns(period_ns: int) -> int:
    """How long after a SYNC the realtime grid puts the kernel's tick [ns]."""
    return round(period_ns * TICK_AFTER_SYNC)


def first_deadline(now_ns: int, period_ns: int, tick_after_ns: int | None = None) -> int:
    """The realtime grid's first deadline [ns, CLOCK_MONOTONIC] for a loop started at `now_ns`
    (src/cycle.c ctl_first_deadline; a test's seam); `tick_after_ns` < 0: any phase."""
    after = tick_after_sync_ns(period_ns) if tick_after_ns is None else tick_after_ns
    return int(_load().ctl_first_deadline(now_ns, period_ns, after))


class NativeMaster:
    """The cycle in C on a bus with a C side (`io`, hil.can.canio)."""

    def __init__(self, io: CanIo, profile, core: ControllerCore, cycles: int | None, poll_us: int = 40,
                 publish_rows=None, limits: Limits | None = None, record_path=None, heartbeat_id: int = 0,
                 heartbeat_every: int = 0, realtime_setup=None, on_start=None, guard_ns: int = GUARD_NS,
                 lead_ns: int = LEAD_NS):
        self.io, self.core, self.cycles = io, core, cycles
        self.limits = limits or Limits()
        self.publish_rows = publish_rows
        self.rows = RecordWriter(record_path, CONTROLLER_DTYPE)
        self.detections = Detections("controller")
        self.counts = {name: 0 for name in COUNTS if name not in ("rows", "cpu_ns", "end_cycles")}
        self.k = 0
        self.last_k = -1
        self.stop_requested = False
        # realtime_setup(): the loop's thread made real-time (hil.rt.setup.setup_realtime's steps);
        # on_start(): called in that thread just before the first SYNC (after the set-up, which may
        # take long: mlockall of the whole process)
        self.realtime_setup = realtime_setup
        self.on_start = on_start
        self.setup_report = ""
        self.end_confirmed: bool | None = None
        self._held_open = False  # the last row handed over was held
        self.cpu_share = 0.0
        self.last_emcy: dict[int, list[int]] = {}  # node -> its recent EMCY codes (master.note_emcy)
        self._lib = _load()
        self._compiled = compile_law(core.law)
        self._k = self._compiled.constants(core.constants, limits_tuple(self.limits))
        self._s = self._compiled.initial_state.copy()
        self._row_ring = Ring(CONTROLLER_DTYPE, ROW_RING)
        self._event_ring = Ring(EVENT_DTYPE, EVENT_RING)
        c = self._c = _Ctl()
        c.io_ctx, c.io_send, c.io_recv, c.io_recv_batch = io.ctx, io.send, io.recv, io.recv_batch
        c.period_ns = core.period_ns
        c.Ts = core.Ts
        c.cycles = -1 if cycles is None else cycles
        c.lead_ns, c.guard_ns, c.poll_ns = lead_ns, guard_ns, poll_us * 1000
        c.tick_after_sync_ns = tick_after_sync_ns(core.period_ns)
        c.lockstep_cap_ns = int(LOCKSTEP_TPDO_WAIT_S * 1e9)
        c.lockstep_floor_ns = int(LOCKSTEP_TPDO_WAIT_MIN_S * 1e9)
        c.lockstep_factor = LOCKSTEP_WAIT_FACTOR
        c.stale_cycles = self.limits.stale_cycles
        c.start_wait_cycles = round(START_TPDO_WAIT_S / core.Ts)
        c.heartbeat_id, c.heartbeat_every = heartbeat_id, heartbeat_every
        c.end_cycles = max(END_MIN_CYCLES, round(END_S / core.Ts))
        c.law = self._compiled.address
        c.k, c.g, c.s = self._k.ctypes.data, self._compiled.gains.ctypes.data, self._s.ctypes.data
        c.rows, c.events = self._row_ring.address, self._event_ring.address
        self.set_profile(profile)

    def set_profile(self, profile) -> None:
        """The frames' layout the drives were configured with at boot."""
        self.profile = profile
        c = self._c
        c.fd = int(profile.fd)
        tp = profile.tpdo_fields
        sw = profile.tpdo_statusword_offsets
        c.n_tpdo = len(profile.tpdo_cob_ids)
        for i, cob_id in enumerate(profile.tpdo_cob_ids):
            pos_x, pos_y, stamp, echo = tp[cob_id]
            c.tpdo_id[i], c.tpdo_len[i] = cob_id, profile.tpdo_struct.size
            slots = [(a, off) for a, off in ((0, pos_x), (1, pos_y)) if off is not None]
            for j in range(2):
                if j < len(slots):
                    axis, off = slots[j]
                    c.tpdo_axis[i][j], c.pos_off[i][j], c.sw_off[i][j] = axis, off, sw[cob_id][axis]
                else:
                    c.tpdo_axis[i][j] = c.pos_off[i][j] = c.sw_off[i][j] = -1
            c.stamp_off[i] = -1 if stamp is None else stamp
            c.echo_off[i] = -1 if echo is None else echo
        c.n_rpdo = len(profile.rpdo_cob_ids)
        for i, cob_id in enumerate(profile.rpdo_cob_ids):
            cws, tqs = profile.rpdo_fields[cob_id]
            axes = profile.rpdo_axes[cob_id]
            c.rpdo_id[i], c.rpdo_len[i] = cob_id, profile.rpdo_struct.size
            for j in range(2):
                if j < len(axes):
                    c.rpdo_axis[i][j], c.cw_off[i][j], c.tq_off[i][j] = axes[j], cws[j], tqs[j]
                else:
                    c.rpdo_axis[i][j] = c.cw_off[i][j] = c.tq_off[i][j] = -1
        c.n_nodes = len(profile.node_ids)
        for i, n in enumerate(profile.node_ids):
            c.node_id[i] = n

    # -- the loops ------------------------------------------------------------------------------
    def run_lockstep(self, progress=None, progress_every: int = 2500) -> None:
        self._run(Mode.LOCKSTEP, progress, progress_every)

    def run_realtime(self, clock=None, progress=None, progress_every: int = 2500) -> None:
        self._run(Mode.REALTIME, progress, progress_every)

    def run_pipelined(self, clock=None, progress=None, progress_every: int = 2500) -> None:
        self._run(Mode.PIPELINED, progress, progress_every)

    def _run(self, mode: Mode, progress, progress_every: int) -> None:
        c = self._c
        c.mode = int(mode)
        realtime = mode is not Mode.LOCKSTEP
        failure: list[BaseException] = []

        def loop() -> None:
            try:
                if realtime and self.realtime_setup is not None:
                    self.setup_report = format_setup(self.realtime_setup())
                if realtime and self.on_start is not None:
                    self.on_start()
                self._lib.ctl_run(ctypes.byref(c))
            except BaseException as exc:  # reported by the caller's thread
                failure.append(exc)

        log.info("controller: the cyclic path runs in C (controller_rt/src/cycle.c), %s", mode.name.lower())
        thread = threading.Thread(target=loop, name="controller-cycle", daemon=True)
        t_start = time.monotonic()
        thread.start()
        next_progress = progress_every
        try:
            while thread.is_alive():
                thread.join(DRAIN_S)
                self._drain()
                if self.stop_requested:
                    c.stop_request = 1
                if progress is not None and self.k >= next_progress:
                    progress(self.k)
                    next_progress += progress_every
            # the loop may have ended after the drain above and before is_alive() looked: what it
            # pushed meanwhile (a run's last cycles) is read only now
            self._drain()
        except BaseException:
            c.stop_request = 1  # Ctrl-C: the loop ends the run (Shutdown) and returns
            thread.join(5.0)
            self._drain()
            raise
        finally:
            wall = time.monotonic() - t_start
            self._finish(wall)
        if failure:
            raise failure[0]
        self._raise_stop()

    def _drain(self) -> None:
        rows = self._row_ring.read()
        if rows.size:
            self.rows.extend(rows)
            if self.publish_rows is not None:
                self.publish_rows(rows)
            held = rows["held"] != 0
            # a detection's time is when its cycle decided it (the held RPDO out, CLOCK_MONOTONIC),
            # not this drain's; a fresh sample ends an episode of held cycles
            wall_offset = time.time() - time.monotonic()
            decided = rows["sync_ns"] + rows["sync_to_rpdo_ns"]
            for i in np.flatnonzero(held | np.concatenate(([self._held_open], held[:-1]))):
                if held[i]:
                    self.detections.saw("tpdo_missing", int(rows["k"][i]), t_wall=int(decided[i]) * 1e-9 + wall_offset)
                else:
                    self.detections.cleared("tpdo_missing")
            self._held_open = bool(held[-1])
            self.k += int(rows.size)
        for e in self._event_ring.read():
            self._event(e)

    def _event(self, e) -> None:
        k, cob_id = int(e["k"]), int(e["can_id"])
        at: _FrameTime = {"t_wall": int(e["stamp_ns"]) * 1e-9} if e["stamp_ns"] else {}  # the frame's own time
        if e["kind"] == EV_STALE:
            self.detections.saw("tpdo_stale", k, **at)
            return
        data = bytes(e["data"][:e["len"]])
        if cia.in_range(cob_id, cia.EMCY_BASE):
            code = int.from_bytes(data[:2], "little") if len(data) >= 2 else 0
            node = cob_id - cia.EMCY_BASE
            note_emcy(self.last_emcy, node, code)
            if self.detections.saw("emcy", k, episode=False, node=node, code=code, **at):
                log.warning("EMCY from node %d: error code 0x%04X", node, code)
        elif cia.in_range(cob_id, cia.HEARTBEAT_BASE):
            state = data[0] if data else None
            self.detections.saw("drive_reset" if state == cia.BOOTUP else "drive_state", k,
                                node=cob_id - cia.HEARTBEAT_BASE, state=state, **at)
        elif self.detections.saw("unexpected_frames", k, cob_id=cob_id, **at):
            log.warning("frames with an unexpected COB-ID 0x%03X on the bus", cob_id)

    def _finish(self, wall: float) -> None:
        c = self._c
        for i, name in enumerate(COUNTS):
            if name in self.counts:
                self.counts[name] = int(c.counts[i])
        self.counts["records_lost"] = self._row_ring.lost
        self.last_k = int(c.last_k)
        self.end_confirmed = bool(c.end_confirmed) if c.end_command else None
        self.cpu_share = c.counts[COUNTS.index("cpu_ns")] / 1e9 / wall if wall > 0 else 0.0
        self.rows.flush()

    def _raise_stop(self) -> None:
        c = self._c
        reason, k = Stop(c.stop_reason), int(c.stop_k)
        if reason in (Stop.DONE, Stop.REQUESTED, Stop.NONE):
            return
        quick = "; quick stop sent to every axis" + ("" if c.end_confirmed else " (not confirmed by every drive)")
        if reason is Stop.ENVELOPE:
            why = describe(self.limits, c.stop_word, c.stop_value)
            self.detections.saw("envelope", k, reason=why)
            raise EnvelopeStop(k, why)
        if reason is Stop.COMMUNICATION_LOSS:
            self.detections.saw("tpdo_lost", k, cycles=int(c.stop_value))
            first = "" if k >= c.start_wait_cycles else " (the drives never answered in time for " \
                                                        f"{self.limits.stale_cycles} cycles in a row)"
            raise CyclicError(k, f"{COMMUNICATION_LOSS} {int(c.stop_value)} cycles in a row{first}{quick}")
        if reason in (Stop.FAULT, Stop.LEFT_ENABLED):
            word = int(c.stop_word)
            with_emcy = emcy_note(self.last_emcy, int(c.stop_node))
            self.detections.saw("drive_fault" if reason is Stop.FAULT else "drive_state", k, statusword=word)
            what = "reports FAULT" if reason is Stop.FAULT else f"left OPERATION ENABLED: {state_of(word)}"
            raise CyclicError(k, f"node {c.stop_node} axis {'xy'[c.stop_axis]} {what} (statusword 0x{word:04X}"
                                 f"{with_emcy}){quick}")
        if reason is Stop.NMT:
            state = int(c.stop_word)
            what = {cia.BOOTUP: "sent its boot-up message (it reset)", cia.PRE_OPERATIONAL: "is pre-operational",
                    cia.STOPPED: "is stopped"}.get(state, f"is in NMT state {state}")
            raise CyclicError(k, f"node {c.stop_node} {what}{quick}")
        if reason is Stop.NAN:
            raise CyclicError(k, f"the law's command is NaN{quick}")
        raise CyclicError(k, f"the bus failed: {os.strerror(int(c.stop_value))}")

    def record(self) -> np.ndarray:
        return self.rows.rows()

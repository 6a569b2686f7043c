"""The simulated drives' cyclic path in native code (src/cycle.c), and its Python side.

The loop answers every SYNC in C (latch, TPDOs, torque, FMU step) in a thread of its own that
takes no GIL; the plant (plant.py) keeps the drives: it tells the loop what each node is
(`set_nodes`, after every frame it handled) and takes, from two rings, every SYNC's record and
every frame that is not the cycle's (`rows`, `events`).
"""
from __future__ import annotations

import contextlib
import ctypes
import os
import select
import threading
import time
from pathlib import Path

import numpy as np

from hil import native
from hil.can import cia
from hil.can.canio import CanIo
from hil.record import PLANT_DTYPE
from hil.rt.ring import Ring
from hil.rt.setup import format_setup, setup_realtime

HERE = Path(__file__).resolve().parent
SOURCES = [HERE / "src" / "cycle.c"]
MAX_NODES = 4
ROW_RING = 1 << 14  # 3.3 s of a 5 kHz loop that Python may fall behind by (lost rows are counted)
EVENT_RING = 8192
LEAD_NS = 20_000   # realtime: poll for the SYNC from at least this long before it is due (cycle.c follow_lateness) ...
LATE_NS = 40_000   # ... to this long after, then block

EVENT_DTYPE = np.dtype([("k", "<i8"), ("stamp_ns", "<i8"), ("can_id", "<u4"), ("kind", "<i4"), ("value", "<i8"),
                        ("len", "u1"), ("data", "u1", (64,)), ("pad", "u1", (7,))])
EV_FRAME, EV_OUTSIDE_WINDOW, EV_SYNC_REPEATED, EV_SYNCS_MISSED, EV_SYNC_SKIPPED, EV_SYNC_IGNORED, EV_RPDO_LENGTH, \
    EV_FMU = range(1, 9)
COUNTS = ("syncs", "syncs_overtaken", "syncs_missed", "syncs_repeated", "syncs_ignored", "late_rpdo",
          "rpdo_outside_window", "forwarded", "send_lost", "cpu_ns", "malformed", "overdue_steps", "lead_ns",
          "python_late", "syncs_at_wake", "poll_ns")

_i32, _i64, _u32, _d, _p = ctypes.c_int32, ctypes.c_int64, ctypes.c_uint32, ctypes.c_double, ctypes.c_void_p
_pair = _i32 * 2


class _Node(ctypes.Structure):
    """pl_node of src/cycle.c."""

    _fields_ = [("operational", _i32), ("n_axes", _i32), ("axis", _pair), ("cw_in_force", _pair),
                ("torque_on", _pair), ("statusword", _pair), ("torque_offset", _pair), ("torque_max", _pair),
                ("window_us", _i64), ("tpdo_on", _i32), ("counted", _i32), ("rpdo_id", _u32), ("tpdo_id", _u32),
                ("rpdo_len", _i32), ("tpdo_len", _i32), ("cw_off", _pair), ("tq_off", _pair), ("sw_off", _pair),
                ("pos_off", _pair), ("stamp_off", _i32), ("echo_off", _i32)]


class _Pl(ctypes.Structure):
    """pl of src/cycle.c."""

    _fields_ = [("io_ctx", _p), ("io_send", _p), ("io_recv", _p), ("io_recv_batch", _p), ("lockstep", _i32), ("strict", _i32), ("fd", _i32),
                ("period_s", _d), ("period_us", _i64), ("lead_ns", _i64), ("late_ns", _i64),
                ("fmi3", _i32), ("fmu", _p), ("set_real", _p), ("get_real", _p), ("get_integer", _p), ("do_step", _p),
                ("vr_in", _u32 * 4), ("vr_enc", _u32 * 2), ("vr_out", _u32 * 6), ("n_out", _i32),
                ("fmu_time", _d), ("resolution", _d), ("volts_per_code", _d * 2), ("d_on_k", _i64), ("d_off_k", _i64),
                ("d_y", _d), ("gen", _u32), ("n_nodes", _i32), ("nodes", _Node * MAX_NODES),
                ("rows", _p), ("events", _p), ("notify_fd", _i32), ("stop_request", _i32), ("k", _i64),
                ("last_rpdo_us", _i64 * MAX_NODES), ("last_sync_us", _i64 * MAX_NODES), ("seen_us", _i64),
                ("counts", _i64 * 16),
                ("fmu_status", _i32), ("outputs", _d * 8), ("frames_handed", ctypes.c_uint64),
                ("frames_done", ctypes.c_uint64)]


def _load():
    lib = native.load("plant_cycle", SOURCES)
    lib.pl_run.argtypes = (ctypes.POINTER(_Pl), ctypes.POINTER(_d))
    lib.pl_set_nodes.argtypes = (ctypes.POINTER(_Pl), ctypes.POINTER(_Node), ctypes.c_int)
    lib.pl_wake_cost.argtypes = (ctypes.POINTER(_Pl), ctypes.POINTER(_d), ctypes.c_int, ctypes.c_int,
                                 ctypes.POINTER(_i64))
    lib.pl_lead_after.argtypes = (_i64, _i64, ctypes.POINTER(_d), ctypes.c_int)
    lib.pl_lead_after.restype = _i64
    for name, size in (("pl_size", ctypes.sizeof(_Pl)), ("pl_node_size", ctypes.sizeof(_Node)),
                       ("pl_row_size", PLANT_DTYPE.itemsize), ("pl_event_size", EVENT_DTYPE.itemsize)):
        if getattr(lib, name)() != size:
            raise native.NativeBuildError(f"{SOURCES[0]}: {name} is {getattr(lib, name)()} in C, {size} here")
    return lib


def lead_after(lateness_s, lead_ns: int = LEAD_NS, period_s: float = 2e-4) -> int:
    """The lead [ns] a realtime loop configured with `lead_ns` wakes with before a SYNC is due,
    after wake-ups that came `lateness_s` [s] late, in order (cycle.c follow_lateness)."""
    late = (_d * len(lateness_s))(*[float(v) for v in lateness_s])
    return int(_load().pl_lead_after(lead_ns, round(period_s * 1e6), late, len(lateness_s)))


class NativeLoop:
    """The loop of one plant: its C state, rings and thread."""

    def __init__(self, io: CanIo, fmu, cfg, volts_per_code, resolution: float, experiment_set, strict: bool = False):
        hot = fmu.c_hot_path()
        if hot is None:
            raise native.NativeBuildError(f"{fmu.path}: its FMI functions cannot be called from C")
        self._lib = _load()
        self.io, self.fmu = io, fmu
        self.rows = Ring(PLANT_DTYPE, ROW_RING)
        self.events = Ring(EVENT_DTYPE, EVENT_RING)
        p = self._p = _Pl()
        p.io_ctx, p.io_send, p.io_recv, p.io_recv_batch = io.ctx, io.send, io.recv, io.recv_batch
        p.lockstep = int(cfg.mode == "lockstep")
        p.strict = int(strict)
        p.fd = int(cfg.profile == "fd")
        p.period_s, p.period_us = cfg.period, round(cfg.period * 1e6)
        p.lead_ns, p.late_ns = LEAD_NS, LATE_NS
        fn = hot["functions"]
        p.fmi3 = int(hot["fmi3"])
        p.fmu, p.set_real, p.get_real, p.get_integer, p.do_step = (hot["component"], fn["SetReal"], fn["GetReal"],
                                                                    fn["GetInteger"], fn["DoStep"])
        p.vr_in[:], p.vr_enc[:], p.n_out = hot["vr_in"], hot["vr_enc"], hot["n_out"]
        for i, vr in enumerate(hot["vr_out"]):
            p.vr_out[i] = vr
        p.resolution = resolution
        p.volts_per_code[:] = volts_per_code
        on, off = experiment_set.cycles(cfg.period)
        p.d_on_k, p.d_off_k, p.d_y = on, off, experiment_set.d_y_V
        p.rows, p.events = self.rows.address, self.events.address
        self._notify = os.eventfd(0, os.EFD_NONBLOCK | os.EFD_CLOEXEC)
        p.notify_fd = self._notify
        self._thread: threading.Thread | None = None
        self._started = 0.0
        self.cpu_share: float | None = None  # the loop thread's CPU time over its wall time
        self.poll_share: float | None = None  # realtime: its time polling for SYNCs over its wall time
        self.error: BaseException | None = None
        self.result = 0
        self.setup_report = ""

    def set_nodes(self, nodes: list[_Node]) -> None:
        array = (_Node * len(nodes))(*nodes)
        self._lib.pl_set_nodes(ctypes.byref(self._p), array, len(nodes))

    def start(self, outputs, realtime_priority: int | None, cpu: int | None, realtime: bool) -> None:
        self._p.fmu_time = self.fmu.time
        self._started = time.monotonic()
        initial = (_d * 8)(*[float(v) for v in outputs])

        def run() -> None:
            try:
                if realtime and (realtime_priority or cpu is not None):
                    self.setup_report = format_setup(setup_realtime(priority=realtime_priority, cpu=cpu))
                self.result = self._lib.pl_run(ctypes.byref(self._p), initial)
            except BaseException as exc:
                self.error = exc

        self._thread = threading.Thread(target=run, name="plant-cycle", daemon=True)
        self._thread.start()

    def wake_cost(self, outputs, queued: int, reps: int) -> np.ndarray:
        """The cost [ns] of each of `reps` wake-ups that find `queued` SYNCs (a burst) and answer
        the newest, in this thread, the loop not running (cycle.c pl_wake_cost)."""
        if self.running:
            raise RuntimeError("wake_cost measures a loop that is not running")
        self._p.fmu_time = self.fmu.time
        initial = (_d * 8)(*[float(v) for v in outputs])
        out = (_i64 * reps)()
        rc = self._lib.pl_wake_cost(ctypes.byref(self._p), initial, queued, reps, out)
        self.fmu.time = self._p.fmu_time
        if rc < 0:
            raise OSError(-rc, os.strerror(-rc))
        return np.frombuffer(out, dtype=np.int64).copy()

    def wait(self, timeout: float) -> None:
        """Until a frame for Python came, or `timeout` s passed."""
        if select.select([self._notify], [], [], timeout)[0]:
            with contextlib.suppress(BlockingIOError):
                os.eventfd_read(self._notify)

    def close(self) -> None:
        if self._notify is not None:
            os.close(self._notify)
            self._notify = None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def stop(self, timeout: float = 5.0) -> None:
        self._p.stop_request = 1
        if self._thread is not None:
            self._thread.join(timeout)
        self.fmu.time = self._p.fmu_time
        wall = time.monotonic() - self._started if self._started else 0.0
        self.cpu_share = self._p.counts[COUNTS.index("cpu_ns")] / 1e9 / wall if wall > 0 else 0.0
        self.poll_share = self._p.counts[COUNTS.index("poll_ns")] / 1e9 / wall if wall > 0 else 0.0

    @property
    def k(self) -> int:
        return int(self._p.k)

    @property
    def frames_handed(self) -> int:
        """Frames the loop has handed over so far (read before taking the events)."""
        return int(self._p.frames_handed)

    def acted_on(self, handed: int) -> None:
        """Python has acted on the first `handed` frames and set the nodes from them: a lockstep
        loop answers its next SYNC only then (cycle.c await_python)."""
        self._p.frames_done = handed

    def counts(self) -> dict[str, int]:
        return {name: int(self._p.counts[i]) for i, name in enumerate(COUNTS)}

    @property
    def seen_us(self) -> int:
        """The wall clock [µs] up to which the loop has taken in the bus (0: not yet): the frames
        received before it are handled and their times in `last_times_us`."""
        return int(self._p.seen_us)

    def last_times_us(self, i: int) -> tuple[int, int]:
        """(last SYNC, last RPDO processed) of node i on the drive's clock [µs]; 0: none yet."""
        return int(self._p.last_sync_us[i]), int(self._p.last_rpdo_us[i])

    @property
    def outputs(self) -> tuple:
        o = self._p.outputs
        return (int(o[0]), int(o[1]), *o[2:8])

    @property
    def fmu_status(self) -> int:
        return int(self._p.fmu_status)


def node_config(node, profile) -> _Node:
    """What the loop must know of a DriveNode now."""
    n = _Node()
    n.operational = int(node.nmt_state == cia.OPERATIONAL)
    n.n_axes = len(node.axes)
    rpdo_id, tpdo_id = cia.rpdo1_id(node.node_id), cia.tpdo1_id(node.node_id)
    cws, tqs = profile.rpdo_fields[rpdo_id]
    pos_x, pos_y, stamp, echo = profile.tpdo_fields[tpdo_id]
    sw = profile.tpdo_statusword_offsets[tpdo_id]
    for a, axis in enumerate(node.axes):
        d = node.cia402[a]
        n.axis[a] = axis
        n.cw_in_force[a] = d.controlword
        n.torque_on[a] = int(d.torque_enabled)
        n.statusword[a] = d.statusword
        n.torque_offset[a], n.torque_max[a] = node.torque_limits(a)
        n.cw_off[a], n.tq_off[a] = cws[a], tqs[a]
        n.sw_off[a] = sw[axis]
        n.pos_off[a] = pos_x if axis == 0 else pos_y
    n.window_us = node.window_us
    n.tpdo_on = n.operational
    n.counted = int(node.values.get((cia.SYNC_COUNTER_OVERFLOW_VALUE, 0), 0) > 1)
    n.rpdo_id, n.tpdo_id = rpdo_id, tpdo_id
    n.rpdo_len, n.tpdo_len = profile.rpdo_struct.size, profile.tpdo_struct.size
    n.stamp_off = -1 if stamp is None else stamp
    n.echo_off = -1 if echo is None else echo
    return n


def fields(n: _Node) -> tuple:
    """A node's configuration as a comparable tuple."""
    out = []
    for name, _ in _Node._fields_:
        v = getattr(n, name)
        out.append(tuple(v) if isinstance(v, ctypes.Array) else v)
    return tuple(out)

"""The plant's SYNC answer in C (src/sync_answer.c): the TPDOs go out microseconds after the SYNC
comes, before any Python runs.

Realtime runs over hostbus only. The plant's loop arms one answer per SYNC (`arm`): the TPDO
frames as the Python path would encode them, less the position and the 0x1013 stamp, and the
FMU's outputs at the grid's time of that SYNC (the plant has stepped ahead to it), and the
cyclic RPDOs it may hold back. `wait` then blocks, polls and blocks again in C, without the
GIL, and returns the frames that came. A SYNC it may
answer it answers there and then: the position carried on to the SYNC's receive time exactly as
`Plant._extrapolated` does (the plant checks every answer against its own, `counts`
``sync_answer_mismatch``). Armed for it too (`arm_fmu`, FMI 2), it then steps the FMU through
the FMU's own functions as `Plant.on_sync` would: exactly to the SYNC, then ahead to the next
grid time with the torques of the RPDOs it held (`CStep`; checked by the plant,
``fmu_step_mismatch``). The rest of the SYNC's work (the RPDOs held for it, the record, the
telemetry) stays in Python, after the TPDOs are out.

It does not answer, and leaves the SYNC to the Python path, when the plant has not stepped ahead
(behind the grid, skipped ticks, faults injected), when a newer SYNC is queued behind it, when
its counter is not the one expected, or when a drive monitor may run out at its time.

The library is compiled with the C compiler the FMU build uses, once per source version, into
the FMU cache (plant_fmu.build.cache_dir()).
"""
from __future__ import annotations

import ctypes
import errno
import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import NamedTuple

from can import CanProtocol

from hil.can.hostbus import CANFD_BRS, CANFD_FDF, FD_PADDED, HostBus
from hil.errors import BusError

from .build import SRC_DIR, cache_dir

log = logging.getLogger("hil.plant")

SOURCE = SRC_DIR / "sync_answer.c"
MAX_TX, MAX_TPDO, MAX_RX = 16, 4, 64
NEVER_US = (1 << 63) - 1
CAN_EFF_FLAG, CAN_RTR_FLAG = 0x80000000, 0x40000000


class _Frame(ctypes.Structure):
    _fields_ = [("can_id", ctypes.c_uint32), ("len", ctypes.c_uint8), ("flags", ctypes.c_uint8),
                ("res", ctypes.c_uint8 * 2), ("data", ctypes.c_uint8 * 64)]


_i32, _i64, _d = ctypes.c_int32, ctypes.c_int64, ctypes.c_double


class _State(ctypes.Structure):
    """sa_state of src/sync_answer.c, field for field."""

    _fields_ = [("rx_fd", _i32), ("fd_ok", _i32), ("n_tx", _i32), ("tx_fd", _i32 * MAX_TX),
                ("wake_at", _d), ("poll_until", _d), ("block_until", _d),
                ("period_us", _i64), ("max_gap_us", _i64), ("resolution", _d),
                ("armed", _i32), ("at", _i64 * 9), ("spec", _d * 6),
                ("n_tpdo", _i32), ("tpdo_size", _i32 * MAX_TPDO), ("pos_off", (_i32 * 2) * MAX_TPDO),
                ("stamp_off", _i32 * MAX_TPDO), ("echo_off", _i32 * MAX_TPDO), ("tpdo", _Frame * MAX_TPDO),
                ("n_hold", _i32), ("hold_id", ctypes.c_uint32 * MAX_TPDO), ("hold_len", _i32 * MAX_TPDO),
                ("hold_cw_off", (_i32 * 2) * MAX_TPDO), ("hold_cw", (_i32 * 2) * MAX_TPDO),
                ("hold_window_us", _i64 * MAX_TPDO), ("last_sync_us", _i64),
                ("n_rx", _i32), ("more", _i32), ("malformed", _i32),
                ("rx", _Frame * MAX_RX), ("rx_ts", _d * MAX_RX), ("t_read", _d), ("sync_at", _i32),
                ("answered", _i32), ("latch_us", _i64), ("enc_x", _i32), ("enc_y", _i32),
                ("t_sent", _d), ("tx_errno", _i32 * MAX_TX),
                ("fmu_armed", _i32), ("n_out", _i32), ("fmu", ctypes.c_void_p),
                ("set_real", ctypes.c_void_p), ("get_real", ctypes.c_void_p), ("get_integer", ctypes.c_void_p),
                ("do_step", ctypes.c_void_p), ("vr_in", ctypes.c_uint32 * 4), ("vr_enc", ctypes.c_uint32 * 2),
                ("vr_out", ctypes.c_uint32 * 6), ("fmu_time", _d), ("k", _i64),
                ("grid_s", _d), ("period_s", _d), ("creep_s", _d), ("target", _i32 * 2),
                ("torque_offset", _i32 * 2), ("torque_max", _i32 * 2), ("volts_per_code", _d * 2),
                ("disturbance", _d * 2), ("hold_tq_off", (_i32 * 2) * MAX_TPDO), ("hold_axis", (_i32 * 2) * MAX_TPDO),
                ("stepped", _i32), ("fmu_status", _i32), ("exact_enc", _i32 * 2), ("ahead_enc", _i32 * 2),
                ("exact_out", _d * 6), ("ahead_out", _d * 6), ("inputs", _d * 4), ("grid_after", _d),
                ("ahead_due_us", _i64), ("ahead_h_us", _i64)]


# -ffp-contract=off: no fused multiply-add, so that the extrapolation rounds as Python's does
CFLAGS = ("-O2", "-fPIC", "-shared", "-ffp-contract=off")


def library_path() -> Path:
    digest = hashlib.sha256(SOURCE.read_bytes() + " ".join(CFLAGS).encode()).hexdigest()[:16]
    return cache_dir() / f"sync_answer_{digest}.so"


def build() -> Path:
    """The compiled library, built into the cache if it is not there yet; BusError if it cannot be."""
    path = library_path()
    if path.exists():
        return path
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        raise BusError("no C compiler (cc, gcc) on PATH")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=path.parent)
    os.close(fd)
    try:
        done = subprocess.run([cc, *CFLAGS, "-o", tmp, str(SOURCE), "-lm"],
                              capture_output=True, text=True, timeout=120)
        if done.returncode != 0:
            raise BusError(f"{SOURCE} did not compile: {done.stderr.strip()[-500:]}")
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def _load():
    lib = ctypes.CDLL(str(build()))
    lib.sa_wait.argtypes = (ctypes.POINTER(_State),)
    lib.sa_wait.restype = ctypes.c_int
    if lib.sa_size() != ctypes.sizeof(_State):
        raise BusError(f"{SOURCE}: sa_state is {lib.sa_size()} bytes in C, {ctypes.sizeof(_State)} here")
    return lib


class CStep(NamedTuple):
    """The FMU as C stepped it after its answer: `exact` the outputs at the SYNC (stepped exactly
    to it; None: not stepped, the SYNC was not after the grid's time), `ahead` (due µs, outputs,
    step µs) of the step ahead (None: not stepped), the step ahead's `inputs`, the grid after the
    SYNC and the FMU's time after both."""

    exact: tuple | None
    ahead: tuple | None
    inputs: tuple
    grid_s: float
    fmu_time: float


def _outputs(enc, out) -> tuple:
    return enc[0], enc[1], out[0], out[1], out[2], out[3], out[4], out[5]


class SyncAnswer:
    """The C answer on `bus` (a bare HostBus) for the TPDO layout of `profile`."""

    def __init__(self, bus: HostBus, period_us: int, max_gap_us: int, resolution: float):
        self.bus = bus
        self._lib = _load()
        s = self._s = _State()
        self._ref = ctypes.byref(s)
        s.rx_fd = bus.fileno()
        s.fd_ok = int(bus.protocol == CanProtocol.CAN_FD)
        s.period_us, s.max_gap_us, s.resolution = period_us, max_gap_us, resolution
        self._peers: tuple = ()
        self._malformed = 0
        self.steps_fmu = False

    def set_fmu(self, fmu, volts_per_code, period_s: float, creep_s: float) -> bool:
        """Step `fmu` (plant_fmu.fmu.GantryFMU) in C after each answer where `arm_fmu` arms it:
        True if it can (FMI 2), False if Python steps it."""
        hot = fmu.c_hot_path()
        if hot is None:
            return False
        s, fn = self._s, hot["functions"]
        s.fmu, s.set_real, s.get_real, s.get_integer, s.do_step = (hot["component"], fn["SetReal"], fn["GetReal"],
                                                                    fn["GetInteger"], fn["DoStep"])
        s.vr_in[:], s.vr_enc[:], s.n_out = hot["vr_in"], hot["vr_enc"], hot["n_out"]
        for i, vr in enumerate(hot["vr_out"]):
            s.vr_out[i] = vr
        s.volts_per_code[:] = volts_per_code
        s.period_s, s.creep_s = period_s, creep_s
        self._fmu = fmu
        self.steps_fmu = True
        return True

    def disarm(self) -> None:
        self._s.armed = self._s.fmu_armed = 0

    def set_frames(self, profile, frames) -> None:
        """The TPDOs to answer with: `frames` [(cob_id, data)] as the Python path would send them
        (position, stamp and SYNC counter echo to be filled in)."""
        s, fields = self._s, profile.tpdo_fields
        for i, (cob_id, data) in enumerate(frames):
            n = len(data)
            f = s.tpdo[i]
            f.can_id = cob_id
            if n > 8:
                f.len, f.flags = FD_PADDED[n], CANFD_FDF | CANFD_BRS
                data = bytes(data) + bytes(FD_PADDED[n] - n)
            else:
                f.len, f.flags = n, 0
            ctypes.memmove(f.data, data, len(data))
            s.tpdo_size[i] = 8 + f.len
            pos_x, pos_y, stamp, echo = fields[cob_id]
            s.pos_off[i][0] = -1 if pos_x is None else pos_x
            s.pos_off[i][1] = -1 if pos_y is None else pos_y
            s.stamp_off[i] = -1 if stamp is None else stamp
            s.echo_off[i] = -1 if echo is None else echo
        s.n_tpdo = len(frames)
        self._frames = frames

    def set_holds(self, holds, last_sync_us: int | None) -> None:
        """The RPDOs that may wait for the SYNC: `holds` [(cob_id, data bytes, controlword
        offsets, the controlwords in force, synchronous window µs or 0, target torque offsets, the
        gantry axis of each)]; `last_sync_us` the drives' clock at the last SYNC (None: none yet)."""
        s = self._s
        for i, (cob_id, size, offsets, words, window_us, torque_offsets, axes) in enumerate(holds):
            s.hold_id[i], s.hold_len[i], s.hold_window_us[i] = cob_id, size, window_us
            for a in (0, 1):
                local = a < len(offsets)
                s.hold_cw_off[i][a] = offsets[a] if local else -1
                s.hold_cw[i][a] = words[a] if local else 0
                s.hold_tq_off[i][a] = torque_offsets[a] if local else -1
                s.hold_axis[i][a] = axes[a] if local else -1
        s.n_hold = len(holds)
        s.last_sync_us = -1 if last_sync_us is None else last_sync_us

    def set_peers(self) -> None:
        """The channel's members now: where the TPDOs go."""
        s = self._s
        peers = self.bus.peer_sockets()
        if peers is self._peers:
            return
        self._peers = peers = peers[:MAX_TX]
        for i, (_, fd) in enumerate(self._peers):
            s.tx_fd[i] = fd
        s.n_tx = len(self._peers)

    def arm(self, expect_counter: int, echo: int, t0_us: int, last_latch_us: int, spec,
            check_at_us: int | None) -> None:
        """Answer the coming SYNC (with the frames and peers set): `expect_counter` its counter
        (-1: not checked), `echo` the counter the TPDOs echo, `spec` the plant's (due µs, outputs, outputs before, step µs) of its
        step ahead to the grid's time of that SYNC."""
        s = self._s
        due_us, out, before, h_us = spec
        s.at[:] = (expect_counter, t0_us, last_latch_us, due_us, h_us,
                   NEVER_US if check_at_us is None else check_at_us, out[0], out[1], echo)
        s.spec[:] = (out[2], out[3], out[4], out[5], before[4], before[5])
        s.armed = 1

    def arm_fmu(self, k: int, grid_s: float, disturbance, torque_offset, torque_max) -> None:
        """Step the FMU after the coming SYNC's answer (with the answer armed): `k` the cycle it
        opens, `grid_s` the plant's grid before it, `disturbance` (d_x, d_y) from it on, each
        axis's 0x60B2 and 0x6072; the targets in force follow with `set_targets`."""
        s = self._s
        s.k, s.grid_s, s.fmu_time = k, grid_s, self._fmu.time
        s.disturbance[:], s.torque_offset[:], s.torque_max[:] = disturbance, torque_offset, torque_max
        s.fmu_armed = 1

    def disarm_fmu(self) -> None:
        self._s.fmu_armed = 0

    def set_targets(self, x: int, y: int) -> None:
        """Each axis's target torque in force (the RPDOs the plant handled since the last SYNC)."""
        s = self._s
        s.target[0], s.target[1] = x, y

    def wait(self, wake_at: float, poll_until: float, block_until: float) -> list[tuple]:
        """Block until `wake_at`, poll until `poll_until`, block until `block_until` (wall-clock
        s): the frames that came [(cob_id, data, receive time)], [] if none; RPDOs held back
        for the SYNC first. After a SYNC (at `sync_at`), `answered` says whether its TPDOs went
        out (`answer()`)."""
        s = self._s
        s.wake_at, s.poll_until, s.block_until = wake_at, poll_until, block_until
        n = self._lib.sa_wait(self._ref)
        if s.malformed != self._malformed:
            self.bus.malformed += s.malformed - self._malformed
            self._malformed = s.malformed
        if n < 0:
            if n == -errno.EINTR:
                return []
            raise BusError(f"{self.bus.channel_info}: receive failed: {os.strerror(-n)}")
        if s.answered:
            for i, (name, _) in enumerate(self._peers):
                if s.tx_errno[i]:
                    self.bus.send_failed(name, s.tx_errno[i])
        out = []
        for i in range(n):
            f = s.rx[i]
            can_id = f.can_id
            arb = can_id & (0x1FFFFFFF if can_id & CAN_EFF_FLAG else 0x7FF)
            data = b"" if can_id & CAN_RTR_FLAG else ctypes.string_at(ctypes.addressof(f) + 8, f.len)
            out.append((arb, data, s.rx_ts[i]))
        return out

    @property
    def sync_at(self) -> int:
        """The index of the SYNC among the frames `wait` returned, -1 if none came."""
        return self._s.sync_at

    @property
    def answered(self) -> bool:
        return bool(self._s.answered)

    @property
    def more(self) -> bool:
        return bool(self._s.more)

    def answer(self) -> tuple:
        """(latch µs, enc_x, enc_y, read time, sent time, CStep or None) of the SYNC just
        answered; FMUError if a step of the FMU failed."""
        s = self._s
        step = None
        if s.fmu_status > 1:
            self._fmu._check("fmi2DoStep/fmi2GetReal after the SYNC's answer", s.fmu_status)
        stepped = s.stepped
        if stepped & 4:
            step = CStep(_outputs(s.exact_enc, s.exact_out) if stepped & 1 else None,
                         (s.ahead_due_us, _outputs(s.ahead_enc, s.ahead_out), s.ahead_h_us) if stepped & 2 else None,
                         tuple(s.inputs), s.grid_after, s.fmu_time)
            self._fmu.time = s.fmu_time
        return s.latch_us, s.enc_x, s.enc_y, s.t_read, s.t_sent, step


def for_plant(bus, cfg, period_us: int, max_gap_us: int, resolution: float) -> SyncAnswer | None:
    """The C answer for the plant's bus, or None (with the reason logged) where it does not apply:
    not realtime, not a bare hostbus (bus faults wrap it), faults injected, or no C compiler."""
    if cfg.mode != "realtime" or cfg.faults or not isinstance(bus, HostBus) or bus.filters:
        return None
    try:
        return SyncAnswer(bus, period_us, max_gap_us, resolution)
    except (BusError, OSError, subprocess.SubprocessError) as exc:
        log.warning("plant: SYNCs answered in Python (the C answer is not available: %s)", exc)
        return None


__all__ = ["SyncAnswer", "for_plant", "build", "library_path"]

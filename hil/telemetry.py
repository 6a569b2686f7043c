"""Telemetry over Zenoh: what the roles publish, how it is encoded, and loopback-only sessions.

Network
-------
Everything stays on the machine. Every session made here has multicast scouting and gossip
disabled and listens or connects only on ``tcp/127.0.0.1:PORT`` or a unix socket
(``unixsock-stream//tmp/hil-<run_id>.sock``). One process hosts the hub as a zenoh *router* (the
logger, by default listening on both ``DEFAULT_ENDPOINT`` and ``unix_endpoint(run_id)``); every
other process is a *client* with no listen endpoint. Zenoh's shared-memory transport is switched
off (``transport/shared_memory/enabled=false``): batches are a few KB, and a killed process would
leave ``/dev/shm`` segments behind.

Key expressions (``<run_id>``: one run, e.g. ``20261213-101500-dcarc-circle-1``)
-------------------------------------------------------------------------------
``hil/<run_id>/controller/cycles``  binary batches of controller per-cycle samples (schema below)
``hil/<run_id>/plant/cycles``       binary batches of plant per-cycle samples
``hil/<run_id>/events``             one JSON object per event, UTF-8, encoding application/json:
                                    ``{"kind": str, "role": str, "wall_ns": int, "samples": int,
                                    ...fields}``; ``samples`` is how many samples the role had
                                    pushed when it sent the event (so a receiver can tell samples
                                    lost at the end of a run). Kinds used by the bench: ``boot``,
                                    ``state`` (CiA 402 state changes), ``fault``, ``late`` (late
                                    frames), ``end`` (end of run: the role pushed its last sample)
``hil/<run_id>/alive/<role>``       liveliness token of each publishing role (``controller``,
                                    ``plant``); it disappears when the process closes its session
                                    or dies
``hil/<run_id>/info``               queryable: replies with the run configuration as JSON (the
                                    RunConfig dict plus ``run_id`` and ``started_unix_ns``)

Batch schema, version 1 (``hil/<run_id>/<role>/cycles``)
---------------------------------------------------------
A 20-byte little-endian header, ``struct`` format ``"<4sHBBIQ"``:

  ======  =====  ==========  ============================================
  offset  size   type        field
  ======  =====  ==========  ============================================
  0       4      bytes       magic ``b"HILT"``
  4       2      u16         schema version, 1
  6       1      u8          role: 0 controller, 1 plant
  7       1      u8          reserved, 0
  8       4      u32         n_samples
  12      8      u64         first_seq: sequence number of the first row
  ======  =====  ==========  ============================================

followed by exactly ``n_samples`` packed rows (no padding, no alignment, little-endian), so
``len(payload) == 20 + n_samples * itemsize``. Row fields in order (numpy type strings):

controller (itemsize 177 bytes)::

  seq <u8, k <u4, t <f8, enc_x <i4, enc_y <i4, cmd_x <i2, cmd_y <i2, u_x <f8, u_y <f8,
  xd <f8, yd <f8, eps_c <f8, eps_t <f8, theta_hat 8 x <f8, sync_ns <i8, wake_ns <i8,
  compute_ns <i8, sync_to_rpdo_ns <i8, overrun u1

plant (itemsize 105 bytes)::

  seq <u8, k <u4, t <f8, enc_x <i4, enc_y <i4, x <f8, y <f8, vx <f8, vy <f8,
  force_x <f8, force_y <f8, d_x <f8, d_y <f8, torque_x <i2, torque_y <i2,
  sync_period_s <f8, rpdo_late u1

``seq`` counts the role's samples from 0 and increases by one per row with no gaps on the sending
side; a receiver sees lost samples as a gap between batches (a batch dropped anywhere takes its
``n_samples`` sequence numbers with it). The other fields are ``hil.record.CONTROLLER_DTYPE`` and
``PLANT_DTYPE`` (see there for units). Decoding with plain numpy::

    magic, ver, role, _, n, first = struct.unpack_from("<4sHBBIQ", payload)
    rows = np.frombuffer(payload, dtype=ROW_DTYPE[role], count=n, offset=20)

A new field or a changed type bumps the version; receivers reject versions they do not know.
"""
from __future__ import annotations

import contextlib
import json
import os
import queue
import struct
import threading
import time
from typing import Any, Iterator

import numpy as np
import zenoh

from .record import CONTROLLER_DTYPE, PLANT_DTYPE

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
KEY_PREFIX = "hil"

SCHEMA_VERSION = 1
MAGIC = b"HILT"
HEADER = struct.Struct("<4sHBBIQ")
HEADER_SIZE = HEADER.size  # 20
ROLES = ("controller", "plant")
ROLE_CODES = {"controller": 0, "plant": 1}

TELEMETRY_DTYPES: dict[str, np.dtype] = {
    "controller": np.dtype([("seq", "<u8")] + CONTROLLER_DTYPE.descr),
    "plant": np.dtype([("seq", "<u8")] + PLANT_DTYPE.descr),
}
SOURCE_DTYPES = {"controller": CONTROLLER_DTYPE, "plant": PLANT_DTYPE}


# -- keys ------------------------------------------------------------------------------------

def cycles_key(run_id: str, role: str) -> str:
    return f"{KEY_PREFIX}/{run_id}/{role}/cycles"


def events_key(run_id: str) -> str:
    return f"{KEY_PREFIX}/{run_id}/events"


def alive_key(run_id: str, role: str) -> str:
    return f"{KEY_PREFIX}/{run_id}/alive/{role}"


def info_key(run_id: str) -> str:
    return f"{KEY_PREFIX}/{run_id}/info"


def parse_key(key: str) -> tuple[str, str] | None:
    """``hil/<run_id>/<rest>`` -> (run_id, rest), or None for other keys."""
    parts = str(key).split("/", 2)
    if len(parts) != 3 or parts[0] != KEY_PREFIX:
        return None
    return parts[1], parts[2]


class TelemetryError(OSError):
    """A session could not be opened (no hub to connect to, an endpoint already taken)."""


# -- configuration ---------------------------------------------------------------------------

def unix_endpoint(run_id: str) -> str:
    """A unix-socket endpoint for one run, under /tmp (the socket file is removed on close)."""
    safe = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in str(run_id))
    return f"unixsock-stream//tmp/hil-{safe}.sock"


def unix_socket_path(endpoint: str) -> str | None:
    """The file of a ``unixsock-stream/PATH`` endpoint, else None."""
    proto, _, addr = str(endpoint).partition("/")
    return addr.split("#", 1)[0] if proto == "unixsock-stream" else None


def remove_unix_socket(endpoint: str) -> None:
    """Remove the socket file and zenoh's ``.lock`` beside it, which a router killed with SIGKILL
    leaves behind (a clean close removes both). Only call it when that router is gone."""
    path = unix_socket_path(endpoint)
    if path:
        for p in (path, path + ".lock"):
            try:
                os.unlink(p)
            except FileNotFoundError:
                pass


def _check_local(endpoints: list[str]) -> list[str]:
    """Refuse any endpoint that is not tcp/127.0.0.1 (or [::1], localhost) or a unix socket."""
    out = []
    for ep in endpoints:
        ep = str(ep)
        proto, sep, addr = ep.partition("/")
        if not sep:
            raise ValueError(f"endpoint {ep!r}: expected PROTO/ADDRESS, e.g. {DEFAULT_ENDPOINT}")
        if proto == "unixsock-stream":
            pass
        elif proto == "tcp":
            host = addr.split("#", 1)[0].rsplit(":", 1)[0]
            if host not in ("127.0.0.1", "[::1]", "localhost"):
                raise ValueError(f"endpoint {ep!r}: telemetry stays on this machine; use "
                                 "tcp/127.0.0.1:PORT or unixsock-stream//PATH")
        else:
            raise ValueError(f"endpoint {ep!r}: only tcp/127.0.0.1:PORT and unixsock-stream//PATH "
                             "are allowed")
        out.append(ep)
    return out


def _base_config(mode: str) -> zenoh.Config:
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("scouting/gossip/enabled", "false")
    cfg.insert_json5("transport/shared_memory/enabled", "false")
    return cfg


def router_config(listen: list[str]) -> zenoh.Config:
    """A router that listens on `listen` only (loopback/unix), no scouting, no gossip, no SHM."""
    cfg = _base_config("router")
    cfg.insert_json5("listen/endpoints", json.dumps(_check_local(list(listen))))
    cfg.insert_json5("connect/endpoints", "[]")
    return cfg


def client_config(connect: list[str]) -> zenoh.Config:
    """A client that connects to `connect` (loopback/unix) and listens on nothing."""
    if not connect:
        raise ValueError("client_config: give at least one endpoint to connect to")
    cfg = _base_config("client")
    cfg.insert_json5("connect/endpoints", json.dumps(_check_local(list(connect))))
    cfg.insert_json5("listen/endpoints", "[]")
    return cfg


def open_session(mode: str = "client", endpoints: list[str] | None = None) -> zenoh.Session:
    """Open a loopback-only session: mode "router" listens on `endpoints`, "client" connects."""
    endpoints = list(endpoints or [DEFAULT_ENDPOINT])
    if mode not in ("router", "client"):
        raise ValueError(f"mode: {mode!r} must be 'router' or 'client'")
    cfg = router_config(endpoints) if mode == "router" else client_config(endpoints)
    try:
        return zenoh.open(cfg)
    except zenoh.ZError as exc:
        if mode == "client":
            raise TelemetryError(f"no telemetry hub at {', '.join(endpoints)} (is a logger or "
                                 f"`hil run` up?): {str(exc).split(' at ')[0]}") from None
        raise TelemetryError(f"cannot listen on {', '.join(endpoints)} (another run's hub?): "
                             f"{str(exc).split(' at ')[0]}") from None


@contextlib.contextmanager
def session(mode: str = "client", endpoints: list[str] | None = None) -> Iterator[zenoh.Session]:
    """``with telemetry.session("client", [ep]) as s:`` -- closes the session on the way out."""
    s = open_session(mode, endpoints)
    try:
        yield s
    finally:
        s.close()


# -- batch codec -----------------------------------------------------------------------------

def encode_batch(role: str, rows: np.ndarray) -> bytes:
    """Header + rows (TELEMETRY_DTYPES[role]; ``first_seq`` is ``rows["seq"][0]``)."""
    try:
        code = ROLE_CODES[role]
    except KeyError:
        raise ValueError(f"role: {role!r} is not one of {', '.join(ROLES)}") from None
    dtype = TELEMETRY_DTYPES[role]
    rows = np.ascontiguousarray(rows)
    if rows.dtype != dtype:
        raise ValueError(f"rows: dtype does not match TELEMETRY_DTYPES[{role!r}]")
    first = int(rows["seq"][0]) if rows.size else 0
    return HEADER.pack(MAGIC, SCHEMA_VERSION, code, 0, rows.size, first) + rows.tobytes()


def decode_batch(payload: bytes) -> tuple[str, np.ndarray]:
    """(role, rows) from a batch; ValueError naming the problem (magic, version, role, size).

    The rows are a read-only view of `payload` (copy them to keep or modify)."""
    payload = bytes(payload) if not isinstance(payload, (bytes, bytearray, memoryview)) else payload
    if len(payload) < HEADER_SIZE:
        raise ValueError(f"telemetry batch: {len(payload)} bytes, shorter than the "
                         f"{HEADER_SIZE}-byte header")
    magic, version, code, _reserved, n, first = HEADER.unpack_from(payload)
    if magic != MAGIC:
        raise ValueError(f"telemetry batch: bad magic {magic!r}, expected {MAGIC!r}")
    if version != SCHEMA_VERSION:
        raise ValueError(f"telemetry batch: schema version {version}, this bench reads "
                         f"{SCHEMA_VERSION}")
    if code >= len(ROLES):
        raise ValueError(f"telemetry batch: unknown role code {code}")
    role = ROLES[code]
    dtype = TELEMETRY_DTYPES[role]
    expected = HEADER_SIZE + n * dtype.itemsize
    if len(payload) != expected:
        raise ValueError(f"telemetry batch: size {len(payload)} bytes, the header says {n} "
                         f"{role} samples = {expected} bytes")
    rows = np.frombuffer(payload, dtype=dtype, count=n, offset=HEADER_SIZE)
    if n and int(rows["seq"][0]) != first:
        raise ValueError(f"telemetry batch: first_seq {first} in the header, {int(rows['seq'][0])} "
                         "in the first row")
    return role, rows


def strip_seq(rows: np.ndarray, role: str) -> np.ndarray:
    """Telemetry rows -> hil.record rows (CONTROLLER_DTYPE / PLANT_DTYPE), a copy."""
    src = SOURCE_DTYPES[role]
    out = np.empty(rows.size, src)
    for name in src.names:
        out[name] = rows[name]
    return out


# -- publisher -------------------------------------------------------------------------------

_STOP = object()


class Publisher:
    """One role's telemetry: per-cycle samples in batches, events, liveliness, run info.

    ``push(row)`` is the hot path (one call per control cycle): it copies the row into a
    preallocated batch and, when the batch is full, hands it to a sender thread through a bounded
    queue with ``put_nowait``. It never waits for the network; when the queue is full the batch is
    dropped and counted in ``dropped_samples``. The sender encodes and publishes with congestion
    control BLOCK in that thread only (see below), so zenoh never drops a batch silently.

    `row` is a tuple in ``hil.record`` field order (CONTROLLER_DTYPE or PLANT_DTYPE, without seq).
    Not thread-safe: push from one thread.
    """

    def __init__(self, session: zenoh.Session, run_id: str, role: str, batch: int = 50,
                 max_pending: int = 64, sender_priority: int | None = None):
        if role not in ROLE_CODES:
            raise ValueError(f"role: {role!r} is not one of {', '.join(ROLES)}")
        if batch < 1 or max_pending < 1:
            raise ValueError("batch and max_pending must be at least 1")
        self.session, self.run_id, self.role = session, run_id, role
        self.batch = int(batch)
        self.dtype = TELEMETRY_DTYPES[role]
        self.dropped_samples = 0       # batches the queue had no room for (push side)
        self.send_errors = 0           # samples whose put() raised (sender side)
        self.dropped_events = 0
        self.sent_samples = 0
        self.sent_batches = 0
        self.started_unix_ns = time.time_ns()
        self._seq = 0
        self._i = 0
        self._pool: list[np.ndarray] = [np.zeros(self.batch, self.dtype) for _ in range(4)]
        self._buf = self._pool.pop()
        self._queue: queue.Queue = queue.Queue(maxsize=max_pending)
        # BLOCK, in the sender thread only: when the hub is slow the sender waits, the bounded
        # queue in front of it absorbs up to max_pending batches, and only a full queue drops (and
        # counts) at push. With DROP, zenoh discarded batches silently whenever the logger was
        # starved of CPU by the real-time loops.
        self._pub = session.declare_publisher(cycles_key(run_id, role),
                                              congestion_control=zenoh.CongestionControl.BLOCK)
        self._events_key = events_key(run_id)
        self._token = session.liveliness().declare_token(alive_key(run_id, role))
        self._queryable = None
        self._info: bytes | None = None
        self._closed = False
        # A realtime role gives the sender thread a SCHED_FIFO priority above its loops: preempted
        # while it holds the GIL, it would stall the loop that waits for the GIL.
        self.sender_priority = sender_priority
        self._sender = threading.Thread(target=self._send_loop, name=f"telemetry-{role}", daemon=True)
        self._sender.start()

    @property
    def pushed_samples(self) -> int:
        return self._seq

    # the hot path
    def push(self, row: tuple) -> None:
        i = self._i
        self._buf[i] = (self._seq, *row)
        self._seq += 1
        i += 1
        if i == self.batch:
            self._handoff(self._buf, i)
            i = 0
        self._i = i

    def _handoff(self, buf: np.ndarray, n: int) -> None:
        self._i = 0
        try:
            self._queue.put_nowait((buf, n))
        except queue.Full:
            self.dropped_samples += n
            return  # keep the same buffer: it is free again
        self._buf = self._pool.pop() if self._pool else np.zeros(self.batch, self.dtype)

    def _send_loop(self) -> None:
        if self.sender_priority:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.sender_priority))
            except OSError:
                pass
        self._send_loop_body()

    def _send_loop_body(self) -> None:
        while True:
            item = self._queue.get()
            try:
                if item is _STOP:
                    return
                if isinstance(item, threading.Event):
                    item.set()
                    continue
                if isinstance(item, bytes):  # an event, JSON
                    try:
                        self.session.put(self._events_key, item, encoding="application/json",
                                         congestion_control=zenoh.CongestionControl.BLOCK)
                    except Exception:
                        self.dropped_events += 1
                    continue
                buf, n = item
                payload = encode_batch(self.role, buf[:n])
                try:
                    self._pub.put(payload)
                    self.sent_samples += n
                    self.sent_batches += 1
                except Exception:  # session closed, or zenoh refused
                    self.send_errors += n
                if len(self._pool) < 8:
                    self._pool.append(buf)
            finally:
                self._queue.task_done()

    def flush(self, timeout: float = 2.0) -> bool:
        """Send the partial batch and wait (up to `timeout`) until the sender has published
        everything queued so far. Not for the hot path. Returns False on timeout."""
        if self._closed:
            return True
        if self._i:
            n = self._i
            self._i = 0
            try:
                self._queue.put((self._buf, n), timeout=timeout)
                self._buf = self._pool.pop() if self._pool else np.zeros(self.batch, self.dtype)
            except queue.Full:
                self.dropped_samples += n
                return False
        done = threading.Event()
        try:
            self._queue.put(done, timeout=timeout)
        except queue.Full:
            return False
        return done.wait(timeout)

    def event(self, kind: str, **fields: Any) -> None:
        """Publish a JSON event on ``hil/<run_id>/events``. It never waits: the partial batch and
        the event go to the sender thread in that order, so the samples pushed before the event
        are published before it (events use congestion control BLOCK, in the sender thread; a
        full queue drops the event and counts it in ``dropped_events``; only kind "end" waits up
        to 1 s for room in the queue). Call `flush` or `close`
        to wait until it is out. Costs a json.dumps: keep it out of the per-cycle path."""
        if self._i:
            self._handoff(self._buf, self._i)
        msg = {"kind": str(kind), "role": self.role, "wall_ns": time.time_ns(),
               "samples": self._seq}
        msg.update(fields)
        payload = json.dumps(msg, default=_json_default).encode()
        try:
            if kind == "end":  # the one event the logger must see: wait (briefly) for room
                self._queue.put(payload, timeout=1.0)
            else:
                self._queue.put_nowait(payload)
        except queue.Full:
            self.dropped_events += 1

    def serve_info(self, config: dict) -> None:
        """Answer queries on ``hil/<run_id>/info`` with `config` as JSON."""
        info = dict(config)
        info.setdefault("run_id", self.run_id)
        info.setdefault("started_unix_ns", self.started_unix_ns)
        self._info = json.dumps(info, default=_json_default).encode()
        if self._queryable is None:
            self._queryable = self.session.declare_queryable(info_key(self.run_id), self._reply_info)

    def _reply_info(self, query) -> None:
        if self._info is not None:
            query.reply(info_key(self.run_id), self._info, encoding="application/json")

    def stats(self) -> dict:
        return {"pushed_samples": self._seq, "sent_samples": self.sent_samples,
                "sent_batches": self.sent_batches, "dropped_samples": self.dropped_samples,
                "send_errors": self.send_errors, "dropped_events": self.dropped_events}

    def close(self, timeout: float = 2.0) -> None:
        """Flush, stop the sender thread, undeclare everything (the session stays open)."""
        if self._closed:
            return
        self.flush(timeout)
        self._closed = True
        try:
            self._queue.put(_STOP, timeout=timeout)
        except queue.Full:
            pass
        self._sender.join(timeout)
        for obj in (self._queryable, self._token, self._pub):
            if obj is not None:
                try:
                    obj.undeclare()
                except Exception:
                    pass

    def __enter__(self) -> "Publisher":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _json_default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    return str(obj)

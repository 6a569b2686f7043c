"""`hil logger`: record a run's telemetry into one MCAP file, then write its report.

The logger either hosts the hub (a zenoh router listening on loopback/unix endpoints, the default)
or joins one as a client. It subscribes to ``hil/<run_id>/**`` and to the liveliness tokens
``hil/<run_id>/alive/*`` and writes everything to ``OUT/recording.mcap``:

  ====================  ==============================================================
  channel               messages (JSON, with a JSON Schema; Foxglove and PlotJuggler)
  ====================  ==============================================================
  /controller/cycles    one per controller sample: the fields of
                        hil.telemetry.TELEMETRY_DTYPES["controller"] (theta_hat an array
                        of 8, null where NaN)
  /plant/cycles         one per plant sample (TELEMETRY_DTYPES["plant"])
  /events               the roles' events as published, plus the logger's own: ``alive``
                        / ``gone`` (liveliness), ``logger_stats`` (last message)
  /info                 the run configuration (given to the logger, or queried from
                        ``hil/<run_id>/info``)
  ====================  ==============================================================

Sample messages carry log_time = (wall clock at the first sample) + t, so plots over log time
follow the simulated time; publish_time is the wall clock at reception.

Chunks are zstd-compressed, at most 1 MiB uncompressed, and flushed to the file at least every
0.2 s, so a logger killed with SIGKILL loses at most that much; `hil.report.read_recording`
reads a file without its summary up to the last complete chunk.

The zenoh callbacks only check, decode and enqueue; a writer thread does the JSON and the file.

What is recorded is checked first; whatever fails is not recorded but counted by reason
(``rejected`` in the ``logger_stats`` event, and so in indexes.json) and logged with its key
(the first `LOG_FIRST` of each reason; after that only counted):

  batches  the key names a role; magic, schema version, the role in the header is the key's,
           reserved byte 0, at least one row, a size that matches n_samples, first_seq equal to
           the first row's seq and consecutive seqs; then against the role's stream: a batch that
           overlaps or rewinds what was recorded, or comes after the role's end event, or lies
           beyond twice the run's cycles, is rejected (a gap is a loss: counted, and recorded as
           such)
  events   JSON object of at most 64 KiB; ``kind`` one of EVENT_FIELDS, ``role`` one of the
           roles, ``wall_ns`` and ``samples`` non-negative integers, the kind's fields of their
           types; ``samples`` not below what was recorded of that role or announced before; none
           after the role's end event
  tokens   ``hil/<run>/alive/<role>`` for a role of the bench
  keys     nothing else is published in a run

With credentials (hil.telemetry.auth) the logger hosts an authenticated hub: only the run's roles
can publish at all, and an external subscriber reads through a public relay without any.

A run ends on the roles' liveliness tokens and their (checked) ``end`` events only: when the
controller's ``end`` event has arrived and then the plant's (or the plant's token is gone, or no
plant was ever there for `idle_end_s`), when a role's token disappears without an end event (it
died), on SIGINT/SIGTERM, or after `timeout`. The logger then waits until nothing has arrived
for `idle_end_s` (at most `drain_max_s`), finishes the file, and computes indexes.json,
report.md and the plots from the file (`hil.report.write_report`). Each role's end event gives
its pushed sample count (``samples``; the controller's also ``cycles``); ``end_check`` in
``logger_stats`` compares it with what was recorded (a shortfall is also in lost_samples).
"""
from __future__ import annotations

import argparse
import ctypes
import ctypes.util
import json
import logging
import os
import queue
import signal
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import orjson

from hil.command import exit_now, module_main
from hil.errors import RecordingError
from hil.extras import has
from hil.plots import pyplot
from hil.telemetry.auth import (
    client_settings,
    load_credentials,
)
from hil.telemetry.codec import (
    HEADER,
    HEADER_SIZE,
    KEY_PREFIX,
    MAGIC,
    ROLES,
    SCHEMA_VERSION,
    TELEMETRY_DTYPES,
    info_key,
    parse_key,
    undeclare_all,
)
from hil.telemetry.hub import open_hub
from hil.telemetry.session import DEFAULT_ENDPOINT, open_session, unix_endpoint

if TYPE_CHECKING:  # zenoh and mcap are imported where they are used: the CLI's parser imports this module
    import zenoh
    from mcap.writer import Writer

log = logging.getLogger("hil.telemetry.logger")

CHUNK_SIZE = 1024 * 1024
# SIGKILL loses at most this much of the recording (the roles keep their own records). Each chunk
# leaves an index entry in memory until the file is finished: 256 KiB chunks flushed every 0.05 s
# (20 a second at 0.2 ms) kept 0.7 MB a minute, 1 MiB every 0.2 s a quarter of that.
FLUSH_EVERY_S = 0.2
END_EVENT_GRACE_S = 0.2  # a role's liveliness gone: how long its end event may still be on its way
TOPICS = {"controller": "/controller/cycles", "plant": "/plant/cycles"}
TRIM_EVERY_S = 2.0  # hand freed heap back to the OS (glibc malloc_trim), see _trimmer
PAGE_SIZE = os.sysconf("SC_PAGE_SIZE")
MEMORY_POINTS = 512  # (t, RSS, queue) samples kept of the logger's own memory (thinned by halves)
LOG_FIRST = 3                  # rejections logged per reason; the rest only counted
MAX_EVENT_BYTES = 64 * 1024
# The event kinds the roles publish, and the types of their fields (each optional).
EVENT_FIELDS: dict[str, dict[str, tuple]] = {
    "boot": {"nodes": (list,), "bus": (str, type(None))},
    "state": {"state": (str,), "nodes": (list,), "tpdo_stamped": (bool,)},
    "fault": {"error": (str,), "node": (int,), "code": (int,), "reason": (str,), "cycle": (int, type(None))},
    "late": {"frame": (str,), "cycle": (int,)},
    "envelope": {"cycle": (int,), "reason": (str,)},
    "end": {"cycles": (int,), "clean": (bool,), "counts": (dict,), "outcome": (str,)},
    # hil.faults: an injection (by a role's bus layer or the drive simulator) and a detection
    "fault_injected": {"fault": (str,), "fault_kind": (str,), "cycle": (int,)},
    "detected": {"by": (str,), "what": (str,), "cycle": (int,), "t_wall": (float,)},
    "drive_reset": {"node": (int,), "cycle": (int,)},
}


class Rejected(Exception):
    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason, self.detail = reason, detail


def _typed(value, types: tuple) -> bool:
    if isinstance(value, bool) and bool not in types:
        return False
    return isinstance(value, types)


def _count(value) -> bool:
    return _typed(value, (int,)) and value >= 0


def check_batch(key_role: str, payload: bytes) -> np.ndarray:
    """The rows of a batch that came on ``hil/<run>/<key_role>/cycles``; Rejected names what is
    wrong with it (the batch alone; its place in the role's stream is the logger's check)."""
    if key_role not in ROLES:
        raise Rejected("batch/key", f"{key_role!r} is not a role")
    if len(payload) < HEADER_SIZE:
        raise Rejected("batch/short", f"{len(payload)} bytes, shorter than the {HEADER_SIZE}-byte header")
    magic, version, code, reserved, n, first = HEADER.unpack_from(payload)
    if magic != MAGIC:
        raise Rejected("batch/magic", f"magic {magic!r}")
    if version != SCHEMA_VERSION:
        raise Rejected("batch/version", f"schema version {version}, not {SCHEMA_VERSION}")
    if code >= len(ROLES) or ROLES[code] != key_role:
        raise Rejected("batch/role", f"role code {code} on the {key_role}'s key")
    if reserved:
        raise Rejected("batch/header", f"reserved byte {reserved}, not 0")
    if n == 0:
        raise Rejected("batch/empty", "no rows")
    dtype = TELEMETRY_DTYPES[key_role]
    if len(payload) != HEADER_SIZE + n * dtype.itemsize:
        raise Rejected("batch/size", f"{len(payload)} bytes for {n} {key_role} samples "
                                     f"({HEADER_SIZE + n * dtype.itemsize} expected)")
    rows = np.frombuffer(payload, dtype=dtype, count=n, offset=HEADER_SIZE)
    seq = rows["seq"]
    if int(seq[0]) != first or (n > 1 and bool(np.any(np.diff(seq) != 1))):
        raise Rejected("batch/seq", f"first_seq {first}, rows' seq {int(seq[0])}..{int(seq[-1])} "
                                    "not consecutive from it")
    return rows


# -- JSON for MCAP ---------------------------------------------------------------------------

def _json_type(dt: np.dtype) -> dict:
    base = dt.base if dt.shape else dt
    kind = "integer" if base.kind in "iu" else "number"
    if dt.shape:
        return {"type": "array", "items": {"type": [kind, "null"]}, "minItems": int(np.prod(dt.shape)),
                "maxItems": int(np.prod(dt.shape))}
    return {"type": [kind, "null"]} if kind == "number" else {"type": kind}


def json_schema(role: str) -> dict:
    """JSON Schema of one sample message of `role` (field names of TELEMETRY_DTYPES[role])."""
    dtype = TELEMETRY_DTYPES[role]
    return {"title": f"hil.{role}.cycle", "type": "object",
            "properties": {n: _json_type(dtype.fields[n][0]) for n in dtype.names},
            "required": list(dtype.names)}


EVENT_SCHEMA = {"title": "hil.event", "type": "object",
                "properties": {"kind": {"type": "string"}, "role": {"type": "string"},
                               "wall_ns": {"type": "integer"}, "samples": {"type": "integer"}},
                "required": ["kind"]}
INFO_SCHEMA = {"title": "hil.info", "type": "object"}


def rows_to_json(rows: np.ndarray) -> list[bytes]:
    """One JSON object per row; NaN and infinities become null (JSON has neither; orjson does
    this itself). orjson, not json: 6 µs a controller row instead of 18, which the writer needs
    to keep up with two roles at 5 kHz on a loaded 2-core machine."""
    names = rows.dtype.names
    dumps = orjson.dumps
    return [dumps(dict(zip(names, values))) for values in zip(*(rows[n].tolist() for n in names))]


def _rss_mb() -> float | None:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * (PAGE_SIZE / 1e6)
    except (OSError, ValueError, IndexError):
        return None


def _trimmer():
    """glibc's malloc_trim(0), or a no-op elsewhere. A backlog of batches (the roles at 5 kHz
    while the realtime roles hold both CPUs) is freed once written, but glibc keeps the freed
    pages of its arenas (zenoh's threads each have one), so the logger's RSS would climb by a
    few MB a minute with every backlog although nothing stays alive."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        trim = libc.malloc_trim
    except (OSError, AttributeError):
        return lambda: None
    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    return lambda: trim(0)


# -- the logger ------------------------------------------------------------------------------

def end_of_run(now: float, *, end_seen: dict[str, float], gone: dict[str, float], ever_alive: set[str],
               idle_end_s: float, stop_reason: str | None = None) -> str | None:
    """The rule by which a logger decides that the run has ended: why, or None while it goes on.
    `end_seen` and `gone`: when (time.monotonic) each role's end event came and its liveliness
    token went; `ever_alive`: the roles whose token was ever seen. A function of its arguments
    alone, so that the rule can be checked at chosen times without a session."""
    if stop_reason:
        return stop_reason
    # liveliness travels at a higher priority than data: give a late end event a moment
    t_end = end_seen.get("controller")
    if t_end is not None:
        if "plant" in end_seen:
            return "end of run (controller and plant end events)"
        if "plant" in gone:
            if now - gone["plant"] >= END_EVENT_GRACE_S:
                return "end of run (controller end event, plant left)"
            return None
        if "plant" not in ever_alive and now - t_end >= idle_end_s:
            return "end of run (controller end event; no plant)"
    died = [r for r in gone if r not in end_seen and now - gone[r] >= END_EVENT_GRACE_S]
    if died:
        role = min(died, key=gone.get)
        return f"{role} left without an end event (liveliness token gone: it died)"
    return None


class Logger:
    """Record ``hil/<run_id>/**`` into ``out_dir/recording.mcap``.

    listen: router mode on these endpoints (default [DEFAULT_ENDPOINT, unix_endpoint(run_id)]);
    connect: client mode to these endpoints instead. Give one or the other.
    credentials: the run's credentials file (hil.telemetry.auth; default the config's
    ``telemetry_credentials``). In router mode the logger then hosts the authenticated hub on the
    unix endpoints of `listen` (each in a private directory), where only the roles' users may
    publish, and a read-only public relay on the tcp endpoints; in client mode it logs in as the
    ``logger`` user. Without credentials the hub is open to every local process (the checks
    below still hold).
    """

    def __init__(self, run_id: str, out_dir: Path, config: dict | None = None,
                 listen: list[str] | None = None, connect: list[str] | None = None,
                 idle_end_s: float = 0.5, drain_max_s: float = 3.0,
                 chunk_size: int = CHUNK_SIZE, flush_every_s: float = FLUSH_EVERY_S,
                 credentials: str | Path | None = None):
        if listen and connect:
            raise ValueError("Logger: give listen (host the hub) or connect (join one), not both")
        self.run_id = str(run_id)
        self.out_dir = Path(out_dir)
        self.config = dict(config) if config is not None else None
        if self.config is not None:
            self.config.setdefault("run_id", self.run_id)
        if connect:
            self.mode, self.endpoints = "client", list(connect)
        else:
            self.mode = "router"
            self.endpoints = list(listen) if listen else [DEFAULT_ENDPOINT, unix_endpoint(run_id)]
        self.idle_end_s, self.drain_max_s = idle_end_s, drain_max_s
        self.chunk_size, self.flush_every_s = chunk_size, flush_every_s
        self.path = self.out_dir / "recording.mcap"
        if credentials is None and self.config is not None:
            credentials = self.config.get("telemetry_credentials")
        self.credentials = Path(credentials) if credentials else None
        self.access = "open"
        self._hub = None  # the hub this logger hosts (router mode)
        self.rejected: dict[str, int] = {}
        self._ends: dict[str, dict] = {}
        self._announced = {r: 0 for r in ROLES}
        self._seq_limit = self._limit(self.config)

        self._q: queue.Queue = queue.Queue()
        self.queue_high_water = 0
        # the logger's own memory, sampled by the writer after each trim: [t_s, rss_mb, queued];
        # RSS with nothing queued is what the logger keeps (hil bench --soak fits that)
        self.memory: list[list] = []
        self.received_batches = {r: 0 for r in ROLES}
        self.received_samples = {r: 0 for r in ROLES}
        self.gaps = {r: 0 for r in ROLES}          # live view; the report recounts from the file
        self.decode_errors = 0
        self.events_received = 0
        self._next_seq: dict[str, int | None] = {r: None for r in ROLES}
        self._lock = threading.Lock()
        self._last_rx = time.monotonic()
        self._last_sample = {r: 0.0 for r in ROLES}
        self._end_seen: dict[str, float] = {}
        self._alive: set[str] = set()
        self._ever_alive: set[str] = set()
        self._gone: dict[str, float] = {}
        self._stop_reason: str | None = None
        self._stop = threading.Event()
        self.end_reason: str | None = None
        self._info_queried = False
        self._session = None
        self._subs: list = []
        self._writer_thread: threading.Thread | None = None
        self._file = None
        self._mcap: Writer | None = None
        self._started = False
        self._closed = False
        self._t_base_ns: int | None = None
        self._t0: float | None = None

    @staticmethod
    def _limit(config: dict | None) -> int | None:
        """Sequence numbers a role cannot reach in this run: twice its cycles (the plant pushes
        one more than the controller), None when the run's length is not known."""
        try:
            cycles = float(config["duration"]) / float(config["period"])
        except (TypeError, KeyError, ValueError, ZeroDivisionError):
            return None
        return 2 * int(cycles) + 1000 if np.isfinite(cycles) else None

    # -- lifecycle
    def _open(self):
        if self.credentials is not None:
            self.access = "authenticated"
        if self.mode == "client":
            if self.credentials is None:
                return open_session("client", self.endpoints)
            creds = load_credentials(self.credentials, self.run_id)
            return open_session("client", self.endpoints, settings=client_settings(creds, "logger"))
        self._hub = open_hub(self.run_id, self.endpoints, self.credentials)
        return self._hub.session

    def _close_relay(self) -> None:
        if self._hub is not None:
            self._hub.close()
            self._hub = None

    def start(self) -> Logger:
        if self._started:
            return self
        self._session = self._open()  # fails before any file exists
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")  # noqa: SIM115 - the MCAP writer's, until close()
        from mcap.writer import CompressionType, Writer

        self._mcap = Writer(self._file, chunk_size=self.chunk_size, compression=CompressionType.ZSTD)
        self._mcap.start(profile="", library="hil-bench logger")
        self._channels = {}
        for role, topic in TOPICS.items():
            sid = self._mcap.register_schema(f"hil.{role}.cycle", "jsonschema",
                                             json.dumps(json_schema(role)).encode())
            self._channels[role] = self._mcap.register_channel(
                topic, "json", sid, {"schema_version": str(SCHEMA_VERSION)})
        sid = self._mcap.register_schema("hil.event", "jsonschema", json.dumps(EVENT_SCHEMA).encode())
        self._channels["events"] = self._mcap.register_channel("/events", "json", sid)
        sid = self._mcap.register_schema("hil.info", "jsonschema", json.dumps(INFO_SCHEMA).encode())
        self._channels["info"] = self._mcap.register_channel("/info", "json", sid)
        self._mcap.add_metadata("hil", {"run_id": self.run_id, "mode": self.mode, "access": self.access,
                                        "endpoints": json.dumps(self.endpoints)})
        self._writer_thread = threading.Thread(target=self._write_loop, name="mcap-writer", daemon=True)
        self._writer_thread.start()
        if self.config is not None:
            self._enqueue(("info", json.dumps(self.config, default=str).encode(), time.time_ns()))
        self._started = True
        prefix = f"{KEY_PREFIX}/{self.run_id}"
        self._subs.append(self._session.declare_subscriber(f"{prefix}/**", self._on_sample))
        self._subs.append(self._session.liveliness().declare_subscriber(
            f"{prefix}/alive/*", self._on_alive, history=True))
        return self

    def _enqueue(self, item) -> None:
        self._q.put(item)
        n = self._q.qsize()
        if n > self.queue_high_water:
            self.queue_high_water = n

    # -- zenoh callbacks: check, decode, hand off, keep the end-of-run state
    def _reject(self, reason: str, key: str, detail: str) -> None:
        with self._lock:
            n = self.rejected[reason] = self.rejected.get(reason, 0) + 1
        if n <= LOG_FIRST:
            log.warning("rejected %s on %s: %s%s", reason, key, detail,
                        f" (from now on, {reason} is only counted)" if n == LOG_FIRST else "")

    def _on_sample(self, sample: zenoh.Sample) -> None:
        now_wall, now = time.time_ns(), time.monotonic()
        key = str(sample.key_expr)
        parsed = parse_key(key)
        if parsed is None or parsed[0] != self.run_id:
            return
        rest = parsed[1]
        payload = sample.payload.to_bytes()
        try:
            if rest.endswith("/cycles"):
                self._on_batch(rest[: -len("/cycles")], payload, now, now_wall)
            elif rest == "events":
                self._on_event(payload, now, now_wall)
            else:
                raise Rejected("key", "nothing is published on this key in a run")
        except Rejected as exc:
            if exc.reason.startswith("batch/"):
                self.decode_errors += 1
            self._reject(exc.reason, key, exc.detail)

    def _on_batch(self, key_role: str, payload: bytes, now: float, now_wall: int) -> None:
        rows = check_batch(key_role, payload)
        role, first, last = key_role, int(rows["seq"][0]), int(rows["seq"][-1])
        with self._lock:
            exp = self._next_seq[role] or 0
            if role in self._end_seen:
                raise Rejected("batch/after_end", f"seq {first}..{last} after the {role}'s end event")
            if first < exp:
                raise Rejected("batch/overlap", f"seq {first}..{last}, but {exp} samples of the "
                                                f"{role} are recorded")
            if self._seq_limit is not None and last >= self._seq_limit:
                raise Rejected("batch/seq_range", f"seq {last}, beyond what this run can push "
                                                  f"({self._seq_limit})")
            self.gaps[role] += first - exp
            self._next_seq[role] = last + 1
            self.received_batches[role] += 1
            self.received_samples[role] += rows.size
            self._last_sample[role] = now
            self._last_rx = now
        self._enqueue(("cycles", role, rows, now_wall))

    def _on_event(self, payload: bytes, now: float, now_wall: int) -> None:
        if len(payload) > MAX_EVENT_BYTES:
            raise Rejected("event/size", f"{len(payload)} bytes (at most {MAX_EVENT_BYTES})")
        try:
            ev = json.loads(payload)
        except ValueError as exc:
            raise Rejected("event/json", f"not JSON: {exc}") from None
        if not isinstance(ev, dict):
            raise Rejected("event/json", f"a JSON {type(ev).__name__}, not an object")
        kind, role = ev.get("kind"), ev.get("role")
        if not isinstance(kind, str) or kind not in EVENT_FIELDS:
            raise Rejected("event/kind", f"kind {kind!r} is not one of {', '.join(EVENT_FIELDS)}")
        if not isinstance(role, str) or role not in ROLES:
            raise Rejected("event/role", f"role {role!r} is not one of {', '.join(ROLES)}")
        for name in ("wall_ns", "samples"):
            if not _count(ev.get(name)):
                raise Rejected("event/field", f"{kind}: {name} {ev.get(name)!r} is not a count")
        for name, types in EVENT_FIELDS[kind].items():
            if name in ev and not _typed(ev[name], types):
                raise Rejected("event/field", f"{kind}: {name} {ev[name]!r} is not "
                                              f"{' or '.join(t.__name__ for t in types)}")
        samples = ev["samples"]
        with self._lock:
            if role in self._end_seen:
                raise Rejected("event/after_end", f"{kind} after the {role}'s end event")
            floor = max(self._next_seq[role] or 0, self._announced[role])
            if samples < floor:
                raise Rejected("event/samples", f"{kind} of the {role} says {samples} samples, but "
                                                f"{floor} are recorded or were announced")
            if self._seq_limit is not None and samples > self._seq_limit:
                raise Rejected("event/samples", f"{kind} of the {role} says {samples} samples, beyond "
                                                f"what this run can push ({self._seq_limit})")
            self._announced[role] = samples
            if kind == "end":
                self._end_seen[role] = now
                self._ends[role] = {"samples": samples, "cycles": ev.get("cycles")}
            self.events_received += 1
            self._last_rx = now
        self._enqueue(("event", ev, now_wall))

    def _on_alive(self, sample: zenoh.Sample) -> None:
        now_wall, now = time.time_ns(), time.monotonic()
        key = str(sample.key_expr)
        role = key.rsplit("/", 1)[-1]
        if key != f"{KEY_PREFIX}/{self.run_id}/alive/{role}" or role not in ROLES:
            self._reject("token/role", key, "not the liveliness token of a role")
            return
        import zenoh

        if sample.kind == zenoh.SampleKind.PUT:
            with self._lock:
                self._alive.add(role)
                self._ever_alive.add(role)
                self._gone.pop(role, None)
            kind = "alive"
            if self.config is None and not self._info_queried:
                self._info_queried = True
                threading.Thread(target=self._query_info, daemon=True).start()
        else:
            with self._lock:
                self._alive.discard(role)
                self._gone[role] = now
            kind = "gone"
        self._enqueue(("event", {"kind": kind, "role": role, "wall_ns": now_wall, "source": "logger"},
                       now_wall))

    def _query_info(self) -> None:
        for _ in range(20):
            if self._stop.is_set() or self._closed:
                return
            try:
                for reply in self._session.get(info_key(self.run_id), timeout=1.0):
                    if reply.ok is not None:
                        self._enqueue(("info", reply.ok.payload.to_bytes(), time.time_ns()))
                        return
            except Exception:
                return
            time.sleep(0.25)

    # -- the writer thread
    def _write_loop(self) -> None:
        last_flush = last_trim = time.monotonic()
        dirty = False
        mcap = self._mcap
        trim = _trimmer()
        while True:
            try:
                item = self._q.get(timeout=self.flush_every_s / 2)
            except queue.Empty:
                item = None
            if item is not None:
                kind = item[0]
                if kind == "stop":
                    break
                if kind == "cycles":
                    _, role, rows, rx_ns = item
                    if self._t_base_ns is None:
                        self._t_base_ns = rx_ns - round(float(rows["t"][0]) * 1e9)
                    chan = self._channels[role]
                    times = self._t_base_ns + np.round(rows["t"] * 1e9).astype(np.int64)
                    seqs = rows["seq"].tolist()
                    for data, lt, sq in zip(rows_to_json(rows), times.tolist(), seqs):
                        mcap.add_message(chan, log_time=max(lt, 0), data=data, publish_time=rx_ns,
                                         sequence=sq & 0xFFFFFFFF)
                elif kind == "event":
                    _, ev, rx_ns = item
                    mcap.add_message(self._channels["events"], log_time=rx_ns,
                                     data=json.dumps(ev, default=str).encode(), publish_time=rx_ns)
                elif kind == "info":
                    _, data, rx_ns = item
                    mcap.add_message(self._channels["info"], log_time=rx_ns, data=data,
                                     publish_time=rx_ns)
                elif kind == "flush":
                    item[1].set()
                    continue
                dirty = True
            now = time.monotonic()
            if dirty and now - last_flush >= self.flush_every_s:
                mcap.flush()
                last_flush, dirty = now, False
            if now - last_trim >= TRIM_EVERY_S:
                trim()
                last_trim = now
                self._sample_memory(now)
        mcap.flush()

    def _sample_memory(self, now: float) -> None:
        if self._t0 is None:
            self._t0 = now
        self.memory.append([round(now - self._t0, 2), _rss_mb(), self._q.qsize()])
        if len(self.memory) > MEMORY_POINTS:  # keep the whole run, at half the density
            self.memory[:] = self.memory[::2]

    # -- ending
    def request_stop(self, reason: str = "stopped") -> None:
        """Ask the logger to finish (signal handlers call this)."""
        if self._stop_reason is None:
            self._stop_reason = reason
        self._stop.set()

    def end_condition(self) -> str | None:
        """Why the run has ended, or None while it goes on: what `wait` waits for (end_of_run on
        what the logger has seen so far)."""
        now = time.monotonic()
        with self._lock:
            return end_of_run(now, end_seen=self._end_seen, gone=self._gone, ever_alive=self._ever_alive,
                              idle_end_s=self.idle_end_s, stop_reason=self._stop_reason)

    def wait(self, timeout: float | None = None) -> str:
        """Block until the run ends (or `timeout`); returns why."""
        if not self._started:
            self.start()
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            reason = self.end_condition()
            if reason:
                break
            if deadline is not None and time.monotonic() >= deadline:
                reason = f"timeout after {timeout:g} s"
                break
            self._stop.wait(0.02)
        self.end_reason = reason
        # drain: whatever is still on its way (data and liveliness travel at different priorities),
        # until every sample the end events count is in, or nothing came for a while
        if not self._stop_reason:
            end = time.monotonic() + self.drain_max_s
            while time.monotonic() < end:
                if self.end_check()["ok"]:
                    break
                with self._lock:
                    idle = time.monotonic() - self._last_rx
                if idle >= min(self.idle_end_s, 0.3):
                    break
                time.sleep(0.02)
        return reason

    @property
    def relay_dir(self) -> Path | None:
        """The private directory of the hub this logger hosts (router mode with credentials), None
        otherwise or once closed: close() removes it, and tests check that nothing is left."""
        return self._hub.relay_dir if self._hub is not None else None

    @property
    def alive(self) -> set[str]:
        """The roles whose liveliness token is present now."""
        with self._lock:
            return set(self._alive)

    def end_check(self) -> dict:
        """Per role: the sample count of its end event against what was recorded."""
        out: dict = {}
        with self._lock:
            for role in ROLES:
                recorded, end = self.received_samples[role], self._ends.get(role)
                entry: dict = {"recorded": recorded, "end_event": end is not None}
                problems = []
                if end is None:
                    if recorded or role in self._ever_alive:
                        problems.append("no end event")
                else:
                    entry["samples"] = end["samples"]
                    if end["cycles"] is not None:
                        entry["cycles"] = end["cycles"]
                    if end["samples"] != recorded:
                        problems.append(f"the end event says {end['samples']} samples, "
                                        f"{recorded} were recorded")
                    if role == "controller" and end["cycles"] is not None and end["cycles"] != end["samples"]:
                        problems.append(f"the end event says {end['cycles']} cycles but "
                                        f"{end['samples']} samples")
                entry["ok"] = not problems
                if problems:
                    entry["mismatch"] = "; ".join(problems)
                out[role] = entry
        out["ok"] = all(out[r]["ok"] for r in ROLES)
        return out

    def stats(self) -> dict:
        with self._lock:
            rejected = dict(sorted(self.rejected.items()))
        return {"queue_high_water": self.queue_high_water, "received_batches": dict(self.received_batches),
                "received_samples": dict(self.received_samples), "live_gaps": dict(self.gaps),
                "decode_errors": self.decode_errors, "events_received": self.events_received,
                "rejected": {"total": sum(rejected.values()), "by_reason": rejected},
                "end_check": self.end_check(), "end_reason": self.end_reason, "mode": self.mode,
                "access": self.access, "endpoints": self.endpoints, "memory": list(self.memory)}

    def close(self) -> dict:
        """Undeclare, close the session, write everything queued, finish the MCAP file."""
        if self._closed:
            return self.stats()
        self._closed = True
        self._stop.set()
        undeclare_all(self._subs)
        if self._session is not None:
            self._session.close()
        self._close_relay()
        if self._writer_thread is not None:
            now = time.time_ns()
            self._q.put(("event", {"kind": "logger_stats", "role": "logger", "wall_ns": now,
                                   **self.stats()}, now))
            self._q.put(("stop",))
            self._writer_thread.join()
            self._mcap.finish()
            self._file.close()
        return self.stats()

    def run(self, timeout: float | None = None, report: bool = True) -> dict:
        """start, wait for the end of the run, close, write the report; returns the outputs."""
        self.start()
        config = self.config or {}
        plots = bool(config.get("plots", True))
        if report and plots and config.get("mode") == "lockstep" and has("plots"):
            # the figures' library loads while a lockstep run goes, not after it (in realtime the
            # two loops own the CPUs)
            threading.Thread(target=pyplot, name="warm-plots", daemon=True).start()
        try:
            reason = self.wait(timeout)
        finally:
            stats = self.close()
        out = {"recording": str(self.path), "end_reason": reason, "stats": stats}
        if report:
            from hil.telemetry.report import write_report

            try:
                indexes = write_report(self.path, self.out_dir, plots=plots)
            except RecordingError as exc:  # e.g. a run stopped before its first cycle
                out["report_error"] = str(exc)
                return out
            out["indexes"] = str(self.out_dir / "indexes.json")
            out["report"] = str(self.out_dir / "report.md")
            out["plots"] = [str(p) for p in sorted(self.out_dir.glob("*.png"))]
            out["lost_samples"] = indexes.get("lost_samples")
        return out

    def __enter__(self) -> Logger:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()


# -- command line ----------------------------------------------------------------------------

def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run", required=True, dest="run_id", help="run id (the key hil/<ID>/...)")
    p.add_argument("--out", required=True, help="output directory (recording.mcap, indexes.json, ...)")
    p.add_argument("--listen", nargs="+", action="extend", default=None, metavar="EP",
                   help=f"host the hub on these endpoints (default {DEFAULT_ENDPOINT} and "
                        "unixsock-stream//tmp/hil-<ID>.sock)")
    p.add_argument("--connect", nargs="+", action="extend", default=None, metavar="EP",
                   help="join an existing hub as a client instead")
    p.add_argument("--config", default=None, help="run configuration JSON (else queried from hil/<ID>/info)")
    p.add_argument("--credentials", default=None, metavar="FILE",
                   help="the run's credentials (hil.telemetry.auth; default: the config's "
                        "telemetry_credentials): host an authenticated hub, or log in to one")
    p.add_argument("--timeout", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--no-report", action="store_true", help="record only")


def run(args) -> int:
    config = json.loads(Path(args.config).read_text()) if args.config else None
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="logger: %(levelname)s %(message)s")
    logger = Logger(args.run_id, Path(args.out), config, listen=args.listen, connect=args.connect,
                    credentials=args.credentials)

    def on_signal(signum, _frame):
        logger.request_stop(f"signal {signal.Signals(signum).name}")

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        logger.start()
        print(json.dumps({"event": "ready", "run_id": logger.run_id, "mode": logger.mode,
                          "endpoints": logger.endpoints, "recording": str(logger.path)}), flush=True)
        out = logger.run(timeout=args.timeout, report=not args.no_report)
    finally:
        logger.close()
        for s, h in old.items():
            signal.signal(s, h)
    print(json.dumps({"event": "done", **{k: v for k, v in out.items() if k != "stats"},
                      "queue_high_water": out["stats"]["queue_high_water"]}), flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    return module_main("hil logger", __doc__.split("\n\n")[0], add_arguments, run, argv)


if __name__ == "__main__":
    exit_now(main())

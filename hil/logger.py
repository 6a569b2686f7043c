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

Chunks are zstd-compressed, at most 256 KiB uncompressed, and flushed to the file at least every
0.25 s, so a logger killed with SIGKILL loses at most that much; `hil.report.read_recording`
reads a file without its summary up to the last complete chunk.

The zenoh callbacks only decode and enqueue; a writer thread does the JSON and the file.

A run ends when the controller's ``end`` event has arrived and then the plant's ``end`` event
(or its samples stop for `idle_end_s`), when a role's liveliness token disappears (it finished
or died), on SIGINT/SIGTERM, or after `timeout`. The logger then waits until nothing has arrived
for `idle_end_s` (at most `drain_max_s`), finishes the file, and computes indexes.json,
report.md and the plots from the file (`hil.report.write_report`).
"""
from __future__ import annotations

import argparse
import json
import queue
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np
import zenoh
from mcap.writer import CompressionType, Writer

from . import telemetry as tm

CHUNK_SIZE = 256 * 1024
FLUSH_EVERY_S = 0.25
TOPICS = {"controller": "/controller/cycles", "plant": "/plant/cycles"}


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
    dtype = tm.TELEMETRY_DTYPES[role]
    return {"title": f"hil.{role}.cycle", "type": "object",
            "properties": {n: _json_type(dtype.fields[n][0]) for n in dtype.names},
            "required": list(dtype.names)}


EVENT_SCHEMA = {"title": "hil.event", "type": "object",
                "properties": {"kind": {"type": "string"}, "role": {"type": "string"},
                               "wall_ns": {"type": "integer"}, "samples": {"type": "integer"}},
                "required": ["kind"]}
INFO_SCHEMA = {"title": "hil.info", "type": "object"}


def rows_to_json(rows: np.ndarray) -> list[bytes]:
    """One JSON object per row; NaN and infinities become null (JSON has neither)."""
    names = rows.dtype.names
    cols = [rows[n].tolist() for n in names]
    out = []
    dumps = json.dumps
    for values in zip(*cols):
        s = dumps(dict(zip(names, values)))
        if "N" in s or "I" in s:  # field names are lower case: only NaN / Infinity match
            s = s.replace("-Infinity", "null").replace("Infinity", "null").replace("NaN", "null")
        out.append(s.encode())
    return out


# -- the logger ------------------------------------------------------------------------------

class Logger:
    """Record ``hil/<run_id>/**`` into ``out_dir/recording.mcap``.

    listen: router mode on these endpoints (default [DEFAULT_ENDPOINT, unix_endpoint(run_id)]);
    connect: client mode to these endpoints instead. Give one or the other.
    """

    def __init__(self, run_id: str, out_dir: Path, config: dict | None = None,
                 listen: list[str] | None = None, connect: list[str] | None = None,
                 idle_end_s: float = 0.5, drain_max_s: float = 3.0,
                 chunk_size: int = CHUNK_SIZE, flush_every_s: float = FLUSH_EVERY_S):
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
            self.endpoints = list(listen) if listen else [tm.DEFAULT_ENDPOINT, tm.unix_endpoint(run_id)]
        self.idle_end_s, self.drain_max_s = idle_end_s, drain_max_s
        self.chunk_size, self.flush_every_s = chunk_size, flush_every_s
        self.path = self.out_dir / "recording.mcap"

        self._q: queue.Queue = queue.Queue()
        self.queue_high_water = 0
        self.received_batches = {r: 0 for r in tm.ROLES}
        self.received_samples = {r: 0 for r in tm.ROLES}
        self.gaps = {r: 0 for r in tm.ROLES}          # live view; the report recounts from the file
        self.decode_errors = 0
        self.events_received = 0
        self._next_seq: dict[str, int | None] = {r: None for r in tm.ROLES}
        self._lock = threading.Lock()
        self._last_rx = time.monotonic()
        self._last_sample = {r: 0.0 for r in tm.ROLES}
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

    # -- lifecycle
    def start(self) -> "Logger":
        if self._started:
            return self
        self._session = tm.open_session(self.mode, self.endpoints)  # fails before any file exists
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")
        self._mcap = Writer(self._file, chunk_size=self.chunk_size, compression=CompressionType.ZSTD)
        self._mcap.start(profile="", library="hil-bench logger")
        self._channels = {}
        for role, topic in TOPICS.items():
            sid = self._mcap.register_schema(f"hil.{role}.cycle", "jsonschema",
                                             json.dumps(json_schema(role)).encode())
            self._channels[role] = self._mcap.register_channel(
                topic, "json", sid, {"schema_version": str(tm.SCHEMA_VERSION)})
        sid = self._mcap.register_schema("hil.event", "jsonschema", json.dumps(EVENT_SCHEMA).encode())
        self._channels["events"] = self._mcap.register_channel("/events", "json", sid)
        sid = self._mcap.register_schema("hil.info", "jsonschema", json.dumps(INFO_SCHEMA).encode())
        self._channels["info"] = self._mcap.register_channel("/info", "json", sid)
        self._mcap.add_metadata("hil", {"run_id": self.run_id, "mode": self.mode,
                                        "endpoints": json.dumps(self.endpoints)})
        self._writer_thread = threading.Thread(target=self._write_loop, name="mcap-writer", daemon=True)
        self._writer_thread.start()
        if self.config is not None:
            self._enqueue(("info", json.dumps(self.config, default=str).encode(), time.time_ns()))
        self._started = True
        prefix = f"{tm.KEY_PREFIX}/{self.run_id}"
        self._subs.append(self._session.declare_subscriber(f"{prefix}/**", self._on_sample))
        self._subs.append(self._session.liveliness().declare_subscriber(
            f"{prefix}/alive/*", self._on_alive, history=True))
        return self

    def _enqueue(self, item) -> None:
        self._q.put(item)
        n = self._q.qsize()
        if n > self.queue_high_water:
            self.queue_high_water = n

    # -- zenoh callbacks: decode, hand off, keep the end-of-run state
    def _on_sample(self, sample: zenoh.Sample) -> None:
        now_wall, now = time.time_ns(), time.monotonic()
        parsed = tm.parse_key(str(sample.key_expr))
        if parsed is None:
            return
        _, rest = parsed
        payload = sample.payload.to_bytes()
        with self._lock:
            self._last_rx = now
        if rest.endswith("/cycles"):
            try:
                role, rows = tm.decode_batch(payload)
            except ValueError as exc:
                self.decode_errors += 1
                self._enqueue(("event", {"kind": "decode_error", "role": "logger", "key": rest,
                                         "error": str(exc), "wall_ns": now_wall}, now_wall))
                return
            if rows.size == 0:
                return
            first = int(rows["seq"][0])
            with self._lock:
                exp = self._next_seq[role]
                if exp is not None and first > exp:
                    self.gaps[role] += first - exp
                elif exp is None and first > 0:
                    self.gaps[role] += first
                self._next_seq[role] = max(exp or 0, first + rows.size)
                self.received_batches[role] += 1
                self.received_samples[role] += rows.size
                self._last_sample[role] = now
            self._enqueue(("cycles", role, rows, now_wall))
        elif rest == "events":
            try:
                ev = json.loads(payload)
                if not isinstance(ev, dict):
                    raise ValueError("not an object")
            except ValueError as exc:
                self._enqueue(("event", {"kind": "decode_error", "role": "logger", "key": rest,
                                         "error": str(exc), "wall_ns": now_wall}, now_wall))
                return
            self.events_received += 1
            if ev.get("kind") == "end":
                with self._lock:
                    self._end_seen.setdefault(str(ev.get("role")), now)
            self._enqueue(("event", ev, now_wall))

    def _on_alive(self, sample: zenoh.Sample) -> None:
        now_wall, now = time.time_ns(), time.monotonic()
        role = str(sample.key_expr).rsplit("/", 1)[-1]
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
                for reply in self._session.get(tm.info_key(self.run_id), timeout=1.0):
                    if reply.ok is not None:
                        self._enqueue(("info", reply.ok.payload.to_bytes(), time.time_ns()))
                        return
            except Exception:
                return
            time.sleep(0.25)

    # -- the writer thread
    def _write_loop(self) -> None:
        last_flush = time.monotonic()
        dirty = False
        mcap = self._mcap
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
                        self._t_base_ns = rx_ns - int(round(float(rows["t"][0]) * 1e9))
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
        mcap.flush()

    # -- ending
    def request_stop(self, reason: str = "stopped") -> None:
        """Ask the logger to finish (signal handlers call this)."""
        if self._stop_reason is None:
            self._stop_reason = reason
        self._stop.set()

    def _end_condition(self) -> str | None:
        now = time.monotonic()
        with self._lock:
            if self._stop_reason:
                return self._stop_reason
            # liveliness travels at a higher priority than data: give a late end event a moment
            died = [r for r in self._gone if r not in self._end_seen and now - self._gone[r] >= 0.2]
            if died:
                role = min(died, key=self._gone.get)
                return f"{role} left without an end event (liveliness token gone: it died)"
            t_end = self._end_seen.get("controller")
            if t_end is not None:
                if "plant" in self._end_seen:
                    return "end of run (controller and plant end events)"
                if "plant" in self._gone:
                    return "end of run (controller end event, plant left)"
                plant_active = self.received_samples["plant"] > 0 or "plant" in self._alive
                if not plant_active and now - t_end >= self.idle_end_s:
                    return "end of run (controller end event; no plant)"
                if plant_active and now - max(self._last_sample["plant"], t_end) >= self.idle_end_s:
                    return "end of run (controller end event, plant samples stopped)"
        return None

    def wait(self, timeout: float | None = None) -> str:
        """Block until the run ends (or `timeout`); returns why."""
        if not self._started:
            self.start()
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            reason = self._end_condition()
            if reason:
                break
            if deadline is not None and time.monotonic() >= deadline:
                reason = f"timeout after {timeout:g} s"
                break
            self._stop.wait(0.02)
        self.end_reason = reason
        # drain: whatever is still on its way (data and liveliness travel at different priorities)
        if not self._stop_reason:
            end = time.monotonic() + self.drain_max_s
            while time.monotonic() < end:
                with self._lock:
                    idle = time.monotonic() - self._last_rx
                if idle >= min(self.idle_end_s, 0.3):
                    break
                time.sleep(0.02)
        return reason

    def stats(self) -> dict:
        return {"queue_high_water": self.queue_high_water, "received_batches": dict(self.received_batches),
                "received_samples": dict(self.received_samples), "live_gaps": dict(self.gaps),
                "decode_errors": self.decode_errors, "events_received": self.events_received,
                "end_reason": self.end_reason, "mode": self.mode, "endpoints": self.endpoints}

    def close(self) -> dict:
        """Undeclare, close the session, write everything queued, finish the MCAP file."""
        if self._closed:
            return self.stats()
        self._closed = True
        self._stop.set()
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:
                pass
        if self._session is not None:
            self._session.close()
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
        try:
            reason = self.wait(timeout)
        finally:
            stats = self.close()
        out = {"recording": str(self.path), "end_reason": reason, "stats": stats}
        if report:
            from .report import write_report

            indexes = write_report(self.path, self.out_dir)
            out["indexes"] = str(self.out_dir / "indexes.json")
            out["report"] = str(self.out_dir / "report.md")
            out["plots"] = [str(p) for p in sorted(self.out_dir.glob("*.png"))]
            out["lost_samples"] = indexes.get("lost_samples")
        return out

    def __enter__(self) -> "Logger":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()


# -- command line ----------------------------------------------------------------------------

def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run", required=True, dest="run_id", help="run id (the key hil/<ID>/...)")
    p.add_argument("--out", required=True, help="output directory (recording.mcap, indexes.json, ...)")
    p.add_argument("--listen", nargs="+", action="extend", default=None, metavar="EP",
                   help=f"host the hub on these endpoints (default {tm.DEFAULT_ENDPOINT} and "
                        "unixsock-stream//tmp/hil-<ID>.sock)")
    p.add_argument("--connect", nargs="+", action="extend", default=None, metavar="EP",
                   help="join an existing hub as a client instead")
    p.add_argument("--config", default=None, help="run configuration JSON (else queried from hil/<ID>/info)")
    p.add_argument("--timeout", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--no-report", action="store_true", help="record only")


def run(args) -> int:
    config = json.loads(Path(args.config).read_text()) if args.config else None
    logger = Logger(args.run_id, Path(args.out), config, listen=args.listen, connect=args.connect)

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
    p = argparse.ArgumentParser(prog="python -m hil.logger", description=__doc__.split("\n\n")[0])
    add_arguments(p)
    try:
        return run(p.parse_args(argv))
    except (tm.TelemetryError, ValueError, OSError) as exc:
        print(f"hil logger: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

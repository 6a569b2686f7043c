"""The Foxglove view: a Foxglove WebSocket server (foxglove-sdk, subprotocol ``foxglove.sdk.v1``)
on loopback by default, which Foxglove and Lichtblick (1.23 and later) connect to.

Channels (JSON with a JSON Schema; the same topics and field names as the logger's recording, so
the layout in hil/telemetry/layouts/ works on both the live server and a recording):

  ===================  ===============================================================
  topic                messages
  ===================  ===============================================================
  /controller/cycles   the decimated controller rows: per 2 ms bin two messages; in the
                       first every field holds whichever of its bin minimum and maximum
                       came first, in the second the other (see views.decimate); all
                       fields of the telemetry row by name (theta_hat an array of 8, null
                       where NaN), plus ``bin_first_k``, ``bin_last_k``, ``bin_n`` (the
                       cycles the bin spans and how many samples this view had of them)
  /plant/cycles        the same for the plant
  /events              the run's events as published (JSON objects)
  /events/log          the same as ``foxglove.Log`` for the Log panel (fault: error,
                       late: warning, else info)
  /view/stats          once a second: samples received and samples this view missed
  ===================  ===============================================================

All channels are advertised as the server starts, so a client that subscribes before a run
starts gets that run from its first bin.

Message log time: the run's wall-clock start (``started_unix_ns`` of its info, else the wall
clock at the first sample minus its ``t``) plus the sample's ``t``, as the recording has it; the
plots of the layout use the ``t`` field itself as the x axis.

Memory. The server buffers at most ``message_backlog_size`` messages per connected client
(default 1024 here, about 1 MB of JSON at most), dropping the oldest when a client does not read
(and disconnecting a client whose control queue fills); so a stuck client costs this process that
bound, and nothing else.
"""
from __future__ import annotations

import contextlib
import json
import math
import time

import numpy as np

from hil.errors import TelemetryError
from hil.telemetry.codec import TELEMETRY_DTYPES
from hil.telemetry.views.decimate import decimate_rows
from hil.telemetry.views.pipeline import Sink

DEFAULT_PORT = 8765
DEFAULT_BACKLOG = 1024
TOPICS = {"controller": "/controller/cycles", "plant": "/plant/cycles"}
BIN_FIELDS = ("bin_first_k", "bin_last_k", "bin_n")
EVENT_SCHEMA = {"title": "hil.event", "type": "object",
                "properties": {"kind": {"type": "string"}, "role": {"type": "string"},
                               "wall_ns": {"type": "integer"}, "samples": {"type": "integer"}},
                "required": ["kind"]}
STATS_SCHEMA = {"title": "hil.view.stats", "type": "object",
                "properties": {"run_id": {"type": "string"}, "received": {"type": "object"},
                               "missed": {"type": "object"}, "messages": {"type": "integer"}}}


def _json_type(dt: np.dtype) -> dict:
    base = dt.base if dt.shape else dt
    kind = "integer" if base.kind in "iub" else "number"
    if dt.shape:
        n = int(np.prod(dt.shape))
        return {"type": "array", "items": {"type": [kind, "null"]}, "minItems": n, "maxItems": n}
    return {"type": [kind, "null"]} if kind == "number" else {"type": kind}


def row_schema(role: str, dtype: np.dtype) -> dict:
    """JSON Schema of one decimated row message of `role` with these fields (read from the
    rows, so fields added later are carried along)."""
    props = {n: _json_type(dtype.fields[n][0]) for n in dtype.names}
    props.update({f: {"type": "integer"} for f in BIN_FIELDS})
    return {"title": f"hil.{role}.cycle", "type": "object", "properties": props,
            "required": list(dtype.names) + list(BIN_FIELDS)}


def _clean(v):
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, list):
        return [_clean(x) for x in v]
    return v


def rows_to_messages(rows: np.ndarray, bin_s: float) -> tuple[list[dict], np.ndarray]:
    """Raw rows of complete bins -> (one dict per decimated row, its t)."""
    dec, info = decimate_rows(rows, bin_s)
    names = dec.dtype.names
    cols = [dec[n].tolist() for n in names]
    k = rows["k"] if "k" in rows.dtype.names else rows["seq"]
    first_k = k[info.first].tolist()
    last_k = k[info.last].tolist()
    counts = info.count.tolist()
    out = []
    for i, values in enumerate(zip(*cols)):
        msg = {n: _clean(v) for n, v in zip(names, values)}
        msg["bin_first_k"], msg["bin_last_k"], msg["bin_n"] = first_k[i], last_k[i], counts[i]
        out.append(msg)
    return out, dec["t"].astype(np.float64)


LOG_LEVELS = {"fault": "Error", "late": "Warning", "gone": "Warning"}


class FoxgloveSink(Sink):
    def __init__(self, run_id: str | None, bin_s: float, *, host: str = "127.0.0.1", port: int = DEFAULT_PORT,
                 backlog: int = DEFAULT_BACKLOG, info: dict | None = None):
        import foxglove
        from foxglove.channels import LogChannel

        self.foxglove = foxglove
        self.run_id = run_id
        self.bin_s = bin_s
        self.ctx = foxglove.Context()
        try:
            self.server = foxglove.start_server(name="hil view", host=host, port=port,
                                                message_backlog_size=int(backlog), context=self.ctx)
        except Exception as exc:  # the port is taken, the address is not ours
            raise TelemetryError(f"foxglove: cannot serve on {host}:{port}: {exc}") from None
        self.host, self.port = host, int(self.server.port)
        self.base_ns = None
        self.set_run(run_id, info)
        self._channels: dict[str, object] = {}
        self._dtypes: dict[str, np.dtype] = {}
        self.events_ch = foxglove.Channel("/events", schema=EVENT_SCHEMA, context=self.ctx)
        self.log_ch = LogChannel("/events/log", context=self.ctx)
        self.stats_ch = foxglove.Channel("/view/stats", schema=STATS_SCHEMA, context=self.ctx)
        # the cycle channels are advertised before the first sample, so a client can subscribe
        # before the run starts: a lockstep run may be over in less time than a subscription takes
        for role in TOPICS:
            self._channel(role, TELEMETRY_DTYPES[role])
        self.messages = 0
        self.last_log_time = None
        self.stats_source = None   # a callable returning pipeline Stats, set by the view
        self._next_stats = time.monotonic() + 1.0

    def set_run(self, run_id: str | None, info: dict | None) -> None:
        self.run_id = run_id
        started = (info or {}).get("started_unix_ns")
        if self.base_ns is None and isinstance(started, int) and started > 0:
            self.base_ns = started

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def _channel(self, role: str, dtype: np.dtype):
        ch = self._channels.get(role)
        if ch is None or self._dtypes.get(role) != dtype:
            if ch is not None:
                ch.close()
            ch = self.foxglove.Channel(TOPICS[role], schema=row_schema(role, dtype), context=self.ctx)
            self._channels[role], self._dtypes[role] = ch, dtype
        return ch

    def _log_time(self, t: float) -> int:
        return int(self.base_ns + round(t * 1e9))

    def rows(self, role: str, rows: np.ndarray) -> None:
        if rows.size == 0 or role not in TOPICS:
            return
        if self.base_ns is None:
            self.base_ns = time.time_ns() - round(float(rows["t"][0]) * 1e9)
        ch = self._channel(role, rows.dtype)
        if not ch.has_sinks():  # no client subscribes to this channel: nothing to encode
            return
        msgs, t = rows_to_messages(rows, self.bin_s)
        for msg, ti in zip(msgs, t.tolist()):
            self.last_log_time = self._log_time(ti)
            ch.log(json.dumps(msg).encode(), log_time=self.last_log_time)
        self.messages += len(msgs)

    def event(self, t: float, ev: dict) -> None:
        from foxglove.messages import Log, LogLevel, Timestamp

        if self.base_ns is None:
            self.base_ns = time.time_ns() - round(t * 1e9)
        lt = self._log_time(t)
        self.events_ch.log(json.dumps(ev, default=str).encode(), log_time=lt)
        kind = str(ev.get("kind", "?"))
        rest = {k: v for k, v in ev.items() if k not in ("kind", "role", "wall_ns")}
        self.log_ch.log(Log(timestamp=Timestamp(sec=lt // 10**9, nsec=lt % 10**9),
                            level=getattr(LogLevel, LOG_LEVELS.get(kind, "Info")),
                            message=f"{kind} {json.dumps(rest, default=str)}"[:2000], name=str(ev.get("role", "?"))),
                        log_time=lt)

    def tick(self) -> None:
        now = time.monotonic()
        if now >= self._next_stats and self.stats_source is not None:
            self._next_stats = now + 1.0
            st = self.stats_source()
            self.stats_ch.log(json.dumps({"run_id": self.run_id or "", "received": st.received, "missed": st.gaps,
                                          "messages": self.messages}).encode(),
                              log_time=self.last_log_time or time.time_ns())

    def summary(self) -> str:
        return f"foxglove: {self.messages} cycle messages sent"

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.server.stop()

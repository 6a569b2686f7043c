"""Zenoh sessions that stay on this machine.

Network
-------
Everything stays on the machine. Every session made here has multicast scouting and gossip
disabled and listens or connects only on ``tcp/127.0.0.1:PORT`` or a unix socket
(``unixsock-stream//tmp/hil-<run_id>.sock``). One process hosts the hub as a zenoh *router* (the
logger, by default listening on both ``DEFAULT_ENDPOINT`` and ``unix_endpoint(run_id)``); every
other process is a *client* with no listen endpoint. Zenoh's shared-memory transport is switched
off (``transport/shared_memory/enabled=false``): batches are a few KB, and a killed process would
leave ``/dev/shm`` segments behind.

`settings` adds Zenoh's authentication and access control to a session (see hil.telemetry.auth):
only ``transport/auth/...`` and ``access_control`` may be set that way, so no caller can turn
scouting back on or listen elsewhere.
"""
from __future__ import annotations

import contextlib
import json
import os
import socket
import time
from collections.abc import Iterator
from typing import TYPE_CHECKING

from hil.errors import TelemetryError

if TYPE_CHECKING:  # zenoh is imported when a session is configured: a role without telemetry never loads it
    import zenoh

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
# the endpoint the default stands for: the test suite gives each session its own free port there,
# so that two suites (or a suite and a user's run) side by side never share a hub
DEFAULT_ENDPOINT_ENV = "HIL_TELEMETRY_HUB"


def standing_for(endpoint: str) -> str:
    """`endpoint`, or $HIL_TELEMETRY_HUB where it is the default one."""
    if endpoint != DEFAULT_ENDPOINT:
        return endpoint
    return os.environ.get(DEFAULT_ENDPOINT_ENV) or endpoint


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
            with contextlib.suppress(FileNotFoundError):
                os.unlink(p)


def _host_port(addr: str) -> tuple[str, str]:
    """(host, port) of a tcp endpoint's address, without its #options."""
    host, *port = addr.split("#", 1)[0].rsplit(":", 1)
    return host, port[0] if port else ""


def _check_local(endpoints: list[str]) -> list[str]:
    """Refuse any endpoint that is not tcp/127.0.0.1 (or [::1], localhost) or a unix socket."""
    out = []
    for ep in endpoints:
        ep = standing_for(str(ep))
        proto, sep, addr = ep.partition("/")
        if not sep:
            raise TelemetryError(f"endpoint {ep!r}: expected PROTO/ADDRESS, e.g. {DEFAULT_ENDPOINT}")
        if proto == "unixsock-stream":
            pass
        elif proto == "tcp":
            host, _ = _host_port(addr)
            if host not in ("127.0.0.1", "[::1]", "localhost"):
                raise TelemetryError(f"endpoint {ep!r}: telemetry stays on this machine; use "
                                 "tcp/127.0.0.1:PORT or unixsock-stream//PATH")
        else:
            raise TelemetryError(f"endpoint {ep!r}: only tcp/127.0.0.1:PORT and unixsock-stream//PATH "
                             "are allowed")
        out.append(ep)
    return out


def _base_config(mode: str) -> zenoh.Config:
    import zenoh

    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("scouting/gossip/enabled", "false")
    # with scouting off, the wait zenoh makes at open for scouted nodes (scouting/delay, 500 ms by
    # default) finds none: it only delayed every router's start
    cfg.insert_json5("scouting/delay", "0")
    cfg.insert_json5("transport/shared_memory/enabled", "false")
    return cfg


def _apply(cfg: zenoh.Config, settings: dict | None) -> zenoh.Config:
    for key, value in (settings or {}).items():
        if not (key == "access_control" or key.startswith("transport/auth/")):
            raise TelemetryError(f"session setting {key!r}: only transport/auth/... and "
                                 "access_control may be set")
        cfg.insert_json5(key, json.dumps(value))
    return cfg


def router_config(listen: list[str], *, connect: list[str] | None = None,
                  settings: dict | None = None) -> zenoh.Config:
    """A router that listens on `listen` only (loopback/unix), no scouting, no gossip, no SHM;
    `connect`: other routers (loopback/unix) it dials itself."""
    cfg = _base_config("router")
    cfg.insert_json5("listen/endpoints", json.dumps(_check_local(list(listen))))
    cfg.insert_json5("connect/endpoints", json.dumps(_check_local(list(connect or []))))
    return _apply(cfg, settings)


def client_config(connect: list[str], *, settings: dict | None = None) -> zenoh.Config:
    """A client that connects to `connect` (loopback/unix) and listens on nothing."""
    if not connect:
        raise TelemetryError("client_config: give at least one endpoint to connect to")
    cfg = _base_config("client")
    cfg.insert_json5("connect/endpoints", json.dumps(_check_local(list(connect))))
    cfg.insert_json5("listen/endpoints", "[]")
    return _apply(cfg, settings)


def open_session(mode: str = "client", endpoints: list[str] | None = None, *,
                 connect: list[str] | None = None, settings: dict | None = None) -> zenoh.Session:
    """Open a loopback-only session: mode "router" listens on `endpoints` (and dials `connect`),
    "client" connects to `endpoints`."""
    endpoints = list(endpoints or [DEFAULT_ENDPOINT])
    if mode not in ("router", "client"):
        raise TelemetryError(f"mode: {mode!r} must be 'router' or 'client'")
    cfg = (router_config(endpoints, connect=connect, settings=settings) if mode == "router"
           else client_config(endpoints, settings=settings))
    import zenoh

    try:
        return zenoh.open(cfg)
    except zenoh.ZError as exc:
        if mode == "client":
            why = ("is a logger or `hil run` up, and does it accept these credentials?"
                   if any(k.startswith("transport/auth/") for k in settings or {})
                   else "is a logger or `hil run` up?")
            raise TelemetryError(f"no telemetry hub at {', '.join(endpoints)} ({why}): "
                                 f"{str(exc).split(' at ')[0]}") from None
        raise TelemetryError(f"cannot listen on {', '.join(endpoints)} (another run's hub?): "
                             f"{str(exc).split(' at ')[0]}") from None


def _listening(endpoint: str) -> bool:
    """Whether something accepts connections at a tcp or unix endpoint (a hub, up)."""
    endpoint = standing_for(endpoint)
    path = unix_socket_path(endpoint)
    proto, _, addr = str(endpoint).partition("/")
    try:
        if path is not None:
            with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
                s.settimeout(0.2)
                s.connect(path)
            return True
        if proto == "tcp":
            host, port = _host_port(addr)
            with socket.create_connection((host, int(port)), timeout=0.2):
                return True
    except (OSError, ValueError):
        return False
    return False


LISTENING_GRACE_S = 2.0  # a hub whose socket listens gets this long to take the session


def open_client_when_up(endpoints: list[str], settings: dict | None = None, wait_s: float = 10.0) -> zenoh.Session:
    """A client session to a hub that may still be starting (a role started beside its logger):
    tried again every 50 ms, for up to `wait_s`. A hub whose socket already listens may not take
    sessions yet (it binds before it serves); one that still refuses the session LISTENING_GRACE_S
    after it listened (its credentials) is an error then, without the rest of the wait."""
    now = time.monotonic()
    end, refused_until = now + wait_s, None
    while True:
        try:
            return open_session("client", endpoints, settings=settings)
        except TelemetryError:
            now = time.monotonic()
            if refused_until is None and any(_listening(ep) for ep in endpoints):
                refused_until = now + LISTENING_GRACE_S
            if now >= end or (refused_until is not None and now >= refused_until):
                raise
            time.sleep(0.05)


@contextlib.contextmanager
def loopback_session(mode: str = "client", endpoints: list[str] | None = None) -> Iterator[zenoh.Session]:
    """``with loopback_session("client", [ep]) as s:`` -- closes the session on the way out."""
    s = open_session(mode, endpoints)
    try:
        yield s
    finally:
        s.close()

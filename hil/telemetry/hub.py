"""The run's Zenoh hub: the router the roles publish to, and the read-only relay beside it.

`open_hub` opens it in the calling process: the logger does, by default, so a run has one
telemetry process. `python -m hil.telemetry.hub` runs it as a process of its own, which `hil
run` starts when a fault kills the hub (`kill:role=hub`), so that killing the hub and killing
the logger are different faults; the logger then joins it as a client.

Without credentials the hub is one open router on `endpoints`. With them (hil.telemetry.auth) it
is two routers: the authenticated hub on the unix endpoints (each in a private directory), and
the public relay on the tcp ones, which the hub dials on a private unix socket.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
from pathlib import Path

from hil.command import module_main
from hil.errors import TelemetryError
from hil.telemetry.auth import (
    check_private_dir,
    hub_settings,
    load_credentials,
    private_dir,
    relay_settings,
    relay_upstream,
    remove_private_dir,
    write_dictionary,
)
from hil.telemetry.session import open_session, unix_socket_path


class Hub:
    """The open session(s) of a hub; `session` is the one the roles reach."""

    def __init__(self, session, relay=None, relay_dir: Path | None = None):
        self.session, self.relay, self.relay_dir = session, relay, relay_dir

    def close(self) -> None:
        """The relay and its private directory (the caller closes `session`, once undeclared)."""
        if self.relay is not None:
            self.relay.close()
            self.relay = None
        remove_private_dir(self.relay_dir)
        self.relay_dir = None


def open_hub(run_id: str, endpoints: list[str], credentials: str | Path | None = None) -> Hub:
    if credentials is None:
        return Hub(open_session("router", endpoints))
    creds = load_credentials(credentials, run_id)
    private = [ep for ep in endpoints if unix_socket_path(ep)]
    public = [ep for ep in endpoints if not unix_socket_path(ep)]
    if not private:
        raise TelemetryError("an authenticated hub needs a unix-socket endpoint in a private "
                             "directory for the roles (hil.telemetry.auth.hub_endpoint); "
                             f"got only {', '.join(public)}")
    for ep in private:
        check_private_dir(Path(unix_socket_path(ep)).parent)
    # beside the roles' socket, in the directory its starter made (hil run's): a hub killed before
    # it could remove its relay's socket leaves nothing behind once that directory goes
    hub = Hub(None, relay_dir=private_dir("relay-", Path(unix_socket_path(private[0])).parent))
    try:
        upstream = []
        if public:
            upstream = [relay_upstream(hub.relay_dir)]
            hub.relay = open_session("router", public + upstream, settings=relay_settings())
        dictionary = write_dictionary(creds, hub.relay_dir)
        try:
            hub.session = open_session("router", private, connect=upstream,
                                       settings=hub_settings(run_id, dictionary))
        finally:
            dictionary.unlink()  # zenoh has read it
    except BaseException:
        hub.close()
        raise
    for ep in private:
        os.chmod(unix_socket_path(ep), 0o600)
    return hub


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run", required=True, dest="run_id", help="run id (the key hil/<ID>/...)")
    p.add_argument("--listen", nargs="+", required=True, metavar="EP", help="the hub's endpoints (loopback/unix)")
    p.add_argument("--credentials", default=None, metavar="FILE", help="the run's credentials (hil.telemetry.auth)")


def run(args) -> int:
    hub = open_hub(args.run_id, args.listen, args.credentials)
    stop = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())
    print(json.dumps({"event": "ready", "run_id": args.run_id, "endpoints": args.listen}), flush=True)
    try:
        stop.wait()
    finally:
        hub.session.close()
        hub.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    return module_main("python -m hil.telemetry.hub", __doc__.split("\n\n")[0], add_arguments, run, argv)


if __name__ == "__main__":
    sys.exit(main())

"""The frame both role processes (controller, plant) share: arguments, signals, status lines, exit.

A role reads one `RunConfig` (the file `hil run` writes, with command-line overrides), installs
signal handlers that unwind through its finally blocks, reports its progress as JSON lines on
stdout for the supervisor, and leaves without the interpreter's slow teardown.
"""
from __future__ import annotations

import json
import logging
import os
import signal
import sys
import threading

from hil.config import BusConfig, RunConfig, load_config, parse_nodes
from hil.errors import HilError, Terminated

EXIT_ERROR, EXIT_PROTECTIVE_STOP, EXIT_FAULT_STOP = 3, 4, 5


def install_signal_handlers() -> None:
    """The first SIGTERM/SIGINT raises Terminated; later ones are ignored, so that a second
    signal cannot cut the drives' shutdown short."""
    fired = []

    def handler(signum, frame):
        if not fired:
            fired.append(signum)
            raise Terminated(signum)

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


def emit(**event) -> None:
    """One JSON status line on stdout, read by `hil run`."""
    sys.stdout.write(json.dumps(event) + "\n")
    sys.stdout.flush()


def setup_logging(role: str) -> None:
    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format=f"{role}: %(levelname)s %(message)s")
    logging.getLogger("canopen").setLevel(logging.ERROR)


class SupervisorGone(HilError):
    """Standard input ended before the line a role started with --start-on-stdin waits for."""


def wait_for_start() -> None:
    """Block until a line arrives on stdin: the supervisor started this role early, to load its
    modules while the others get ready, and says when to go on."""
    if not sys.stdin.readline():
        raise SupervisorGone("standard input ended before the start line (the supervisor is gone)")


def add_common_arguments(p) -> None:
    p.add_argument("--config", help="run configuration (JSON), as `hil run` writes it")
    p.add_argument("--bus", help="python-can bus as INTERFACE[:CHANNEL], e.g. socketcan:vcan0")
    p.add_argument("--profile", choices=("classical", "fd"))
    p.add_argument("--nodes", help="node IDs, comma separated (classical: x,y; fd: one)")
    p.add_argument("--period", type=float, help="control period [s]")
    p.add_argument("--mode", choices=("lockstep", "realtime"))
    p.add_argument("--duration", type=float, help="seconds")
    p.add_argument("--controller", choices=("pid", "arc", "dcarc"))
    p.add_argument("--contour", choices=("circle", "ellipse"))
    p.add_argument("--set", type=int, choices=(1, 2, 3), dest="set_number")
    p.add_argument("--fmu", help="plant FMU path")
    p.add_argument("--out", help="directory for this role's record")
    p.add_argument("--run-id", help="the run's id on the telemetry hub (hil/<run id>/...)")
    p.add_argument("--telemetry", metavar="ENDPOINT", help="publish telemetry to the Zenoh hub at "
                   "ENDPOINT (loopback, e.g. tcp/127.0.0.1:7447); needs --run-id")


def config_from_args(args) -> RunConfig:
    cfg = load_config(args.config) if args.config else RunConfig()
    for name, key in (("profile", "profile"), ("period", "period"), ("mode", "mode"),
                      ("duration", "duration"), ("controller", "controller"), ("contour", "contour"),
                      ("set_number", "set"), ("fmu", "fmu"), ("out", "out"), ("run_id", "run_id")):
        value = getattr(args, name, None)
        if value is not None:
            setattr(cfg, key, value)
    if getattr(args, "drives", None):
        cfg.drives = args.drives
    if getattr(args, "telemetry", None):
        cfg.telemetry_connect = [args.telemetry]
    if args.nodes:
        cfg.node_ids = parse_nodes(args.nodes)
    if args.bus:
        keep = {k: v for k, v in cfg.bus.items() if k in ("fd", "bitrate", "data_bitrate")}
        cfg.bus = BusConfig.parse(args.bus, **keep).to_dict()
    if not cfg.bus:
        cfg.bus = BusConfig().to_dict()
    return cfg.validate()


# A realtime role locks its memory (mlockall, hil/rt/setup.py), and what a thread touches stays
# resident: its threads get stacks of this size instead of RLIMIT_STACK's 8 MiB (the C loops and
# the Python around them use a few pages of it), and numpy's OpenBLAS gets no worker thread, with
# its own stack and buffer, for the matrix products a role never computes.
ROLE_THREAD_STACK = 2 << 20


def lean_process() -> None:
    """Before a role imports numpy or starts a thread: the memory its threads map stays small."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    threading.stack_size(ROLE_THREAD_STACK)


def run_role(name: str, args, start, finish) -> int:
    """Run one role process.

    `start(cfg, keep)` builds the role, stores it in `keep["role"]` as soon as it exists, and runs
    it; `finish(cfg, role, rc)` saves what it recorded, also after an error or a signal. Exit codes:
    0 done, 2 bad configuration, 3 an error of the run (a `HilError`: bus, drive, FMU, ...),
    4 a protective stop (the safety envelope), 5 a fault stop (a drive
    fault, a reset, lost TPDOs: the master quick-stopped every axis), 143 stopped by a signal. Anything else is a bug:
    its traceback is printed, exit code 1."""
    setup_logging(name)
    try:
        cfg = config_from_args(args)
    except HilError as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        return 2
    install_signal_handlers()
    lean_process()
    keep: dict = {}
    rc = 1
    try:
        start(cfg, keep)
        rc = 0
    except Terminated as exc:
        print(f"{name}: stopped by {exc}", file=sys.stderr)
        rc = 143
    except HilError as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        rc = getattr(exc, "role_exit_code", EXIT_ERROR)
    finally:
        if "role" in keep:
            finish(cfg, keep["role"], rc)
    return rc

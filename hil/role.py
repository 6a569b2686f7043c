"""What the controller and plant processes share: configuration, signals, status lines, records."""
from __future__ import annotations

import json
import logging
import os
import signal
import sys
from pathlib import Path

import numpy as np

from .config import ConfigError, RunConfig


class Terminated(BaseException):
    """SIGTERM or SIGINT: unwind through the roles' finally blocks, which stop the drives."""


def install_signal_handlers() -> None:
    """The first SIGTERM/SIGINT raises Terminated; later ones are ignored, so that a second
    signal cannot cut the drives' shutdown short."""
    fired = []

    def handler(signum, frame):
        if not fired:
            fired.append(signum)
            raise Terminated(signal.Signals(signum).name)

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


def config_from_args(args) -> RunConfig:
    from .bus import BusConfig

    data = {}
    if args.config:
        try:
            data = json.loads(Path(args.config).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ConfigError(f"{args.config}: cannot read the run configuration: {exc}") from None
    cfg = RunConfig.from_dict(data) if data else RunConfig()
    for name, key in (("profile", "profile"), ("period", "period"), ("mode", "mode"),
                      ("duration", "duration"), ("controller", "controller"), ("contour", "contour"),
                      ("set_number", "set"), ("fmu", "fmu"), ("out", "out")):
        value = getattr(args, name, None)
        if value is not None:
            setattr(cfg, key, value)
    if args.nodes:
        try:
            cfg.node_ids = [int(n, 0) for n in args.nodes.split(",")]
        except ValueError:
            raise ConfigError(f"--nodes: {args.nodes!r} is not a comma-separated list of node IDs") from None
    if args.bus:
        keep = {k: v for k, v in cfg.bus.items() if k in ("fd", "bitrate", "data_bitrate")}
        cfg.bus = BusConfig.parse(args.bus, **keep).to_dict()
    if not cfg.bus:
        cfg.bus = BusConfig().to_dict()
    return cfg.validate()


def run_role(name: str, args, start, finish, errors: tuple) -> int:
    """The frame both role processes share: configuration, signals, one-line errors, records.

    `start(cfg, keep)` builds the role, stores it in `keep["role"]` as soon as it exists, and runs
    it; `finish(cfg, role, rc)` saves what it recorded, also after an error or a signal. Exit codes:
    0 done, 2 bad configuration, 3 an error of the role (`errors`), 143 stopped by a signal."""
    from .bus import BusError

    setup_logging(name)
    try:
        cfg = config_from_args(args)
    except (ConfigError, BusError, ValueError) as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        return 2
    install_signal_handlers()
    keep: dict = {}
    rc = 0
    try:
        start(cfg, keep)
    except Terminated as exc:
        print(f"{name}: stopped by {exc}", file=sys.stderr)
        rc = 143
    except errors as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        rc = 3
    finally:
        if "role" in keep:
            finish(cfg, keep["role"], rc)
    return rc


def exit_now(code: int) -> None:
    """Leave without the interpreter's teardown (slow with zenoh and numpy loaded): by now the
    record is saved and the bus closed, and a supervisor is waiting for us."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def save_record(out: str | None, name: str, rows: np.ndarray) -> Path | None:
    """np.save, uncompressed, so that writing it on SIGTERM is quick."""
    if not out:
        return None
    path = Path(out) / f"{name}.npy"
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npy")
    np.save(tmp, rows)
    tmp.replace(path)
    return path


def helpers_off_loop_cpu(cfg: RunConfig, loop_cpu: int | None) -> None:
    """Realtime mode: move this process to the other CPUs before it starts helper threads (zenoh's
    runtime, telemetry's sender), which inherit the affinity; the loop's thread then pins itself
    to `loop_cpu` (hil.realtime.setup_realtime) and has that CPU to itself."""
    import os

    if cfg.mode != "realtime" or loop_cpu is None:
        return
    others = set(os.sched_getaffinity(0)) - {loop_cpu}
    if others:
        os.sched_setaffinity(0, others)



class Telemetry:
    """A role's telemetry publisher, or a stand-in that does nothing when the run has none."""

    def __init__(self, cfg: RunConfig, role: str):
        self.pub = None
        self._session = None
        if cfg.telemetry_connect and cfg.run_id:
            from . import telemetry as tm

            self._session = tm.open_session("client", list(cfg.telemetry_connect))
            # the controller's sender thread runs above both loops (see Publisher); only Python
            # threads hold the GIL, so zenoh's own threads keep their normal priority
            prio = (min(cfg.rt_priority + 1, 99) if cfg.mode == "realtime" and cfg.rt_priority
                    and role == "controller" else None)
            self.pub = tm.Publisher(self._session, cfg.run_id, role, sender_priority=prio)
            if role == "controller":
                self.pub.serve_info(cfg.to_dict())

    @property
    def push(self):
        """The hot-path push, or None: callers test it once, outside their loop."""
        return self.pub.push if self.pub is not None else None

    def event(self, kind: str, **fields) -> None:
        if self.pub is not None:
            self.pub.event(kind, **fields)

    def close(self) -> dict:
        stats = {}
        if self.pub is not None:
            stats = self.pub.stats()
            self.pub.close()
            self.pub = None
        if self._session is not None:
            self._session.close()
            self._session = None
        return stats

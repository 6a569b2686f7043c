"""`python -m controller_rt` / `hil-controller`: the CANopen master and control loop as a process."""
from __future__ import annotations

import argparse
import logging
import os
import sys

from hil.role import (Terminated, add_common_arguments, config_from_args, emit,
                      install_signal_handlers, save_record, setup_logging)

log = logging.getLogger("hil.controller")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hil-controller", description=__doc__)
    add_common_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging("controller")
    from hil.bus import BusError
    from hil.config import ConfigError

    from .controller import ControllerRole
    from .cyclic import CyclicError
    from .master import BootError

    try:
        cfg = config_from_args(args)
    except (ConfigError, BusError, ValueError) as exc:
        print(f"controller: error: {exc}", file=sys.stderr)
        return 2
    install_signal_handlers()
    rc = 0
    role = None
    try:
        role = ControllerRole(cfg)
        emit(event="boot", nodes=list(role.profile.node_ids), bus=cfg.bus.get("interface"))
        role.run(progress=lambda k: emit(event="progress", cycle=k, cycles=cfg.cycles),
                 on_enabled=lambda: emit(event="enabled"))
    except Terminated as exc:
        print(f"controller: stopped by {exc}; drives disabled", file=sys.stderr)
        rc = 143
    except (BootError, CyclicError, BusError) as exc:
        print(f"controller: error: {exc}", file=sys.stderr)
        rc = 3
    if role is not None:
        cyc = role.cyclic
        save_record(cfg.out, "controller", cyc.record())
        emit(event="done", cycles=cyc.k, counts=cyc.counts, rc=rc)
    return rc


if __name__ == "__main__":
    code = main()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)  # the record is saved and the bus closed: skip a slow interpreter teardown

"""`python -m controller_rt` / `hil-controller`: the CANopen master and control loop as a process."""
from __future__ import annotations

import argparse
import logging

from hil.role import add_common_arguments, emit, exit_now, run_role, save_record

log = logging.getLogger("hil.controller")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hil-controller", description=__doc__)
    add_common_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from hil.bus import BusError

    from .controller import ControllerRole
    from .cyclic import CyclicError
    from .master import BootError

    def start(cfg, keep):
        role = keep["role"] = ControllerRole(cfg)
        emit(event="boot", nodes=list(role.profile.node_ids), bus=cfg.bus.get("interface"))
        role.run(progress=lambda k: emit(event="progress", cycle=k, cycles=cfg.cycles),
                 on_enabled=lambda: emit(event="enabled"))  # disables the drives however it ends

    def finish(cfg, role, rc):
        save_record(cfg.out, "controller", role.cyclic.record())
        emit(event="done", cycles=role.cyclic.k, counts=role.cyclic.counts, rc=rc)

    return run_role("controller", args, start, finish, (BootError, CyclicError, BusError))


if __name__ == "__main__":
    exit_now(main())

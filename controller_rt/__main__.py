"""`python -m controller_rt` / `hil-controller`: the CANopen master and control loop as a process."""
from __future__ import annotations

import argparse
import logging

from hil.command import exit_now
from hil.errors import HilError
from hil.role import add_common_arguments, emit, run_role, wait_for_start

log = logging.getLogger("hil.controller")


class DrivesMismatch(HilError):
    """--dry-run found drives that do not match their description: exit 1, as `hil run --dry-run`."""

    role_exit_code = 1


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hil-controller", description=__doc__)
    add_common_arguments(p)
    p.add_argument("--dry-run", action="store_true",
                   help="boot the drives, read and check them against --drives, print what would be set; enable nothing")
    p.add_argument("--drives", help="the drive description: a preset (bench, drive-1ms, drive-250us) or a TOML file")
    p.add_argument("--start-on-stdin", action="store_true",
                   help="load, then wait for a line on stdin before building the master and booting the drives "
                        "(hil run sends it once the plant and the logger are ready); end of input: exit")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    def start(cfg, keep):
        from .controller import ControllerRole  # heavy: imported once the configuration is known good

        if args.start_on_stdin:
            wait_for_start()
        role = keep["role"] = ControllerRole(cfg, dry_run=args.dry_run)
        if args.dry_run:
            report = role.dry_run()
            emit(event="dry_run", **report)
            if not report["match"]:
                raise DrivesMismatch(report["verdict"].splitlines()[0])
            return
        emit(event="boot", nodes=list(role.profile.node_ids), bus=cfg.bus.get("interface"))
        role.run(progress=lambda k: emit(event="progress", cycle=k, cycles=cfg.cycles),
                 on_enabled=lambda: emit(event="enabled"))  # disables the drives however it ends

    def finish(cfg, role, rc):
        if args.dry_run:
            return
        role.cyclic.rows.close()  # the record streamed to OUT/controller.rec as the cycles ran
        emit(event="done", rc=rc, **role.done_report())

    return run_role("controller", args, start, finish)


if __name__ == "__main__":
    exit_now(main())

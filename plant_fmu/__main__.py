"""`python -m plant_fmu` / `hil-plant`: CiA 402 drive simulator around the gantry FMU, as a process."""
from __future__ import annotations

import argparse
import logging
import os
import sys

from hil.role import (Terminated, add_common_arguments, config_from_args, emit,
                      install_signal_handlers, save_record, setup_logging)

log = logging.getLogger("hil.plant")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hil-plant", description=__doc__)
    add_common_arguments(p)
    p.add_argument("--serve-forever", action="store_true",
                   help="keep serving after NMT stop (default: exit once the run is stopped)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging("plant")
    from hil.bus import BusError
    from hil.config import ConfigError

    from .build import FMUBuildError
    from .fmu import FMUError
    from .plant import Plant

    try:
        cfg = config_from_args(args)
    except (ConfigError, BusError, ValueError) as exc:
        print(f"plant: error: {exc}", file=sys.stderr)
        return 2
    install_signal_handlers()
    plant = None
    rc = 0
    try:
        plant = Plant(cfg, exit_on_stop=not args.serve_forever)
        plant.open()
        if cfg.mode == "realtime" and (cfg.rt_priority or cfg.plant_cpu is not None):
            from hil.realtime import format_setup, setup_realtime

            prio = max(1, cfg.rt_priority - 1) if cfg.rt_priority else None
            log.info("real-time setup:\n%s", format_setup(setup_realtime(priority=prio, cpu=cfg.plant_cpu)))
            sys.setswitchinterval(50e-6)  # telemetry's sender thread gives the GIL back quickly
        emit(event="ready", nodes=[n.node_id for n in plant.nodes], fmu=plant.fmu_path)
        plant.serve()
    except Terminated as exc:
        print(f"plant: stopped by {exc}", file=sys.stderr)
        rc = 143
    except (FMUError, FMUBuildError, BusError) as exc:
        print(f"plant: error: {exc}", file=sys.stderr)
        rc = 3
    finally:
        if plant is not None:
            plant.close()
    if plant is not None:
        save_record(cfg.out, "plant", plant.record())
        emit(event="done", cycles=plant.k, counts=plant.counts, rc=rc)
    return rc


if __name__ == "__main__":
    code = main()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)  # the record is saved and the bus closed: skip a slow interpreter teardown

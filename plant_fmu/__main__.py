"""`python -m plant_fmu` / `hil-plant`: CiA 402 drive simulator around the gantry FMU, as a process."""
from __future__ import annotations

import argparse
import logging
import sys

from hil.command import exit_now
from hil.role import add_common_arguments, emit, run_role
from hil.rt.setup import GIL_SWITCH_S, format_setup, setup_realtime

log = logging.getLogger("hil.plant")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hil-plant", description=__doc__)
    add_common_arguments(p)
    p.add_argument("--serve-forever", action="store_true",
                   help="keep serving after NMT stop (default: exit once the run is stopped)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    def start(cfg, keep):
        from .plant import Plant  # heavy: imported once the configuration is known good

        plant = keep["role"] = Plant(cfg, exit_on_stop=not args.serve_forever)
        plant.open()
        if cfg.mode == "realtime" and (cfg.rt_priority or cfg.plant_cpu is not None) and plant.cycle_in == "python":

            prio = max(1, cfg.rt_priority - 1) if cfg.rt_priority else None
            log.info("real-time setup:\n%s", format_setup(setup_realtime(priority=prio, cpu=cfg.plant_cpu)))
            sys.setswitchinterval(GIL_SWITCH_S)
        emit(event="ready", nodes=[n.node_id for n in plant.nodes], fmu=plant.fmu_path)
        plant.serve()

    def finish(cfg, plant, rc):
        plant.rows.close()  # the record streamed to OUT/plant.rec as the cycles ran
        emit(event="done", rc=rc, **plant.done_report())
        plant.close()  # the bus, the FMU and the telemetry (which may take longest)

    return run_role("plant", args, start, finish)


if __name__ == "__main__":
    exit_now(main())

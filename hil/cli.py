"""`hil`: the bench's command line. Each subcommand builds one RunConfig and hands it on."""
from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path

from .config import CONTOUR_NAMES, CONTROLLERS, SETS, ConfigError, RunConfig


def _add_case_arguments(p: argparse.ArgumentParser, single: bool = True) -> None:
    if single:
        p.add_argument("--controller", choices=CONTROLLERS, default="dcarc")
        p.add_argument("--contour", choices=CONTOUR_NAMES, default="circle")
        p.add_argument("--set", type=int, choices=SETS, default=1, dest="set_number")
    p.add_argument("--duration", type=float, default=6.5, help="seconds of simulated time (default 6.5)")
    p.add_argument("--period", type=float, default=0.0002, help="control period Ts [s] (default 0.0002)")
    p.add_argument("--fmu", default=None, help="a plant FMU with the bench's variable names (default: build ours)")
    p.add_argument("--fmi", type=int, choices=(2, 3), default=2, help="FMI version of our FMU (default 2)")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="override a plant FMU parameter, repeatable (e.g. --param cog1_x=0)")
    p.add_argument("--pipeline", action="store_true",
                   help="two periods of transport delay, as the pipelined realtime loop has (run: realtime only)")
    p.add_argument("--rescale-gains", action="store_true",
                   help="scale the paper's gains (tuned for 0.2 ms) to the period: bandwidth x 0.2 ms / period")
    p.add_argument("--out", required=True, help="output directory")


def _parse_params(items: list[str]) -> dict[str, float]:
    params = {}
    for item in items:
        name, sep, value = item.partition("=")
        try:
            if not sep or not name:
                raise ValueError
            params[name.strip()] = float(value)
        except ValueError:
            raise ConfigError(f"--param: {item!r} is not NAME=NUMBER") from None
    return params


def _config(args) -> RunConfig:
    return RunConfig(
        controller=getattr(args, "controller", "dcarc"),
        contour=getattr(args, "contour", "circle"),
        set=getattr(args, "set_number", 1),
        duration=args.duration,
        period=args.period,
        fmu=args.fmu,
        fmi_version=args.fmi,
        plant_parameters=_parse_params(args.param),
        out=args.out,
        gain_scale=(0.0002 / args.period) if getattr(args, "rescale_gains", False) else 1.0,
        pipeline=getattr(args, "pipeline", False),
    ).validate()


def cmd_reference(args) -> int:
    from rich.console import Console
    from rich.progress import Progress

    from .reference import Interrupted, run_reference, write_run

    cfg = _config(args)
    out = Path(args.out)
    console = Console(stderr=True)
    with Progress(console=console, transient=True) as bar:
        task = bar.add_task(f"{cfg.controller} {cfg.contour} set {cfg.set}", total=cfg.cycles)
        try:
            cycles = run_reference(cfg, progress=lambda n: bar.update(task, advance=n))
        except Interrupted as exc:
            write_run(out, cfg, exc.cycles)
            console.print(f"interrupted: wrote the {exc.cycles.size} completed cycles to {out}")
            return 130
    idx = write_run(out, cfg, cycles)
    st = idx["settled"]
    print(f"{cfg.controller} {cfg.contour} set {cfg.set}: {idx['cycles']} cycles; "
          f"εc,rms {idx['ec_rms_um']:.2f} µm, εcM {idx['ec_max_um']:.2f} µm; "
          f"settled (t ≥ 0.5 s) εc,rms {st['ec_rms_um']:.2f} µm, εcM {st['ec_max_um']:.2f} µm; "
          f"u rms {idx['u_rms_V'][0]:.3f}/{idx['u_rms_V'][1]:.3f} V -> {out / 'indexes.json'}")
    return 0


def cmd_paper(args) -> int:
    from rich.console import Console

    from .paper import run_paper

    cfg = _config(args)
    out = Path(args.out)
    results = run_paper(cfg, out, jobs=args.jobs, console=Console(stderr=True))
    for contour, number in (("circle", 1), ("ellipse", 2)):
        print((out / f"table{number}.md").read_text())
    print(f"{len(results)} cases -> {out / 'results.json'}")
    return 0


def cmd_run(args) -> int:
    from rich.console import Console
    from rich.progress import Progress

    from . import run as hilrun
    from .bus import BusConfig

    cfg = _config(args)
    cfg.mode, cfg.profile, cfg.allow_overload = args.mode, args.profile, args.allow_overload
    cfg.telemetry_hub = None if args.no_telemetry else args.telemetry
    cfg.rt_priority, cfg.controller_cpu, cfg.plant_cpu = args.rt_priority, args.controller_cpu, args.plant_cpu
    cfg.clock = args.clock
    if args.nodes:
        try:
            cfg.node_ids = [int(n, 0) for n in args.nodes.split(",")]
        except ValueError:
            raise ConfigError(f"--nodes: {args.nodes!r} is not a comma-separated list of node IDs") from None
    cfg.validate()
    physical = BusConfig(bitrate=args.bitrate, data_bitrate=args.data_bitrate)
    bus = BusConfig.parse(args.bus, bitrate=args.bitrate, data_bitrate=args.data_bitrate) if args.bus else None
    out = Path(args.out)
    console = Console(stderr=True)
    cfg, busload = hilrun.prepare(cfg, physical, bus)
    console.print(f"bus {cfg.bus['interface']}:{cfg.bus['channel']}, profile {cfg.profile}, "
                  f"{cfg.mode}, worst-case bus load {100 * busload['load']:.1f} % of {cfg.period * 1e6:.0f} µs")
    with Progress(console=console, transient=True) as bar:
        task = bar.add_task(f"{cfg.controller} {cfg.contour} set {cfg.set} over {cfg.bus['interface']}",
                            total=cfg.cycles)
        try:
            idx = hilrun.run(cfg, out, busload, progress=lambda k: bar.update(task, completed=k))
        except hilrun.RunError as exc:
            console.print(f"[red]hil run: failed:[/red] {exc}")
            return 1
    st = idx["settled"]
    print(f"{cfg.controller} {cfg.contour} set {cfg.set} over {cfg.bus['interface']} ({cfg.mode}): "
          f"{idx['cycles']} cycles; εc,rms {idx['ec_rms_um']:.2f} µm, εcM {idx['ec_max_um']:.2f} µm; "
          f"settled εc,rms {st['ec_rms_um']:.2f} µm; late RPDOs {idx['late_rpdo']}, overruns {idx['overruns']} "
          f"-> {out / 'indexes.json'}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hil", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("reference", help="one case, controller and FMU in one process (no bus)")
    _add_case_arguments(p)
    p.set_defaults(func=cmd_reference)

    p = sub.add_parser("paper", help="all 18 cases of the paper, tables and figures")
    _add_case_arguments(p, single=False)
    p.add_argument("--jobs", type=int, default=None, help="parallel cases (default: one per core)")
    p.set_defaults(func=cmd_paper)

    p = sub.add_parser("run", help="plant, controller (and logger) as processes over CAN")
    _add_case_arguments(p)
    p.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    p.add_argument("--profile", choices=("classical", "fd"), default="fd")
    p.add_argument("--bus", default=None,
                   help="INTERFACE[:CHANNEL]: socketcan:vcan0, socketcan:can0, udp_multicast (in a private "
                        "namespace, as root); default: an existing vcan/can, else vcan0 if it can be made, else udp_multicast")
    p.add_argument("--nodes", default=None, help="node IDs, comma separated (classical: x,y; fd: one)")
    p.add_argument("--bitrate", type=int, default=1_000_000, help="physical nominal bitrate the schedule must fit")
    p.add_argument("--data-bitrate", type=int, default=8_000_000, help="physical CAN FD data bitrate")
    p.add_argument("--allow-overload", action="store_true",
                   help="run a schedule that does not fit the physical bitrate (vcan experiments)")
    p.add_argument("--telemetry", default="tcp/127.0.0.1:7447", metavar="ENDPOINT",
                   help="the Zenoh hub the logger hosts (loopback; default tcp/127.0.0.1:7447)")
    p.add_argument("--no-telemetry", action="store_true", help="no logger: indexes from the roles' records")
    p.add_argument("--rt-priority", type=int, default=80,
                   help="realtime mode: SCHED_FIFO priority of the controller (the plant gets one less); 0 for none")
    p.add_argument("--controller-cpu", type=int, default=1, help="realtime mode: CPU of the controller's loop")
    p.add_argument("--plant-cpu", type=int, default=0, help="realtime mode: CPU of the plant")
    p.add_argument("--clock", choices=("deadline", "naive"), default="deadline",
                   help="realtime loop: absolute deadlines (default), or the deliberately naive sleep(Ts)")
    p.set_defaults(func=cmd_run)

    # commands whose module has add_arguments(parser) and run(args)
    for name, module, text in (
            ("bench", "hil.bench", "benchmarks: figures, not pass/fail"),
            ("study", "hil.study", "hil study period: contour error against the period"),
            ("vcan-test", "hil.vcan", "run the tests marked vcan on a real vcan0 (natively or in a VM)"),
            ("decode", "hil.decode", "decode a CAN capture (candump -l) into per-cycle counts and commands"),
            ("logger", "hil.logger", "record a run's telemetry to MCAP, then indexes.json and report.md"),
            ("report", "hil.report", "recompute indexes.json, report.md and plots from a recording"),
            ("monitor", "hil.monitor", "live terminal view of the current or a named run"),
            ("build-fmu", "plant_fmu.build", "build the gantry FMUs (FMI 2.0 and 3.0) into the cache"),
            ("busload", "hil.busload", "worst-case bus time of one cycle's CANopen frames")):
        mod = importlib.import_module(module)
        p = sub.add_parser(name, help=text)
        mod.add_arguments(p)
        p.set_defaults(func=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except KeyboardInterrupt:
        print("hil: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # a clear one-line error for every expected failure
        from plant_fmu.build import FMUBuildError
        from plant_fmu.fmu import FMUError

        from .bus import BusError
        from .netns import NamespaceError

        if isinstance(exc, (ConfigError, FMUError, FMUBuildError, BusError, NamespaceError, ValueError, OSError)):
            print(f"hil {args.command}: error: {exc}", file=sys.stderr)
            return 2
        raise


if __name__ == "__main__":
    sys.exit(main())

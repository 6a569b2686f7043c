"""`hil`: the bench's command line. Each subcommand builds one RunConfig and hands it on."""
from __future__ import annotations

import argparse
import importlib
import json
import sys
from pathlib import Path

from hil.command import call, exit_now
from hil.config import (
    CONTOUR_NAMES,
    CONTROLLERS,
    PAPER_PERIOD_S,
    SETS,
    SETTLED_FROM_S,
    BusConfig,
    RunConfig,
    load_config,
    parse_nodes,
    schema_json,
)
from hil.errors import ConfigError
from hil.role import EXIT_FAULT_STOP, EXIT_PROTECTIVE_STOP

# What a command runs is imported in the command's function, and each module below imports its heavy
# dependencies where it uses them: building the parser (`hil --help`, `hil COMMAND --help`, the CLI
# reference) then imports no plotting, JIT, telemetry, Dask or FMU library (tests/test_imports.py).


def _add_case_arguments(p: argparse.ArgumentParser, single: bool = True) -> None:
    if single:
        p.add_argument("--controller", default="dcarc", metavar="LAW",
                       help=f"{', '.join(CONTROLLERS)} (the paper's C1-C3, default dcarc), a law registered under "
                            "the entry points hil.laws, or your own: path/to/law.py[:NAME] (examples/laws/)")
        p.add_argument("--contour", choices=CONTOUR_NAMES, default="circle")
        p.add_argument("--set", type=int, choices=SETS, default=1, dest="set_number")
    p.add_argument("--duration", type=duration, default=RunConfig.duration,
                   help=f"seconds of simulated time (default {RunConfig.duration:g}); inf or none: until Ctrl-C or a fault")
    p.add_argument("--period", type=float, default=PAPER_PERIOD_S, help=f"control period Ts [s] (default {PAPER_PERIOD_S})")
    p.add_argument("--fmu", default=None, help="a plant FMU with the bench's variable names (default: build ours)")
    p.add_argument("--fmi", type=int, choices=(2, 3), default=2, help="FMI version of our FMU (default 2)")
    p.add_argument("--drives", default="bench", metavar="NAME|FILE",
                   help="the drive description (hil.drives): bench (default), drive-1ms, drive-250us, or a TOML file")
    p.add_argument("--sim-drives", default=None, metavar="NAME|FILE",
                   help="the simulated drives' own description (default: --drives); a different one is refused at boot")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="override a plant FMU parameter, repeatable (e.g. --param cog1_x=0)")
    p.add_argument("--pipeline", action="store_true",
                   help="two periods of transport delay, as the pipelined realtime loop has (run: realtime only)")
    p.add_argument("--rescale-gains", action="store_true",
                   help="scale the paper's gains (tuned for 0.2 ms) to the period: bandwidth x 0.2 ms / period")
    if single:  # a gains file is for one controller
        p.add_argument("--gains", default=None, metavar="FILE",
                       help="a gains file for the controller and the period (hil tune) in place of the paper's gains")
    p.add_argument("--out", required=True, help="output directory")


def duration(text: str) -> float:
    """--duration: seconds, or inf / none for a run with no end."""
    if text.strip().lower() in ("inf", "none", "infinity"):
        return float("inf")
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds, inf or none") from None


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
    gains = getattr(args, "gains", None)
    if gains and getattr(args, "rescale_gains", False):
        raise ConfigError("--gains and --rescale-gains: a gains file is designed for its period; choose one")
    cfg = RunConfig(
        controller=getattr(args, "controller", "dcarc"),
        contour=getattr(args, "contour", "circle"),
        set=getattr(args, "set_number", 1),
        duration=args.duration,
        period=args.period,
        fmu=args.fmu,
        fmi_version=args.fmi,
        plant_parameters=_parse_params(args.param),
        out=args.out,
        gain_scale=(PAPER_PERIOD_S / args.period) if getattr(args, "rescale_gains", False) else 1.0,
        pipeline=getattr(args, "pipeline", False),
        drives=getattr(args, "drives", None) or "bench",
        sim_drives=getattr(args, "sim_drives", None),
        gains=gains,
    ).validate().absolute_paths()  # relative to the user's directory; the roles run in another
    from controller_rt.laws import find_law
    from controller_rt.laws.gains_file import load_run_gains

    find_law(cfg.controller)  # a law file that fails to load, or defines no Law: one line, before any process
    if gains:
        load_run_gains(cfg)  # a bad file: one line naming it and the key, before any process starts
    return cfg


def cmd_reference(args) -> int:
    from rich.console import Console
    from rich.progress import Progress

    from hil.experiments.reference import Interrupted, stream_reference

    cfg = _config(args)
    out = Path(args.out)
    console = Console(stderr=True)
    with Progress(console=console, transient=True) as bar:
        task = bar.add_task(f"{cfg.controller} {cfg.contour} set {cfg.set}", total=cfg.cycles)
        try:
            idx = stream_reference(out, cfg, progress=lambda n: bar.update(task, advance=n))
        except Interrupted as exc:
            console.print(f"interrupted: wrote the {exc.cycles} completed cycles and their indexes to {out}")
            return 130
    st = idx["settled"]
    print(f"{cfg.controller} {cfg.contour} set {cfg.set}: {idx['cycles']} cycles; "
          f"εc,rms {idx['ec_rms_um']:.2f} µm, εcM {idx['ec_max_um']:.2f} µm; "
          f"settled (t ≥ 0.5 s) εc,rms {st['ec_rms_um']:.2f} µm, εcM {st['ec_max_um']:.2f} µm; "
          f"u rms {idx['u_rms_V'][0]:.3f}/{idx['u_rms_V'][1]:.3f} V -> {out / 'indexes.json'}")
    return 0


def cmd_paper(args) -> int:
    from rich.console import Console

    from hil.experiments.paper import run_paper

    cfg = _config(args)
    out = Path(args.out)
    results = run_paper(cfg, out, jobs=args.workers or args.jobs, console=Console(stderr=True),
                        scheduler=args.scheduler)
    for number in (1, 2):  # table I: the circle, table II: the ellipse
        print((out / f"table{number}.md").read_text())
    print(f"{len(results)} cases -> {out / 'results.json'}")
    return 0


def cmd_run(args) -> int:
    from rich.console import Console
    from rich.progress import Progress

    from hil.experiments import run as hilrun
    from hil.faults import fault_list, format_fault_record
    from hil.rt.verdict import verdict_line

    cfg = _config(args)
    cfg.mode, cfg.profile, cfg.allow_overload = args.mode, args.profile, args.allow_overload
    cfg.telemetry_hub = None if args.no_telemetry else args.telemetry
    if args.no_plots:
        cfg.plots = False
    cfg.rt_priority, cfg.controller_cpu, cfg.plant_cpu = args.rt_priority, args.controller_cpu, args.plant_cpu
    cfg.clock = args.clock
    cfg.faults = [f.to_dict() for f in fault_list(args.fault, args.faults)]
    if args.nodes:
        cfg.node_ids = parse_nodes(args.nodes)
    cfg.validate()
    physical = BusConfig(bitrate=args.bitrate, data_bitrate=args.data_bitrate)
    bus = BusConfig.parse(args.bus, bitrate=args.bitrate, data_bitrate=args.data_bitrate) if args.bus else None
    out = Path(args.out)
    console = Console(stderr=True)
    cfg, busload = hilrun.prepare(cfg, physical, bus)
    if args.dry_run:
        report = hilrun.dry_run(cfg, out)
        print(format_dry_run(report))
        return 0 if report["match"] else 1
    console.print(f"bus {cfg.bus['interface']}:{cfg.bus['channel']}, profile {cfg.profile}, "
                  f"{cfg.mode}, worst-case bus load {100 * busload['load']:.1f} % of {cfg.period * 1e6:.0f} µs")
    with Progress(console=console, transient=True) as bar:
        task = bar.add_task(f"{cfg.controller} {cfg.contour} set {cfg.set} over {cfg.bus['interface']}",
                            total=cfg.cycles)
        try:
            idx = hilrun.run(cfg, out, busload, progress=lambda k: bar.update(task, completed=k))
        except hilrun.RunError as exc:
            if exc.outcome in ("fault", "envelope"):
                console.print(f"[yellow]hil run: {exc}[/yellow]")
                if exc.indexes and "faults" in exc.indexes:
                    print(format_fault_record(exc.indexes["faults"]))
                return EXIT_FAULT_STOP if exc.outcome == "fault" else EXIT_PROTECTIVE_STOP
            console.print(f"[red]hil run: failed:[/red] {exc}")
            return 1
    st = idx["settled"]
    timing = idx.get("timing", {})
    valid = timing.get("valid", True)
    print(f"{verdict_line(valid, timing.get('invalid_reasons', []))} — "
          f"{cfg.controller} {cfg.contour} set {cfg.set} over {cfg.bus['interface']} ({cfg.mode}): "
          f"{idx['cycles']} cycles; εc,rms {idx['ec_rms_um']:.2f} µm, εcM {idx['ec_max_um']:.2f} µm; "
          + (f"settled εc,rms {st['ec_rms_um']:.2f} µm; " if st.get("samples") else
             f"no settled window (t ≥ {SETTLED_FROM_S:g} s); ") +
          f"late RPDOs {idx['late_rpdo']}, overruns {idx['overruns']} "
          f"-> {out / 'indexes.json'}")
    if "faults" in idx:
        print(format_fault_record(idx["faults"]))
    return 1 if args.strict and not valid else 0


def format_dry_run(report: dict) -> str:
    lines = [f"drive description {report['description']!r}, period {report['period_us']} µs"]
    for entry in report["found"]:
        lines.append(f"node {entry['node']}: device type 0x{entry['device_type']:08X}")
        for ax in entry["axes"]:
            shown = ", ".join(f"{k} = {'—' if v is None else v}" for k, v in ax["objects"].items())
            lines.append(f"  axis {ax['axis']}: {shown}")
    for node, items in report["would_set"].items():
        lines.append(f"node {node} would get: " + ("; ".join(items) or "nothing beyond the standard set-up"))
    lines += [f"node {m['node']}: no {m['object']} {m['what']} (abort {m['abort']}, {m['meaning']}): {m['without']}"
              for m in report.get("missing", [])]
    lines += [f"note: {n}" for n in report.get("notes", [])]
    lines.append(report["verdict"])
    return "\n".join(lines)


def cmd_config(args) -> int:
    if args.schema:
        print(json.dumps(schema_json(), indent=2))
        return 0
    if not args.file:
        raise ConfigError("hil config: give a run configuration FILE to check, or --schema")
    cfg = load_config(args.file)
    print(f"{args.file}: a valid run configuration ({cfg.controller} {cfg.contour} set {cfg.set}, "
          f"{cfg.mode}, {cfg.duration:g} s at {cfg.period * 1e3:g} ms)")
    return 0


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The whole parser; with `command` (what main finds on its command line) the arguments of
    the commands that live in their own modules are added for that one alone, so that `hil --help`
    and every other command import none of those modules."""
    parser = argparse.ArgumentParser(prog="hil", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    _add_case_commands(sub)
    _add_run_command(sub)
    _add_config_command(sub)
    _add_module_commands(sub, command)
    _add_cli_reference_command(sub)
    return parser


def _add_case_commands(sub) -> None:
    """`hil reference` (one case, no bus) and `hil paper` (the paper's 18 cases)."""
    p = sub.add_parser("reference", help="one case, controller and FMU in one process (no bus)")
    _add_case_arguments(p)
    p.set_defaults(func=cmd_reference)

    p = sub.add_parser("paper", help="all 18 cases of the paper, tables and figures")
    _add_case_arguments(p, single=False)
    p.add_argument("--jobs", type=int, default=None, help="parallel cases (default: one per core); as --workers")
    p.add_argument("--workers", type=int, default=None, help="local Dask worker processes (default: one per core)")
    p.add_argument("--scheduler", default="local", help="'local' (default) or tcp://HOST:PORT of a Dask scheduler")
    p.set_defaults(func=cmd_paper)


def _add_run_command(sub) -> None:
    """`hil run`: one case with plant and controller as processes over CAN."""
    p = sub.add_parser("run", help="plant, controller (and logger) as processes over CAN")
    _add_case_arguments(p)
    p.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    p.add_argument("--profile", choices=("classical", "fd"), default="fd")
    p.add_argument("--bus", default=None,
                   help="INTERFACE[:CHANNEL]: socketcan:vcan0, socketcan:can0, hostbus (processes of this "
                        "machine, no root), udp_multicast (in a private namespace, as root); default: an "
                        "existing vcan/can interface, else hostbus")
    p.add_argument("--nodes", default=None, help="node IDs, comma separated (classical: x,y; fd: one)")
    p.add_argument("--bitrate", type=int, default=1_000_000, help="physical nominal bitrate the schedule must fit")
    p.add_argument("--data-bitrate", type=int, default=8_000_000, help="physical CAN FD data bitrate")
    p.add_argument("--allow-overload", action="store_true",
                   help="run a schedule that does not fit the physical bitrate (vcan experiments)")
    p.add_argument("--telemetry", default="tcp/127.0.0.1:7447", metavar="ENDPOINT",
                   help="the Zenoh hub the logger hosts (loopback; default tcp/127.0.0.1:7447)")
    p.add_argument("--no-telemetry", action="store_true", help="no logger: indexes from the roles' records")
    p.add_argument("--no-plots", action="store_true",
                   help="no PNG figures (hil report RECORDING draws them later): a faster end of the run")
    p.add_argument("--rt-priority", type=int, default=80,
                   help="realtime mode: SCHED_FIFO priority of the controller (the plant gets one less); 0 for none")
    p.add_argument("--controller-cpu", type=int, default=1, help="realtime mode: CPU of the controller's loop")
    p.add_argument("--plant-cpu", type=int, default=0, help="realtime mode: CPU of the plant")
    p.add_argument("--strict", action="store_true",
                   help="exit non-zero when the run's timing verdict is INVALID (indexes.json timing.valid)")
    p.add_argument("--clock", choices=("deadline", "naive", "catchup"), default="deadline",
                   help="realtime loop: absolute deadlines, missed ticks skipped (default); the deliberately broken "
                        "naive sleep(Ts) loop, or catchup (missed SYNCs sent in a burst after a stall)")
    p.add_argument("--dry-run", action="store_true",
                   help="boot the drives, read and check them against the description, print what would be set; "
                        "enable nothing")
    p.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="inject a fault, e.g. drop:frames=TPDO,at=1.0,burst=5 (repeatable; grammar: hil faults "
                        "grammar, docs/faults.md)")
    p.add_argument("--faults", default=None, metavar="FILE.toml", help="a fault scenario (version = 1, [[fault]] tables)")
    # by the time it returns, its children are reaped and its files closed
    p.set_defaults(func=cmd_run, exit_at_once=True)


def _add_config_command(sub) -> None:
    """`hil config`: check a run configuration, or print the schema."""
    p = sub.add_parser("config", help="check a run configuration file, or print the configuration's schema")
    p.add_argument("file", nargs="?", help="a run configuration (JSON), as hil run writes it")
    p.add_argument("--schema", action="store_true", help="print every field's type, range, unit and default")
    p.set_defaults(func=cmd_config)


def _add_module_commands(sub, command: str | None = None) -> None:
    """The commands whose module has add_arguments(parser) and run(args): each module imported
    only where its arguments are wanted (build_parser)."""
    for name, module, text in (
            ("bench", "hil.experiments.bench", "benchmarks: figures, not pass/fail"),
            ("study", "hil.experiments.study", "hil study period: contour error against the period"),
            ("tune", "hil.experiments.tune", "gains for a control period from the nominal model, with margins"),
            ("faults", "hil.experiments.fault_matrix", "the standard fault matrix, or the fault grammar"),
            ("campaign", "hil.experiments.campaign", "a test campaign (TOML) on Dask: cases, table, criteria"),
            ("vcan-test", "hil.ci.vcan_runner", "run the tests marked vcan on a real vcan0 (natively or in a VM)"),
            ("decode", "hil.can.decode", "decode a CAN capture (candump -l) into per-cycle counts and commands"),
            ("logger", "hil.telemetry.logger", "record a run's telemetry to MCAP, then indexes.json and report.md"),
            ("report", "hil.telemetry.report", "recompute indexes.json, report.md and plots from a recording"),
            ("monitor", "hil.telemetry.monitor", "live terminal view of the current or a named run"),
            ("view", "hil.telemetry.view", "watch a run live in Rerun or Foxglove, or a recording"),
            ("build-fmu", "plant_fmu.build", "build the gantry FMUs (FMI 2.0 and 3.0) into the cache"),
            ("build", "hil.experiments.build", "compile everything the bench compiles (FMUs, C libraries, laws) into the cache"),
            ("busload", "hil.can.busload", "worst-case bus time of one cycle's CANopen frames")):
        p = sub.add_parser(name, help=text)
        if command is not None and command != name:
            continue
        mod = importlib.import_module(module)
        mod.add_arguments(p)
        p.set_defaults(func=mod.run)


def _add_cli_reference_command(sub) -> None:
    """`hil cli-reference`: docs/cli.md from this parser."""
    p = sub.add_parser("cli-reference", help="the command-line reference (docs/cli.md), generated from this parser")
    p.add_argument("--write", action="store_true", help="rewrite the generated part of the file")
    p.add_argument("--check", action="store_true",
                   help="exit 1 when the file's generated part differs from the parser's")
    p.add_argument("--file", default=None, metavar="FILE", help="the markdown file (default: docs/cli.md of the source)")
    p.set_defaults(func=cmd_cli_reference)


def cmd_cli_reference(args) -> int:
    from hil.cli_reference import run_cli_reference

    return run_cli_reference(args)


def main(argv: list[str] | None = None, exit_at_once: bool = False) -> int:
    """`hil ...`; with `exit_at_once` (the console script), a command that has nothing left to
    tear down leaves without the interpreter's teardown (hil.command.exit_now)."""
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser(command=next((a for a in argv if not a.startswith("-")), ""))
    args = parser.parse_args(argv)
    rc = call(f"hil {args.command}", args.func, args)
    if exit_at_once and getattr(args, "exit_at_once", False):
        exit_now(rc)
    return rc


def script() -> int:
    """The `hil` console script."""
    return main(exit_at_once=True)


if __name__ == "__main__":
    sys.exit(script())

"""`hil run`: real processes on a real multi-process transport, supervised."""
import json
import os
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from hil.cli import main
from hil.config import BusConfig, RunConfig
from hil.experiments import run as hilrun
from hil.experiments.reference import run_reference
from hil.indexes import compute_indexes
from hil.net import free_port
from hil.record import load_cycles

ROOT = Path(__file__).resolve().parents[1]
needs_root = pytest.mark.skipif(os.geteuid() != 0, reason="udp_multicast runs in a private network namespace, which needs root")


def namespaces():
    return set(subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout.split())


@needs_root
@pytest.mark.parametrize("profile", ["fd", "classical"])
def test_udp_multicast_in_a_namespace_equals_the_reference(tmp_path, profile):
    before = namespaces()
    out = tmp_path / "run"
    # set 3 for 5 s: its disturbance switches on (1.86 s) and off (4.86 s) inside the run
    args = ["run", "--bus", "udp_multicast", "--profile", profile, "--controller", "arc", "--contour",
            "ellipse", "--set", "3", "--duration", "5.0", "--out", str(out)]
    if profile == "classical":
        args += ["--period", "0.001"]  # fits classical CAN at 1 Mbit/s
    assert main(args) == 0
    got = load_cycles(out / "cycles.rec")
    period = 0.001 if profile == "classical" else 0.0002
    ref = run_reference(RunConfig(controller="arc", contour="ellipse", set=3, duration=5.0, period=period))
    assert got.size == ref.size
    assert (ref["d_y"] != 0).any() and ref["d_y"][-1] == 0
    for field in ("enc_x", "enc_y", "cmd_x", "cmd_y", "x", "y", "d_y"):
        np.testing.assert_array_equal(got[field], ref[field], err_msg=field)
    idx = json.loads((out / "indexes.json").read_text())
    assert idx["late_rpdo"] == 0 and idx["cycles"] == ref.size
    # the logger computed these from its recording of the telemetry: equal to the reference's
    assert idx["lost_samples"]["total"] == 0
    want = compute_indexes(ref, "ellipse")
    for key in ("ec_rms_um", "ec_max_um", "true_ec_rms_um", "true_ec_max_um"):
        assert idx[key] == pytest.approx(want[key], rel=1e-9)
        assert idx["first_period"][key] == pytest.approx(want["first_period"][key], rel=1e-9)
        assert idx["settled"][key] == pytest.approx(want["settled"][key], rel=1e-9)
    assert idx["u_rms_V"] == pytest.approx(want["u_rms_V"], rel=1e-9)
    assert (out / "recording.mcap").stat().st_size > 0 and (out / "report.md").exists()
    # the run's own namespace existed and is gone (other suites' namespaces may come and go meanwhile)
    ns = json.loads((out / "config.json").read_text())["bus"]["netns"]
    assert ns.startswith("hil-") and ns not in before and ns not in namespaces()


def test_a_schedule_that_cannot_fit_is_refused_with_the_numbers(tmp_path, capsys):
    rc = main(["run", "--profile", "classical", "--period", "0.0002", "--bitrate", "1000000",
               "--duration", "0.1", "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert rc == 2
    assert "485.0 µs" in err and "242.5 %" in err and "650 µs" in err and "--allow-overload" in err


def test_bad_fmu_is_a_clear_error(tmp_path, capsys):
    rc = main(["run", "--fmu", str(tmp_path / "nope.fmu"), "--duration", "0.1", "--out", str(tmp_path)])
    assert rc == 2
    assert "nope.fmu" in capsys.readouterr().err


def _running(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


@needs_root
def test_when_the_plant_dies_the_controller_stops_within_100_ms(tmp_path):
    """The supervisor polls every 5 ms and gives SIGTERM 50 ms before SIGKILL, so the controller is
    gone about 60 ms after the plant (sooner when it finishes its SIGTERM shutdown within the
    grace). The check is the README's 100 ms: the rest is for scheduling noise on a loaded 2-core
    VM."""
    before = namespaces()
    cfg = RunConfig(duration=60.0)
    cfg, busload = hilrun.prepare(cfg, BusConfig(), BusConfig.parse("udp_multicast"))
    seen = {}
    threads = []

    def killer(procs):
        def go():
            time.sleep(1.5)
            pid = procs["controller"].pid
            procs["plant"].kill()
            t0 = time.monotonic()
            # Popen.wait(timeout) polls at 0.5, 1, 2 ... 32, then every 50 ms: a death at 63 ms
            # showed at 113.5 ms. /proc, every millisecond: gone, or a zombie the run reaps later.
            while time.monotonic() - t0 < 5 and _running(pid):
                time.sleep(0.001)
            seen["dt"] = time.monotonic() - t0
        threads.append(threading.Thread(target=go, daemon=True))
        threads[0].start()

    with pytest.raises(hilrun.RunError, match=r"plant was killed by SIGKILL before the run ended"):
        hilrun.run(cfg, tmp_path, busload, on_start=killer)
    threads[0].join(5)
    print(f"controller gone {1000 * seen['dt']:.1f} ms after the plant died")
    assert seen["dt"] < 0.100, seen
    ns = cfg.bus["netns"]  # the run's own namespace, gone with it
    assert ns.startswith("hil-") and ns not in before and ns not in namespaces()
    # what was recorded up to the death is kept
    assert (tmp_path / "controller.rec").exists()


def test_compose_file_commands_are_valid_cli_invocations():
    import yaml

    from controller_rt.__main__ import build_parser as controller_parser
    from hil.cli import build_parser as hil_parser
    from hil.role import config_from_args
    from plant_fmu.__main__ import build_parser as plant_parser

    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    services = compose["services"]
    assert {"plant", "controller", "zenoh", "logger"} <= set(services)
    parsers = {"hil-plant": plant_parser, "hil-controller": controller_parser}
    run_ids, hubs = set(), set()
    for name in ("plant", "controller"):
        svc = services[name]
        assert svc["network_mode"] == "host"  # to share the host's vcan0
        cmd = svc["command"]
        args = parsers[cmd[0]]().parse_args(cmd[1:])  # argparse exits on a bad option
        cfg = config_from_args(args)  # and the values must make a valid configuration
        assert cfg.bus["interface"] == "socketcan" and cfg.bus["channel"] == "vcan0"
        run_ids.add(cfg.run_id)
        hubs.update(cfg.telemetry_connect)
    logger = services["logger"]
    assert logger["command"][:2] == ["hil", "logger"] and logger["network_mode"] == "host"
    largs = hil_parser().parse_args(logger["command"][1:])
    run_ids.add(largs.run_id)
    hubs.update(largs.connect)
    assert len(run_ids) == 1 and None not in run_ids  # the roles publish where the logger records
    zenoh_cmd = services["zenoh"]["command"]
    assert hubs == {zenoh_cmd[zenoh_cmd.index("--listen") + 1]} == {"tcp/127.0.0.1:7447"}
    assert "--no-multicast-scouting" in zenoh_cmd
    assert services["zenoh"]["image"].startswith("eclipse/zenoh")
    assert services["zenoh"]["network_mode"] == "host"
    assert largs.out.startswith("/results/") and "./results:/results" in logger["volumes"]


def _bench_sockets(pids, netns_name=None):
    """(local address, pid) of every TCP/UDP socket the given processes hold, from `ss -tunap`
    (run inside the network namespace `netns_name` if given)."""
    prefix = ["ip", "netns", "exec", netns_name] if netns_name else []
    out = subprocess.run([*prefix, "ss", "-tunapH"], capture_output=True, text=True).stdout
    found = []
    for line in out.splitlines():
        for pid in pids:
            if f"pid={pid}," in line:
                found.append((line.split()[4], pid))
    return found


@needs_root
def test_no_bench_socket_on_a_non_loopback_address(tmp_path):
    """On the host, every socket of the bench's processes is on loopback (the telemetry hub);
    inside the run's private namespace, where the roles' CAN sockets live, loopback is the only
    interface there is, so a socket bound to any address there cannot reach another machine."""
    port = free_port()
    cfg = RunConfig(duration=10.0, telemetry_hub=f"tcp/127.0.0.1:{port}")
    cfg, busload = hilrun.prepare(cfg, BusConfig(), BusConfig.parse("udp_multicast"))
    seen = {}

    def watch(procs):
        def go():
            # looked at until the hub and both roles' CAN sockets are there: a lockstep run in C
            # may be over within a second of its start
            pids = [p.pid for p in procs.values()] + [os.getpid()]
            ns = cfg.bus["netns"]
            while True:
                seen["sockets"] = _bench_sockets(pids)
                seen["ns_sockets"] = _bench_sockets(pids, ns)
                seen["full"] = (any(f"127.0.0.1:{port}" in a for a, _ in seen["sockets"])
                                and len({pid for _, pid in seen["ns_sockets"]}) >= 2)
                if seen["full"] or all(p.poll() is not None for p in procs.values()):
                    break
                time.sleep(0.05)
            seen["ns_links"] = subprocess.run(["ip", "netns", "exec", ns, "ip", "-o", "link", "show"],
                                              capture_output=True, text=True).stdout
        t = threading.Thread(target=go, daemon=True)
        t.start()
        seen["thread"] = t

    hilrun.run(cfg, tmp_path, busload, on_start=watch)
    seen["thread"].join(5)
    socks = seen["sockets"]
    assert any(f"127.0.0.1:{port}" in a for a, _ in socks)  # the hub is there, so ss did see the bench
    bad = [a for a, _ in socks if not (a.startswith("127.") or a.startswith("[::1]"))]
    assert not bad, bad
    roles = {pid for _, pid in seen["ns_sockets"]}
    assert len(roles) >= 2, seen["ns_sockets"]  # the plant's and the controller's CAN sockets
    links = [line.split(":")[1].strip() for line in seen["ns_links"].splitlines()]
    assert links == ["lo"], seen["ns_links"]


@needs_root
def test_killing_the_logger_over_udp_multicast_leaves_the_run_going_and_a_readable_recording(tmp_path):
    """Telemetry is not in the control path (issue 12): the logger dies, the run completes with
    its indexes from the roles' own records, and names what was lost."""
    from hil.faults import parse_spec
    from hil.telemetry.recording import read_recording

    # killed by the run's injector 2 s into 3 s of lockstep, by the run's own cycles: a wall-clock
    # kill may come after a lockstep run in C is over
    cfg = RunConfig(duration=3.0, telemetry_hub=f"tcp/127.0.0.1:{free_port()}",
                    faults=[parse_spec("kill:role=logger,at=2.0").to_dict()])
    cfg, busload = hilrun.prepare(cfg, BusConfig(), BusConfig.parse("udp_multicast"))
    try:
        idx = hilrun.run(cfg, tmp_path, busload)
    except hilrun.RunError as exc:
        assert exc.indexes is not None, str(exc)
        idx = exc.indexes
    assert idx["outcome"] == "completed" and idx["cycles"] == cfg.cycles, (idx["outcome"], idx["cycles"])
    assert "logger was killed by SIGKILL during the run" in idx["faults"]["telemetry_lost"]
    rec = read_recording(tmp_path / "recording.mcap")
    # what was flushed before the kill (a chunk every FLUSH_EVERY_S): at least one, no gap
    assert 0 < rec.controller.size <= cfg.cycles and rec.plant.size > 0
    assert np.array_equal(rec.controller["k"], np.arange(rec.controller.size))
    assert main(["report", str(tmp_path / "recording.mcap"), "--out", str(tmp_path / "offline")]) == 0
    assert (tmp_path / "offline" / "report.md").exists()


def test_a_controller_started_early_waits_for_its_start_line_and_leaves_when_there_is_none(tmp_path):
    """`hil run` starts the controller beside the plant and tells it when to boot the drives (a
    line on its stdin). Until then it opens no bus; if its stdin ends first (the supervisor is
    gone), it leaves with one line and the run-error code, never a traceback."""
    from hil import children
    from hil.can.hostbus import base_directory

    config = tmp_path / "config.json"
    channel = f"early-{os.getpid()}"
    cfg = RunConfig(mode="lockstep", duration=0.2, bus=BusConfig.parse(f"hostbus:{channel}").to_dict())
    config.write_text(json.dumps(cfg.to_dict()))
    proc = children.start(children.python_module("controller_rt", "--config", str(config), "--start-on-stdin"),
                          stdin=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        time.sleep(1.0)  # long enough to have imported everything and, without the wait, opened the bus
        assert proc.poll() is None
        assert not list((Path(base_directory()) / channel).glob(f"{proc.pid}-*.sock"))  # no bus yet
        out, err = proc.communicate(timeout=30)  # closes its stdin first
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 3, err
    assert err.strip().splitlines()[-1] == ("controller: error: standard input ended before the start line "
                                            "(the supervisor is gone)"), err
    assert "Traceback" not in err and "boot" not in out

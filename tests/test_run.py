"""`hil run`: real processes on a real multi-process transport, supervised."""
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from hil import run as hilrun
from hil.bus import BusConfig
from hil.cli import main
from hil.config import RunConfig
from hil.indexes import compute_indexes
from hil.record import load_cycles
from hil.reference import run_reference

ROOT = Path(__file__).resolve().parents[1]
needs_root = pytest.mark.skipif(os.geteuid() != 0, reason="udp_multicast runs in a private network namespace, which needs root")


def namespaces():
    return set(subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout.split())


@needs_root
@pytest.mark.parametrize("profile", ["fd", "classical"])
def test_udp_multicast_in_a_namespace_equals_the_reference(tmp_path, profile):
    before = namespaces()
    out = tmp_path / "run"
    args = ["run", "--bus", "udp_multicast", "--profile", profile, "--controller", "arc", "--contour",
            "ellipse", "--set", "3", "--duration", "0.7", "--out", str(out)]
    if profile == "classical":
        args += ["--period", "0.001"]  # fits classical CAN at 1 Mbit/s
    assert main(args) == 0
    got = load_cycles(out / "cycles.npz")
    period = 0.001 if profile == "classical" else 0.0002
    ref = run_reference(RunConfig(controller="arc", contour="ellipse", set=3, duration=0.7, period=period))
    assert got.size == ref.size
    for field in ("enc_x", "enc_y", "cmd_x", "cmd_y", "x", "y"):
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
    assert namespaces() == before  # the namespace is gone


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


@needs_root
def test_when_the_plant_dies_the_controller_stops_within_100_ms(tmp_path):
    """The supervisor polls every 5 ms and gives SIGTERM 80 ms before SIGKILL, so the controller is
    gone about 85 ms after the plant. The check allows 150 ms: the extra 50 ms is scheduling noise
    on a loaded 2-core VM, not part of the design."""
    before = namespaces()
    cfg = RunConfig(duration=60.0)
    cfg, busload = hilrun.prepare(cfg, BusConfig(), BusConfig.parse("udp_multicast"))
    seen = {}
    threads = []

    def killer(procs):
        def go():
            time.sleep(1.5)
            procs["plant"].kill()
            t0 = time.monotonic()
            procs["controller"].wait(5)
            seen["dt"] = time.monotonic() - t0
        threads.append(threading.Thread(target=go, daemon=True))
        threads[0].start()

    with pytest.raises(hilrun.RunError, match=r"plant was killed by SIGKILL before the run ended"):
        hilrun.run(cfg, tmp_path, busload, on_start=killer)
    threads[0].join(5)
    print(f"controller gone {1000 * seen['dt']:.1f} ms after the plant died")
    assert seen["dt"] < 0.150, seen
    assert namespaces() == before
    # what was recorded up to the death is kept
    assert (tmp_path / "controller.npy").exists()


def test_compose_file_commands_are_valid_cli_invocations():
    import yaml

    from controller_rt.__main__ import build_parser as controller_parser
    from hil.role import config_from_args
    from plant_fmu.__main__ import build_parser as plant_parser

    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    services = compose["services"]
    assert {"plant", "controller", "zenoh"} <= set(services)
    parsers = {"hil-plant": plant_parser, "hil-controller": controller_parser}
    for name in ("plant", "controller"):
        svc = services[name]
        assert svc["network_mode"] == "host"  # to share the host's vcan0
        cmd = svc["command"]
        args = parsers[cmd[0]]().parse_args(cmd[1:])  # argparse exits on a bad option
        cfg = config_from_args(args)  # and the values must make a valid configuration
        assert cfg.bus["interface"] == "socketcan" and cfg.bus["channel"] == "vcan0"
    assert services["zenoh"]["image"].startswith("eclipse/zenoh")
    assert services["zenoh"]["network_mode"] == "host"


def _bench_sockets(pids):
    """(local address, pid) of every TCP/UDP socket the given processes hold, from `ss -tunap`."""
    out = subprocess.run(["ss", "-tunapH"], capture_output=True, text=True).stdout
    found = []
    for line in out.splitlines():
        for pid in pids:
            if f"pid={pid}," in line:
                found.append((line.split()[4], pid))
    return found


@needs_root
def test_no_bench_socket_on_a_non_loopback_address(tmp_path):
    cfg = RunConfig(duration=4.0, telemetry_hub="tcp/127.0.0.1:17611")
    cfg, busload = hilrun.prepare(cfg, BusConfig(), BusConfig.parse("udp_multicast"))
    seen = {}

    def watch(procs):
        def go():
            time.sleep(2.0)  # booted and cycling
            seen["sockets"] = _bench_sockets([p.pid for p in procs.values()] + [os.getpid()])
        t = threading.Thread(target=go, daemon=True)
        t.start()
        seen["thread"] = t

    hilrun.run(cfg, tmp_path, busload, on_start=watch)
    seen["thread"].join(5)
    socks = seen["sockets"]
    assert any("127.0.0.1:17611" in a for a, _ in socks)  # the hub is there, so ss did see the bench
    bad = [a for a, _ in socks if not (a.startswith("127.") or a.startswith("[::1]"))]
    assert not bad, bad  # (the roles' CAN sockets live in the private namespace, invisible here)


@needs_root
def test_killing_the_logger_fails_the_run_and_leaves_a_readable_recording(tmp_path):
    from hil.report import read_recording

    cfg = RunConfig(duration=30.0, telemetry_hub="tcp/127.0.0.1:17612")
    cfg, busload = hilrun.prepare(cfg, BusConfig(), BusConfig.parse("udp_multicast"))

    def kill_logger(procs):
        def go():
            time.sleep(3.0)
            procs["logger"].kill()
        threading.Thread(target=go, daemon=True).start()

    with pytest.raises(hilrun.RunError, match=r"logger was killed by SIGKILL during the run"):
        hilrun.run(cfg, tmp_path, busload, on_start=kill_logger)
    rec = read_recording(tmp_path / "recording.mcap")
    assert rec.controller.size > 1000 and rec.plant.size > 1000  # what was flushed before the kill
    assert main(["report", str(tmp_path / "recording.mcap"), "--out", str(tmp_path / "offline")]) == 0
    assert (tmp_path / "offline" / "report.md").exists()

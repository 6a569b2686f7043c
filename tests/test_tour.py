"""The README's first tour, command by command, from a directory that is not the checkout, with
relative paths (issue 29): every output lands where its relative path says, in the directory the
command was given in, although the roles run in the checkout (hil.children).

Each command is the README's, shortened (a fraction of a second of simulated time, one controller,
one fault kind, a two-case campaign) and, where it runs a hub, given a hub port the kernel chose
(hil.net.free_port) in place of the default 7447, so that the tests can run beside another bench.
Each command is bounded in time; one that overruns gets Ctrl-C (the supervisor then stops its
roles) and the test fails."""
from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hil.net import free_port
from plant_fmu.build import ensure_fmu

CONSOLE_SCRIPT = Path(sys.executable).with_name("hil")  # .venv/bin/hil, as the README runs it
HIL = [str(CONSOLE_SCRIPT)] if CONSOLE_SCRIPT.exists() else [sys.executable, "-m", "hil.cli"]
TIMEOUT_S = 120.0
INTERRUPT_GRACE_S = 15.0
EXIT_FAULT_STOP = 5  # README: `hil run` exits 5 on a fault stop

SMALL_CAMPAIGN = """\
[campaign]
name = "robustness"
duration = 0.2

[axes]
controller = ["pid", "dcarc"]
contour = ["circle"]
set = [1]

[draws]
plants = 1
seed = 2010
mass = "bounds38"
viscous = "bounds38"

[[criteria]]
name = "DCARC no worse than PID"
expr = "dcarc.ec_rms_um <= pid.ec_rms_um"
"""


def _interrupt(proc: subprocess.Popen) -> None:
    """Ctrl-C, so that the supervisor stops the roles it started; SIGKILL if that does not end it."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(INTERRUPT_GRACE_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def hil(cwd: Path, *args: str, expect: int | tuple[int, ...] = 0, timeout: float = TIMEOUT_S) -> str:
    """Run `hil ARGS` in `cwd`; its stdout. Fails on another exit code than `expect` (one or a
    tuple), a traceback or overrunning."""
    proc = subprocess.Popen([*HIL, *args], cwd=cwd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        _interrupt(proc)
        out, err = proc.communicate()
        pytest.fail(f"hil {' '.join(args)}: still running after {timeout:g} s\n{out[-2000:]}\n{err[-3000:]}")
    finally:
        _interrupt(proc)
    shown = f"hil {' '.join(args)} (in {cwd}) exited {proc.returncode}:\n{out[-2000:]}\n{err[-3000:]}"
    assert proc.returncode in (expect if isinstance(expect, tuple) else (expect,)), shown
    assert "Traceback" not in err, shown
    return out


def hub() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


def assert_run(tmp_path: Path, rel: str, files=("indexes.json", "config.json")) -> dict:
    """The run's files are at tmp_path/rel, and the roles were given that directory."""
    d = tmp_path / rel
    for name in files:
        assert (d / name).is_file(), f"{rel}/{name} missing; there: {sorted(p.name for p in d.glob('*'))}"
    cfg = json.loads((d / "config.json").read_text())
    assert Path(cfg["out"]) == d.resolve()
    return cfg


def wait_for_line(path: Path, text: str, proc: subprocess.Popen, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if text in path.read_text(errors="replace"):
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.1)
    return False


def test_a_run_watched_live_by_hil_view(tmp_path):
    """`hil run --controller dcarc --contour circle --set 3 --out results/run`, with `hil view
    --rerun` in a second terminal (here saving what it shows to a relative .rrd)."""
    ep = hub()
    log = tmp_path / "view.log"
    with open(log, "w") as out:
        view = subprocess.Popen([*HIL, "view", "--rerun", "--connect", ep, "--port", "0", "--grpc-port", "0",
                                 "--wait", "60", "--exit-after", str(TIMEOUT_S), "--save", "view.rrd"],
                                cwd=tmp_path, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT)
    try:
        assert wait_for_line(log, "waiting for a hub", view, 60), log.read_text()
        hil(tmp_path, "run", "--controller", "dcarc", "--contour", "circle", "--set", "3", "--duration", "2",
            "--telemetry", ep, "--out", "results/run")
        assert wait_for_line(log, "ended", view, 30), log.read_text()
    finally:
        if view.poll() is None:
            view.send_signal(signal.SIGTERM)  # the view's own way to stop
            try:
                view.wait(INTERRUPT_GRACE_S)
            except subprocess.TimeoutExpired:
                view.kill()
                view.wait()
    assert view.returncode == 0, log.read_text()
    cfg = assert_run(tmp_path, "results/run", ("indexes.json", "config.json", "recording.mcap", "report.md"))
    assert cfg["set"] == 3
    assert (tmp_path / "view.rrd").stat().st_size > 0


def test_a_realtime_run(tmp_path):
    """No SCHED_FIFO: the paths are this test's subject, and the machine may be measuring timing.
    At SCHED_OTHER, a plant the scheduler or the host keeps off its CPU for 26 periods (5.2 ms)
    ends the run in the controller's communication-loss stop (exit 5), a run's honest outcome on a
    loaded machine: the test takes that stop, and only it, by the code the run recorded."""
    hil(tmp_path, "run", "--mode", "realtime", "--duration", "0.2", "--rt-priority", "0", "--telemetry", hub(),
        "--out", "results/rt", expect=(0, EXIT_FAULT_STOP))
    assert assert_run(tmp_path, "results/rt")["mode"] == "realtime"
    stop = json.loads((tmp_path / "results" / "rt" / "indexes.json").read_text())["stop"]
    assert stop is None or stop["code"] == "COMMUNICATION_LOSS", stop


def test_a_drive_fault(tmp_path):
    out = hil(tmp_path, "run", "--fault", "drive_fault:at=0.1", "--duration", "0.2", "--telemetry", hub(),
              "--out", "results/fault", expect=EXIT_FAULT_STOP)
    assert "drive_fault" in out
    idx = json.loads((tmp_path / "results" / "fault" / "indexes.json").read_text())
    assert idx["outcome"] == "fault"
    assert_run(tmp_path, "results/fault")


def test_the_fault_matrix(tmp_path):
    hil(tmp_path, "faults", "matrix", "--controllers", "pid", "--kinds", "drive_fault", "--duration", "0.4",
        "--out", "results/faults")
    assert (tmp_path / "results" / "faults" / "matrix.md").is_file()
    assert_run(tmp_path, "results/faults/pid/fault-free")


def test_a_campaign(tmp_path):
    (tmp_path / "campaigns").mkdir()
    (tmp_path / "campaigns" / "robustness.toml").write_text(SMALL_CAMPAIGN)
    hil(tmp_path, "campaign", "campaigns/robustness.toml", "--workers", "1", "--out", "results/robust")
    for name in ("summary.md", "table.csv", "table.parquet"):
        assert (tmp_path / "results" / "robust" / name).is_file(), name


def test_a_dry_run(tmp_path):
    out = hil(tmp_path, "run", "--dry-run", "--drives", "drive-1ms", "--profile", "classical", "--period", "0.001",
              "--out", "results/dry")
    assert "the drives match the description" in out
    assert_run(tmp_path, "results/dry", ("config.json",))


def test_gains_for_1ms_then_a_run_with_them(tmp_path):
    hil(tmp_path, "tune", "--controller", "dcarc", "--period", "0.001", "--out", "results/dcarc-1ms.toml")
    assert (tmp_path / "results" / "dcarc-1ms.toml").is_file()
    hil(tmp_path, "run", "--drives", "drive-1ms", "--profile", "classical", "--period", "0.001", "--gains",
        "results/dcarc-1ms.toml", "--duration", "0.2", "--telemetry", hub(), "--out", "results/1ms")
    cfg = assert_run(tmp_path, "results/1ms")
    assert cfg["gains"] == str((tmp_path / "results" / "dcarc-1ms.toml").resolve())


def test_a_drive_description_and_an_fmu_by_relative_paths(tmp_path):
    """Beyond the tour: the other files a run reads, given relative to the user's directory."""
    (tmp_path / "drives").mkdir()
    (tmp_path / "drives" / "mine.toml").write_text('version = 1\npreset = "drive-1ms"\n')
    (tmp_path / "fmus").mkdir()
    shutil.copy(ensure_fmu(2), tmp_path / "fmus" / "gantry.fmu")
    out = hil(tmp_path, "run", "--dry-run", "--drives", "drives/mine.toml", "--fmu", "fmus/gantry.fmu",
              "--profile", "classical", "--period", "0.001", "--out", "results/dry-files")
    assert "the drives match the description" in out
    cfg = assert_run(tmp_path, "results/dry-files", ("config.json",))
    assert cfg["drives"] == str((tmp_path / "drives" / "mine.toml").resolve())
    assert cfg["fmu"] == str((tmp_path / "fmus" / "gantry.fmu").resolve())

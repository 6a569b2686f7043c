"""The whole bench over SocketCAN vcan0, with can-utils (tools we did not write) on the same bus.

Run with `scripts/vcan-test` (natively where the kernel has vcan, else in a virtme-ng VM).
"""
import json
import shutil
import subprocess
import threading
import time

import numpy as np
import pytest

from hil.cli import main
from hil.config import RunConfig
from hil.decode import decode_capture
from hil.record import load_cycles
from hil.reference import run_reference

pytestmark = pytest.mark.vcan

CYCLES = 2200  # at least 2,000 cycles of lockstep
DURATION = CYCLES * 0.0002


def _need(tool):
    path = shutil.which(tool)
    if path is None:
        pytest.fail(f"{tool} (can-utils) is missing: scripts/install-vcan-deps installs it")
    return path


class Candump:
    def __init__(self, cwd):
        self.proc = subprocess.Popen([_need("candump"), "-l", "vcan0"], cwd=cwd,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        self.cwd = cwd
        time.sleep(0.3)

    def stop(self):
        self.proc.terminate()
        self.proc.wait(10)
        logs = sorted(self.cwd.glob("candump-*.log"))
        assert logs, "candump wrote no log"
        return logs[-1]


def run_over_vcan(out, extra=(), during=None, duration=DURATION):
    args = ["run", "--bus", "socketcan:vcan0", "--profile", "fd", "--controller", "dcarc", "--contour",
            "circle", "--set", "3", "--duration", str(duration), "--out", str(out), *extra]
    t = None
    if during:
        t = threading.Thread(target=during, daemon=True)
        t.start()
    rc = main(args)
    if t:
        t.join(30)
    return rc


@pytest.fixture(scope="module")
def reference():
    return run_reference(RunConfig(controller="dcarc", contour="circle", set=3, duration=DURATION))


def test_full_sequence_over_vcan_equals_the_reference(tmp_path, reference):
    dump = Candump(tmp_path)
    try:
        rc = run_over_vcan(tmp_path / "run")
    finally:
        log = dump.stop()
    assert rc == 0
    got = load_cycles(tmp_path / "run" / "cycles.npz")
    assert got.size == CYCLES
    for field in ("enc_x", "enc_y", "cmd_x", "cmd_y", "x", "y"):
        np.testing.assert_array_equal(got[field], reference[field], err_msg=field)
    # candump's capture, decoded by python-can's log reader and our codec, is what the loop carried
    rows, other = decode_capture(log, "fd")
    assert rows.size == CYCLES + 1  # the shutdown adds one SYNC
    for field in ("enc_x", "enc_y", "cmd_x", "cmd_y"):
        np.testing.assert_array_equal(rows[field][:CYCLES], got[field], err_msg=field)
    assert other["nmt"] >= 2 and other["sdo"] > 40  # boot (reset, start) and shutdown (stop), SDO setup


def test_the_plant_survives_injected_frames(tmp_path, reference):
    cansend = _need("cansend")
    injected = []

    def inject():
        import can

        # inject once the cycles run: after the 100th SYNC, whatever the emulation speed
        bus = can.Bus(interface="socketcan", channel="vcan0", fd=True,
                      can_filters=[{"can_id": 0x080, "can_mask": 0x7FF, "extended": False}])
        try:
            seen, end = 0, time.monotonic() + 120
            while seen < 100 and time.monotonic() < end:
                seen += bus.recv(1.0) is not None
        finally:
            bus.shutdown()
        for frame in ("123#01",              # an unknown COB-ID
                      "201#0F00",             # an RPDO of the wrong length (2 bytes, 8 expected)
                      "601#4000200000000000"):  # SDO upload of 0x2000, which does not exist
            subprocess.run([cansend, "vcan0", frame], check=True, timeout=10)
            injected.append(frame)
            time.sleep(0.05)

    dump = Candump(tmp_path)
    try:
        rc = run_over_vcan(tmp_path / "run", during=inject)
    finally:
        log = dump.stop()
    assert rc == 0 and len(injected) == 3
    got = load_cycles(tmp_path / "run" / "cycles.npz")
    for field in ("enc_x", "enc_y", "cmd_x", "cmd_y"):
        np.testing.assert_array_equal(got[field], reference[field], err_msg=field)  # unaffected
    plant_log = (tmp_path / "run" / "plant.log").read_text()
    assert "unknown COB-ID 0x123" in plant_log
    assert "RPDO1 COB-ID 0x201: expected 8 data bytes, got 2" in plant_log
    assert "SDO abort 0x06020000" in plant_log
    text = log.read_text()
    assert "081#1082" in text  # EMCY 0x8210, PDO not processed due to length error
    assert "581#8000200000000206" in text  # SDO abort: object does not exist


def test_kernel_receive_timestamps_give_the_plant_side_sync_period(tmp_path):
    out = tmp_path / "run"
    # 10 ms: a cycle's round trip under software emulation is 1-3 ms, so the loop keeps its period
    assert run_over_vcan(out, extra=["--mode", "realtime", "--period", "0.01"], duration=2.0) == 0
    plant = np.load(out / "plant.npy")
    periods = plant["sync_period_s"][1:]
    assert periods.size > 100
    assert np.all(periods > 0)  # SO_TIMESTAMPNS receive times are monotonic here
    # The median period is the nominal one within 10 % (the emulated guest wakes late now and
    # then, but not in most cycles); every period is below 1 s (no stale or future timestamps).
    assert abs(np.median(periods) - 0.01) < 0.001, np.median(periods)
    assert periods.max() < 1.0
    idx = json.loads((out / "indexes.json").read_text())
    assert idx["cycles"] > 0

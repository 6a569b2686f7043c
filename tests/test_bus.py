"""The CANopen path: controller and plant over a bus, against the reference, frame by frame."""
import struct
import time

import can
import numpy as np
import pytest

from busrig import Rig
from controller_rt.master import BootError
from hil import canopen_schedule as cs
from hil.config import RunConfig
from hil.reference import run_reference
from plant_fmu.cia402 import State
from plant_fmu.drive import DriveNode, OPERATIONAL
from plant_fmu.sdo_server import (ABORT_LENGTH, ABORT_NO_OBJECT, ABORT_NO_SUBINDEX, ABORT_READ_ONLY,
                                  ABORT_VALUE_RANGE)

from pathlib import Path

DATA = Path(__file__).parent / "data"
MASTER_IDS = lambda cid: cid == 0 or cid == 0x80 or 0x200 <= cid < 0x280 or 0x600 <= cid < 0x680


def split_directions(lines):
    master, drives = [], []
    for line in lines:
        cid = int(line.split()[0], 16)
        (master if MASTER_IDS(cid) else drives).append(line)
    return master, drives


@pytest.mark.parametrize("profile", ["fd", "classical"])
def test_boot_and_shutdown_match_the_recorded_sequence(profile):
    with Rig(RunConfig(profile=profile, duration=0.001), listen=True) as rig:
        rig.run_controller()
        time.sleep(0.1)
        frames = rig.frames()
    lines = [f"{m.arbitration_id:03X} {bytes(m.data).hex()}" for m in frames
             if not (0x700 < m.arbitration_id < 0x780 and bytes(m.data) != b"\x00")]  # periodic heartbeats
    first_sync = next(i for i, l in enumerate(lines) if l.startswith("080 "))
    shutdown = next(i for i, l in enumerate(lines) if l[4:8] == "0600" and l.startswith("20"))
    got = lines[:first_sync] + lines[shutdown:]
    want = [l.rstrip("\n") for l in (DATA / f"boot_shutdown_{profile}.txt").read_text().splitlines()
            if not l.startswith("#")]
    # Each side sends in a fixed order; how the two sides interleave on the bus is up to the scheduler.
    assert split_directions(got) == split_directions(want)
    assert rig.role.cyclic.k == 5


@pytest.mark.parametrize("profile,controller,contour,number", [
    ("fd", "dcarc", "circle", 3), ("classical", "arc", "ellipse", 2), ("fd", "pid", "ellipse", 1)])
def test_lockstep_over_the_bus_equals_the_reference_bit_for_bit(profile, controller, contour, number):
    cfg = RunConfig(controller=controller, contour=contour, set=number, duration=0.44, profile=profile)
    with Rig(cfg) as rig:
        rig.run_controller()
        got = rig.cycles()
    ref = run_reference(RunConfig(controller=controller, contour=contour, set=number, duration=0.44))
    assert got.size == ref.size == 2200
    for field in ("enc_x", "enc_y", "cmd_x", "cmd_y", "x", "y", "eps_c", "theta_hat"):
        np.testing.assert_array_equal(got[field], ref[field], err_msg=field)
    assert rig.plant.counts["late_rpdo"] == 0


def test_a_broken_bus_path_fails_the_equivalence():
    """Dropping one RPDO (the plant keeps the previous torque) must show in the comparison."""
    cfg = RunConfig(controller="dcarc", duration=0.1, profile="fd")
    with Rig(cfg) as rig:
        real = rig.plant.on_rpdo
        calls = {"n": 0}

        def lossy(cob_id, data):
            calls["n"] += 1
            if calls["n"] != 100:
                real(cob_id, data)
        rig.plant.on_rpdo = lossy
        rig.run_controller()
        got = rig.cycles()
    ref = run_reference(RunConfig(controller="dcarc", duration=0.1))
    assert not np.array_equal(got["enc_x"], ref["enc_x"]) or not np.array_equal(got["enc_y"], ref["enc_y"])
    assert rig.plant.counts["late_rpdo"] == 1


def test_unknown_node_is_a_clear_error():
    cfg = RunConfig(profile="fd", duration=0.01, boot_timeout=1.0)
    with Rig(cfg) as rig:
        rig.cfg.node_ids = [5]
        with pytest.raises(BootError, match=r"node 5: no boot-up message within 1 s.*node ID 5"):
            rig.run_controller()


def test_sdo_abort_at_boot_is_a_clear_error(monkeypatch):
    from plant_fmu import cia402

    def refuse(self, mode):
        raise ValueError("mode of operation 10 not supported")
    monkeypatch.setattr(cia402.Cia402Drive, "set_mode_of_operation", refuse)
    with Rig(RunConfig(profile="classical", duration=0.01)) as rig:
        with pytest.raises(BootError, match=r"node 1: SDO write of modes of operation.*0x6060.*refused"):
            rig.run_controller()


def sdo(node, cmd, index, sub, data=b""):
    return node.sdo.handle(struct.pack("<BHB", cmd, index, sub) + data.ljust(4, b"\0"))


def abort_code(reply):
    assert reply[0] == 0x80, reply.hex()
    return struct.unpack_from("<I", reply, 4)[0]


def test_sdo_server_answers_and_aborts_as_the_standard_says():
    node = DriveNode(1, (0, 1))
    assert sdo(node, 0x40, 0x1000, 0)[4:8] == struct.pack("<I", 0x00020192)
    assert abort_code(sdo(node, 0x40, 0x2000, 0)) == ABORT_NO_OBJECT
    assert abort_code(sdo(node, 0x40, 0x1018, 9)) == ABORT_NO_SUBINDEX
    assert abort_code(sdo(node, 0x2B, 0x6041, 0, b"\x01\x00")) == ABORT_READ_ONLY
    assert abort_code(sdo(node, 0x2F, 0x6060, 0, b"\x08")) == ABORT_VALUE_RANGE  # only CST (10)
    assert abort_code(sdo(node, 0x2F, 0x1017, 0, b"\x64")) == ABORT_LENGTH  # U16 written as 1 byte
    assert sdo(node, 0x2F, 0x6860, 0, b"\x0a")[0] == 0x60  # the second axis at +0x800
    assert node.cia402[1].mode_of_operation_display == 10
    assert node.cia402[0].mode_of_operation_display == 0


def test_torque_is_refused_before_operation_enabled():
    cfg = RunConfig(profile="fd", duration=0.01).validate()
    with Rig(cfg) as rig:
        plant = rig.plant
        node = plant.nodes[0]
        node.nmt_state = OPERATIONAL
        for d in node.cia402:
            d.set_mode_of_operation(10)
        plant.stop_requested = True
        rig.thread.join(2)
        data = cs.FdProfile(1).encode_rpdo(0x0F, 10000, 10000)[0][1]  # enable op from SWITCH ON DISABLED: refused
        plant.on_rpdo(0x201, data)
        assert node.cia402[0].state is State.SWITCH_ON_DISABLED
        plant.on_sync(0.0)
        plant.on_sync(0.0002)
        assert plant.record()["torque_x"].tolist() == [0, 0]
        plant.on_rpdo(0x201, cs.FdProfile(1).encode_rpdo(0x06, 10000, 10000)[0][1])
        plant.on_rpdo(0x201, cs.FdProfile(1).encode_rpdo(0x07, 10000, 10000)[0][1])
        plant.on_rpdo(0x201, data)
        assert node.cia402[0].state is State.OPERATION_ENABLED
        plant.on_sync(0.0004)
        assert plant.record()["torque_x"][-1] == 10000


def test_wrong_length_and_unknown_frames_are_survived():
    cfg = RunConfig(profile="fd", duration=0.05)
    with Rig(cfg, listen=True) as rig:
        bad = can.Bus(interface="virtual", channel=rig.cfg.bus["channel"], protocol=can.CanProtocol.CAN_FD)
        try:
            bad.send(can.Message(arbitration_id=0x201, data=b"\x0f\x00\x01", is_extended_id=False))
            bad.send(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))
            time.sleep(0.2)
            rig.run_controller()
        finally:
            bad.shutdown()
        frames = rig.frames()
    assert rig.plant.counts["bad_length"] == 1
    assert rig.plant.counts["unknown_cob_id"] == 1
    emcy = [m for m in frames if m.arbitration_id == 0x81]
    assert emcy and struct.unpack_from("<H", bytes(emcy[0].data))[0] == 0x8210
    assert rig.role.cyclic.k == 250


@pytest.mark.parametrize("profile", ["fd", "classical"])
def test_a_capture_decodes_into_the_recorded_counts_and_commands(tmp_path, profile, capsys):
    """The same decoder reads can-utils' `candump -l` files in the vcan tests."""
    from hil.cli import main
    from hil.decode import decode_capture

    with Rig(RunConfig(profile=profile, duration=0.1), listen=True) as rig:
        rig.run_controller()
        time.sleep(0.1)
        frames = rig.frames()
    log = tmp_path / "capture.log"
    writer = can.CanutilsLogWriter(str(log), channel="vcan0")
    for m in frames:
        writer.on_message_received(m)
    writer.stop()
    rows, other = decode_capture(log, profile)
    rec = rig.role.cyclic.record()
    assert rows.size == rec.size + 1  # plus the SYNC of the shutdown
    for field in ("enc_x", "enc_y", "cmd_x", "cmd_y"):
        np.testing.assert_array_equal(rows[field][:-1], rec[field], err_msg=field)
    assert other["sdo"] > 0 and other["nmt"] > 0
    assert main(["decode", str(log), "--profile", profile, "--csv", str(tmp_path / "c.csv")]) == 0
    assert f"{rows.size} cycles" in capsys.readouterr().out
    assert (tmp_path / "c.csv").read_text().count("\n") == rows.size + 1


def test_a_missed_sync_is_known_from_the_counter_and_the_records_still_join():
    from hil.record import CONTROLLER_DTYPE, merge_roles

    cfg = RunConfig(profile="fd", duration=0.01).validate()
    with Rig(cfg) as rig:
        plant = rig.plant
        plant.stop_requested = True
        rig.thread.join(2)
        node = plant.nodes[0]
        node.nmt_state = OPERATIONAL
        node.values[(0x1019, 0)] = cs.SYNC_COUNTER_OVERFLOW
        for counter in (1, 2, 4, 5):  # the SYNC carrying 3 never arrived
            plant.on_sync(counter * 2e-4, counter)
        rec = plant.record()
    assert rec["k"].tolist() == [0, 1, 3, 4]
    assert plant.counts["syncs_missed"] == 1
    ctrl = np.zeros(5, CONTROLLER_DTYPE)
    ctrl["k"] = np.arange(5)
    ctrl["enc_x"] = np.arange(5) * 10
    merged = merge_roles(ctrl, rec)
    assert merged["k"].tolist() == [0, 1, 3, 4] and merged["enc_x"].tolist() == [0, 10, 30, 40]
    assert cs.syncs_missed(239, 1) == 1 and cs.sync_counter(240) == 1  # the counter wraps at 240

"""The CANopen path: controller and plant over a bus, against the reference, frame by frame."""
import struct
import sys
import time
from pathlib import Path

import can
import numpy as np
import pytest
from busrig import NO_ENVELOPE, Rig

from controller_rt.master import BootError
from hil.can import schedule as cs
from hil.can.cia import (
    ABORT_LENGTH,
    ABORT_NO_OBJECT,
    ABORT_NO_SUBINDEX,
    ABORT_READ_ONLY,
    ABORT_VALUE_RANGE,
    OPERATIONAL,
)
from hil.config import RunConfig
from hil.experiments.reference import run_reference
from plant_fmu.cia402 import State
from plant_fmu.drive import DriveNode

DATA = Path(__file__).parent / "data"
MASTER_IDS = lambda cid: cid in (0, 0x80, 0x77F) or 0x200 <= cid < 0x280 or 0x600 <= cid < 0x680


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
        time.sleep(0.35)  # more than the master's 100 ms heartbeat period, after the NMT stop
        frames = rig.frames()
    lines, master_hb = [], 0
    for m in frames:
        cid, data = m.arbitration_id, bytes(m.data)
        if cid == 0x77F:  # the master's heartbeat: its first frame is part of the sequence
            master_hb += 1
            if master_hb > 1:
                continue
        elif 0x700 < cid < 0x780 and data != b"\x00":  # the drives' periodic heartbeats
            continue
        lines.append(f"{cid:03X} {data.hex()}")
    first_sync = next(i for i, l in enumerate(lines) if l.startswith("080 "))
    shutdown = next(i for i, l in enumerate(lines) if l[4:8] == "0600" and l.startswith("20"))
    shutdown -= lines[shutdown - 1].startswith("080 ")  # the end phase: a SYNC, then the Shutdown
    got = lines[:first_sync] + lines[shutdown:]
    want = [l.rstrip("\n") for l in (DATA / f"boot_shutdown_{profile}.txt").read_text().splitlines()
            if not l.startswith("#")]
    # Each side sends in a fixed order; how the two sides interleave on the bus is up to the scheduler.
    assert split_directions(got) == split_directions(want)
    assert rig.role.cyclic.k == 5
    # the master's heartbeat stops with the shutdown: none after the last NMT stop
    last_stop = max(i for i, m in enumerate(frames) if m.arbitration_id == 0 and bytes(m.data)[:1] == b"\x02")
    assert not [m for m in frames[last_stop + 1:] if m.arbitration_id == 0x77F]


SET3_RUN_S = 5.0  # past set 3's disturbance (on at 1.86 s, off at 4.86 s)


@pytest.mark.parametrize("controller", ["pid", "arc", "dcarc"])
@pytest.mark.parametrize("contour", ["circle", "ellipse"])
@pytest.mark.parametrize("number", [1, 2, 3])
def test_lockstep_over_the_bus_equals_the_reference_bit_for_bit(controller, contour, number):
    """Every controller x contour x set over the bus, cycle by cycle equal to `hil reference`.
    Set 3 runs long enough for its disturbance to switch on and off inside the run."""
    profile = "classical" if controller == "arc" else "fd"
    duration = SET3_RUN_S if number == 3 else 0.44
    cfg = RunConfig(controller=controller, contour=contour, set=number, duration=duration, profile=profile)
    with Rig(cfg) as rig:
        rig.run_controller()
        got = rig.cycles()
    ref = run_reference(RunConfig(controller=controller, contour=contour, set=number, duration=duration))
    assert got.size == ref.size == cfg.cycles
    for field in ("enc_x", "enc_y", "cmd_x", "cmd_y", "x", "y", "eps_c", "theta_hat", "d_y"):
        np.testing.assert_array_equal(got[field], ref[field], err_msg=field)
    assert rig.plant.counts["late_rpdo"] == 0
    if number == 3:  # the disturbance was on from 1.86 s to 4.86 s, off before and after
        on = got["d_y"] != 0
        assert on.any() and on[0] == on[-1] == False
        assert got["t"][on][0] == pytest.approx(1.86) and got["t"][on][-1] == pytest.approx(4.86 - 2e-4)


def test_a_broken_bus_path_fails_the_equivalence():
    """Losing one RPDO on the way to the plant (which then keeps the previous torque) must show."""
    seen = {"rpdo": 0}

    def lose_the_100th_rpdo(msg):
        if msg.arbitration_id == 0x201:
            seen["rpdo"] += 1
            if seen["rpdo"] == 100:
                return ()
        return (msg,)

    cfg = RunConfig(controller="dcarc", duration=0.1, profile="fd")
    with Rig(cfg, plant_faults=(None, lose_the_100th_rpdo)) as rig:
        rig.run_controller()
        got = rig.cycles()
    ref = run_reference(RunConfig(controller="dcarc", duration=0.1))
    assert not np.array_equal(got["enc_x"], ref["enc_x"]) or not np.array_equal(got["enc_y"], ref["enc_y"])
    assert rig.plant.counts["late_rpdo"] == 1


def test_heartbeat_loss_faults_the_drive_and_the_controller_stops():
    """The master's heartbeat stops reaching the drive: after its consumer time (0x1016, here
    200 ms) the drive faults with EMCY 0x8130 and FAULT in its statusword, stops applying torque,
    and the controller, which sees FAULT in the next TPDO, ends the run."""
    from controller_rt.cyclic import CyclicError

    state = {"syncs": 0}

    def lose_heartbeats_after_500_syncs(msg):
        if msg.arbitration_id == 0x080:
            state["syncs"] += 1
        if msg.arbitration_id == 0x77F and state["syncs"] > 500:
            return ()
        return (msg,)

    cfg = RunConfig(profile="fd", duration=20.0, consumer_timeout_ms=200)
    with Rig(cfg, listen=True, plant_faults=(None, lose_heartbeats_after_500_syncs)) as rig:
        with pytest.raises(CyclicError, match=r"FAULT"):
            rig.run_controller()
        time.sleep(0.1)
        frames = rig.frames()
        rows = rig.plant.record()
        node = rig.plant.nodes[0]
    emcy = [m for m in frames if m.arbitration_id == 0x81]
    assert emcy and struct.unpack_from("<H", bytes(emcy[0].data))[0] == 0x8130
    assert all(d.state is State.FAULT for d in node.cia402)
    # the fault came 200 ms (plus at most one heartbeat check, 100 ms) after the last heartbeat,
    # and the controller stopped within two cycles of the first TPDO that carried it
    sync_ids = [i for i, m in enumerate(frames) if m.arbitration_id == 0x080]
    i_emcy = frames.index(emcy[0])
    after = [i for i in sync_ids if i > i_emcy]
    assert len(after) <= 3, f"{len(after)} SYNCs after the fault"
    assert rig.role.cyclic.k < cfg.cycles
    assert rows["torque_x"][-1] == 0 and rows["torque_y"][-1] == 0


def test_the_realtime_loop_sends_the_master_heartbeat_itself(monkeypatch):
    """Realtime: the master's heartbeat goes out from the cyclic loop every heartbeat_ms, so a
    periodic-send thread starved of CPU (as the plant's SCHED_FIFO loop starved it for 1 s on this
    VM) cannot fault the drives (the loop stops that thread while it runs: one Python thread fewer
    to take the loop's GIL). Here the thread is stopped from the drives' enabling on; the
    drive's consumer (300 ms: the loop starts ~0.1 s after that) sees a heartbeat every 20 ms
    from the first SYNC on, and the run completes."""
    cfg = RunConfig(profile="fd", mode="realtime", duration=1.0, heartbeat_ms=20, consumer_timeout_ms=300,
                    envelope=NO_ENVELOPE)
    # in this process: no SCHED_FIFO, mlockall or frozen gc for the rest of the session
    monkeypatch.setattr("controller_rt.controller.setup_realtime", lambda **kw: [])
    monkeypatch.setattr(sys, "setswitchinterval", lambda s: None)
    with Rig(cfg, listen=True) as rig:
        role = rig.run_controller(on_enabled=lambda: rig.role.master.stop_heartbeat())
        frames = rig.frames()
        node = rig.plant.nodes[0]
    first_sync = next(m.timestamp for m in frames if m.arbitration_id == 0x080)
    # the loop's SYNCs: those before the end phase's first Shutdown (after it the heartbeat is
    # the periodic thread's again)
    end = next(m.timestamp for m in frames if m.arbitration_id == 0x201 and bytes(m.data)[:2] == b"\x06\x00")
    last_sync = [m.timestamp for m in frames if m.arbitration_id == 0x080 and m.timestamp < end][-1]
    beats = [m.timestamp for m in frames if m.arbitration_id == 0x77F and first_sync <= m.timestamp <= last_sync]
    assert role.outcome == "completed" and len(beats) >= 0.5 * (last_sync - first_sync) / 0.020, len(beats)
    # the heartbeat keeps pace with the loop: no gap between two beats longer than the loop's own
    # longest gap between SYNCs (a stall of this test process stalls both) plus one heartbeat period;
    # a periodic-send thread starved of CPU would leave gaps the SYNCs do not have
    syncs = [m.timestamp for m in frames if m.arbitration_id == 0x080 and first_sync <= m.timestamp <= last_sync]
    assert max(np.diff(beats)) <= max(np.diff(syncs)) + 0.020 + 0.005, (max(np.diff(beats)), max(np.diff(syncs)))
    assert max(np.diff(beats)) < cfg.consumer_timeout_ms * 1e-3  # the drives' consumer never ran out
    assert all(d.state is not State.FAULT for d in node.cia402)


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
    with (Rig(RunConfig(profile="classical", duration=0.01)) as rig,
          pytest.raises(BootError, match=r"node 1: SDO write of modes of operation.*0x6060.*refused")):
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
        plant.on_sync(0.0)
        assert node.cia402[0].state is State.SWITCH_ON_DISABLED
        plant.on_sync(0.0002)
        assert plant.record()["torque_x"].tolist() == [0, 0]
        for i, cw in enumerate((0x06, 0x07)):  # a synchronous RPDO's controlword takes effect at the SYNC
            plant.on_rpdo(0x201, cs.FdProfile(1).encode_rpdo(cw, 10000, 10000)[0][1])
            plant.on_sync(0.0004 + i * 0.0002)
        plant.on_rpdo(0x201, data)
        assert node.cia402[0].state is State.SWITCHED_ON
        plant.on_sync(0.0008)
        assert node.cia402[0].state is State.OPERATION_ENABLED
        assert plant.record()["torque_x"].tolist() == [0, 0, 0, 0, 10000]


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
    from hil.can.decode import decode_capture
    from hil.cli import main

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
    # plus the end phase's SYNCs, by the master's own count: the first applies the last command,
    # with the Shutdown right after it; the next applies the Shutdown, which its TPDOs confirm
    # (one more where a loaded host's TPDO came after the end phase's wait of 2 ms)
    end = rig.role.master.end_syncs
    assert end >= 2 and rows.size == rec.size + end
    for field in ("enc_x", "enc_y", "cmd_x", "cmd_y"):
        np.testing.assert_array_equal(rows[field][:rec.size], rec[field], err_msg=field)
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

"""The simulated drive as a real one behaves (issue 13): its description's objects, its shortest
cycle, and its communication monitors with the reaction of 0x6007. Times in µs on the drive's
clock; the drive alone, no bus. Objects are written as an SDO download writes them (`node.sdo.write`),
so a refusal comes as the SdoAbort the server turns into its abort frame."""
from __future__ import annotations

import struct

import pytest

from hil.can import cia
from hil.drives import PRESETS
from plant_fmu.cia402 import State
from plant_fmu.drive import DriveNode
from plant_fmu.sdo_server import SdoAbort

SHUTDOWN, SWITCH_ON, ENABLE_OP = 0x06, 0x07, 0x0F


def _u32(v: int) -> bytes:
    return struct.pack("<I", v)


def _u16(v: int) -> bytes:
    return struct.pack("<H", v)


def enabled(objects: dict | None = None, preset: str = "drive-1ms") -> DriveNode:
    """A one-axis node of `preset`, OPERATIONAL and Operation Enabled in CST, with `objects`
    ((index, sub) -> bytes) written first, as the master's boot would."""
    node = DriveNode(1, (0,), (PRESETS[preset].x,))
    node.sdo.write(cia.MODES_OF_OPERATION, 0, bytes([cia.MODE_CST]))
    for (index, sub), data in (objects or {}).items():
        node.sdo.write(index, sub, data)
    node.on_nmt(cia.NMT_START)
    assert node.nmt_state == cia.OPERATIONAL
    for cw in (SHUTDOWN, SWITCH_ON, ENABLE_OP):  # one RPDO a cycle, each taking effect at its SYNC
        node.on_rpdo((cw,), (0,))
        node.at_sync()
    assert node.cia402[0].state is State.OPERATION_ENABLED
    return node


def test_the_od_holds_the_simulated_drives_description():
    node = DriveNode(1, (0,), (PRESETS["drive-1ms"].x,))
    assert node.values[(0x6076, 0)] == 250_000 and node.values[(0x6072, 0)] == 3000
    assert node.values[(0x6502, 0)] == 1 << 9  # CST supported
    assert DriveNode(1, (0,)).values[(0x6076, 0)] == 30_519  # the bench's own scale


def test_a_cycle_below_or_off_the_drives_grid_is_refused():
    node = DriveNode(1, (0,), (PRESETS["drive-1ms"].x,))
    with pytest.raises(SdoAbort) as exc:
        node.sdo.write(cia.COMMUNICATION_CYCLE_PERIOD, 0, _u32(500))
    assert exc.value.code == cia.ABORT_VALUE_TOO_LOW and "shortest cycle is 1000 µs" in str(exc.value)
    with pytest.raises(SdoAbort) as exc:
        node.sdo.write(cia.COMMUNICATION_CYCLE_PERIOD, 0, _u32(1500))
    assert exc.value.code == cia.ABORT_VALUE_RANGE
    node.sdo.write(cia.COMMUNICATION_CYCLE_PERIOD, 0, _u32(2000))
    assert node.cycle_period_us == 2000
    DriveNode(1, (0,)).sdo.write(cia.COMMUNICATION_CYCLE_PERIOD, 0, _u32(200))  # the bench's: any period


def test_the_torque_demand_is_limited_by_0x6072_and_offset_by_0x60b2():
    node = enabled({(0x60B2, 0): struct.pack("<h", 10)})
    node.on_rpdo((ENABLE_OP,), (5000,))
    assert node.applied_torque(0) == 3000
    node.on_rpdo((ENABLE_OP,), (-20,))
    assert node.applied_torque(0) == -10


def test_the_rpdo_deadline_fires_once_per_episode():
    node = enabled({(cia.RPDO1_COMMUNICATION, cia.RPDO_EVENT_TIMER): _u16(3)})
    assert node.rpdo_window(1_000) is None  # processed: the deadline starts
    assert node.next_check_us() == 4_000
    assert node.expired(3_900) == []
    (err,) = node.expired(4_100)
    assert err.code == cia.EMCY_RPDO_TIMEOUT == 0x8250 and err.what == "rpdo_deadline" and err.info_us == 3_100
    assert node.expired(9_000) == []  # once, until an RPDO comes again
    assert node.rpdo_window(9_500) is None and len(node.expired(13_000)) == 1


def test_the_sync_timeout_runs_on_a_drive_with_a_cycle():
    node = enabled({(cia.COMMUNICATION_CYCLE_PERIOD, 0): _u32(1000)})
    node.saw_sync(0)
    assert node.expired(1_400) == []  # 1.5 x 0x1006
    (err,) = node.expired(1_600)
    assert err.what == "sync_timeout" and err.code == cia.EMCY_COMMUNICATION
    bench = DriveNode(1, (0,))  # the bench's own drive watches no SYNC
    assert bench.sync_timeout_factor == 0.0


def test_an_rpdo_outside_the_synchronous_window_is_not_processed():
    node = enabled({(cia.SYNCHRONOUS_WINDOW_LENGTH, 0): _u32(500)})
    node.saw_sync(10_000)
    assert node.rpdo_window(10_400) is None
    node.saw_sync(11_000)
    late = node.rpdo_window(11_600)
    assert late is not None and late.code == cia.EMCY_SYNC_WINDOW and "0x1007 = 500 µs" in late.reason
    again = node.rpdo_window(11_700)
    assert again is not None and again.reason == ""  # the same episode: not reported again
    node.saw_sync(12_000)
    assert node.rpdo_window(12_100) is None


@pytest.mark.parametrize("option, state", [(cia.AOC_FAULT, State.FAULT),
                                           (cia.AOC_DISABLE_VOLTAGE, State.SWITCH_ON_DISABLED),
                                           (cia.AOC_QUICK_STOP, State.QUICK_STOP_ACTIVE),
                                           (cia.AOC_NO_ACTION, State.OPERATION_ENABLED)])
def test_a_communication_error_gets_the_reaction_of_0x6007(option, state):
    node = enabled({(cia.ABORT_CONNECTION_OPTION, 0): _u16(option)})
    node.react(cia.EMCY_RPDO_TIMEOUT)
    assert node.cia402[0].state is state
    assert node.values[(cia.ERROR_REGISTER, 0)] & cia.ERROR_REGISTER_COMMUNICATION
    with pytest.raises(SdoAbort) as exc:
        node.sdo.write(cia.ABORT_CONNECTION_OPTION, 0, _u16(7))
    assert exc.value.code == cia.ABORT_VALUE_RANGE


def test_nmt_reset_communication_restores_the_communication_objects_only():
    node = enabled({(cia.RPDO1_COMMUNICATION, cia.RPDO_EVENT_TIMER): _u16(3),
                      (0x60B2, 0): struct.pack("<h", 10)})
    node.on_nmt(cia.NMT_RESET_COMMUNICATION)
    assert node.nmt_state == cia.PRE_OPERATIONAL and node.deadline_us == 0
    assert node.values[(0x60B2, 0)] == 10
    node.on_nmt(cia.NMT_RESET_NODE)
    assert node.values[(0x60B2, 0)] == 0


def test_drives_on_one_bus_answer_sync_independently():
    """Classical profile, two nodes: node 1 started, node 2 still pre-operational. Node 1 answers
    every SYNC with its TPDO; node 2 stays silent (it used to silence node 1 too)."""
    import time

    import can
    from busrig import Rig

    from hil.config import RunConfig

    with Rig(RunConfig(profile="classical", duration=1.0), listen=True) as rig:
        master = can.Bus(interface="virtual", channel=rig.cfg.bus["channel"])
        try:
            send = lambda cid, data: master.send(can.Message(arbitration_id=cid, data=bytes(data), is_extended_id=False))
            send(0x601, [0x2F, 0x60, 0x60, 0x00, cia.MODE_CST, 0, 0, 0])  # 0x6060 = CST on node 1
            time.sleep(0.1)
            send(cia.NMT, [cia.NMT_START, 1])
            time.sleep(0.1)
            for _ in range(5):
                send(cia.SYNC, [])
                time.sleep(0.02)
            time.sleep(0.1)
            ids = [m.arbitration_id for m in rig.frames()]
        finally:
            master.shutdown()
    assert ids.count(cia.tpdo1_id(1)) == 5, [hex(i) for i in ids]
    assert cia.tpdo1_id(2) not in ids


# -- the strict drive: what the standard lets a real drive do (AxisDrive.transitions, absent_objects)

QUICK_STOP = 0x02


def _node(**axis) -> DriveNode:
    from dataclasses import replace
    return DriveNode(1, (0,), (replace(PRESETS["drive-1ms"].x, **axis),))


@pytest.mark.parametrize("transitions, state", [("at_sync", State.READY_TO_SWITCH_ON),
                                                ("on_arrival", State.QUICK_STOP_ACTIVE)])
def test_a_controlword_takes_effect_at_the_sync_the_last_rpdo_winning(transitions, state):
    """Quick stop, then Shutdown, in two RPDOs before one SYNC: a drive that takes synchronous RPDOs
    at the SYNC (the default) takes the last one, transition 8 (it coasts); the lenient one, by
    name, takes both as they come (the quick stop, and then no Shutdown from QUICK STOP ACTIVE)."""
    node = _node(transitions=transitions)
    node.sdo.write(cia.MODES_OF_OPERATION, 0, bytes([cia.MODE_CST]))
    node.on_nmt(cia.NMT_START)
    for cw in (SHUTDOWN, SWITCH_ON, ENABLE_OP):
        node.on_rpdo((cw,), (0,))
        node.at_sync()
    assert node.cia402[0].state is State.OPERATION_ENABLED
    node.on_rpdo((QUICK_STOP,), (0,))
    node.on_rpdo((SHUTDOWN,), (0,))
    if transitions == "at_sync":
        assert node.cia402[0].state is State.OPERATION_ENABLED  # nothing until the SYNC
    node.at_sync()
    assert node.cia402[0].state is state


@pytest.mark.parametrize("absent, index, sub, code", [
    ("0x1019", 0x1019, 0, cia.ABORT_NO_OBJECT),
    ("0x60C2", 0x60C2, 1, cia.ABORT_NO_OBJECT),
    ("0x1016", 0x1016, 1, cia.ABORT_NO_OBJECT),
    ("0x1016:01", 0x1016, 1, cia.ABORT_NO_SUBINDEX),
    ("0x1400:05", 0x1400, 5, cia.ABORT_NO_SUBINDEX),
    ("0x6502", 0x6502, 0, cia.ABORT_NO_OBJECT),
])
def test_an_optional_object_the_description_leaves_out_is_absent_with_the_cia301_code(absent, index, sub, code):
    with pytest.raises(SdoAbort) as exc:
        _node(absent_objects=(absent,)).sdo.read(index, sub)
    assert exc.value.code == code
    _node().sdo.read(index, sub)  # the drive of the full description has it


def test_an_array_has_only_the_sub_indices_its_sub_0_counts():
    """0x1016 has one consumer (sub 0 = 1): sub 2 is absent, not made up as canopen's ODArray would."""
    node = _node()
    assert node.sdo.read(0x1016, 0) == b"\x01"
    with pytest.raises(SdoAbort) as exc:
        node.sdo.read(0x1016, 2)
    assert exc.value.code == cia.ABORT_NO_SUBINDEX


def test_0x2100_is_the_sync_counter_echo_only_where_the_description_says_so():
    """drive-1ms names no echo: its 0x2100 is a vendor's temperature, read-only and not mappable
    (0x06040041); the bench's drive maps its echo there."""
    node = _node()
    assert node.sdo.read(0x2100, 0) == b"\x23"  # 35 °C
    with pytest.raises(SdoAbort) as exc:
        node.sdo.write(0x2100, 0, b"\x01")
    assert exc.value.code == cia.ABORT_READ_ONLY
    node.sdo.write(cia.TPDO1_MAPPING, 0, b"\x00")
    with pytest.raises(SdoAbort) as exc:
        node.sdo.write(cia.TPDO1_MAPPING, 3, _u32(0x21000008))
    assert exc.value.code == cia.ABORT_NOT_MAPPABLE
    echo = DriveNode(1, (0,), (PRESETS["bench"].x,))
    echo.sdo.write(cia.TPDO1_MAPPING, 0, b"\x00")
    echo.sdo.write(cia.TPDO1_MAPPING, 3, _u32(0x21000008))

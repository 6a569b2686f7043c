from pathlib import Path

import pytest

from plant_fmu.cia402 import (
    Cia402Drive,
    Command,
    State,
    decode_command,
    state_from_statusword,
)

S = State
EDS = Path(__file__).resolve().parents[1] / "plant_fmu" / "gantry.eds"

SHUTDOWN, SWITCH_ON, ENABLE_OP, DISABLE_OP = 0x06, 0x07, 0x0F, 0x07
DISABLE_VOLTAGE, QUICK_STOP, FAULT_RESET = 0x00, 0x02, 0x80


def drive_in(state, **kw):
    """A CST drive brought to ``state`` through the standard's own transitions."""
    d = Cia402Drive(**kw)
    d.set_mode_of_operation(10)
    path = {
        S.SWITCH_ON_DISABLED: [],
        S.READY_TO_SWITCH_ON: [SHUTDOWN],
        S.SWITCHED_ON: [SHUTDOWN, SWITCH_ON],
        S.OPERATION_ENABLED: [SHUTDOWN, SWITCH_ON, ENABLE_OP],
        S.QUICK_STOP_ACTIVE: [SHUTDOWN, SWITCH_ON, ENABLE_OP, QUICK_STOP],
    }
    if state in path:
        for cw in path[state]:
            d.on_controlword(cw)
    elif state is S.FAULT_REACTION_ACTIVE:
        d.fault(0x2310)
    elif state is S.FAULT:
        d.fault(0x2310)
        d.complete_fault_reaction()
    elif state is S.NOT_READY_TO_SWITCH_ON:
        d = Cia402Drive(initialised=False, **kw)
    assert d.state is state
    return d


# --- statusword coding -------------------------------------------------------------------

STATUS = {
    S.NOT_READY_TO_SWITCH_ON: (0x004F, 0x0000),
    S.SWITCH_ON_DISABLED: (0x004F, 0x0040),
    S.READY_TO_SWITCH_ON: (0x006F, 0x0021),
    S.SWITCHED_ON: (0x006F, 0x0023),
    S.OPERATION_ENABLED: (0x006F, 0x0027),
    S.QUICK_STOP_ACTIVE: (0x006F, 0x0007),
    S.FAULT_REACTION_ACTIVE: (0x004F, 0x000F),
    S.FAULT: (0x004F, 0x0008),
}


@pytest.mark.parametrize("state", list(State))
def test_statusword_pattern(state):
    d = drive_in(state)
    mask, value = STATUS[state]
    sw = d.statusword
    assert sw & mask == value
    assert sw & 0x0200                       # bit 9 remote
    assert bool(sw & 0x0010) == (state is not S.NOT_READY_TO_SWITCH_ON)  # bit 4 voltage
    assert state_from_statusword(sw) is state


def test_typical_statusword_values():
    assert drive_in(S.SWITCH_ON_DISABLED).statusword == 0x0250
    assert drive_in(S.READY_TO_SWITCH_ON).statusword == 0x0231
    assert drive_in(S.SWITCHED_ON).statusword == 0x0233
    assert drive_in(S.OPERATION_ENABLED).statusword == 0x1237  # + bit 12 follows command
    assert drive_in(S.FAULT).statusword == 0x0218


def test_remote_and_voltage_bits_follow_attributes():
    d = drive_in(S.SWITCH_ON_DISABLED, remote=False, voltage_present=False)
    assert d.statusword == 0x0040


# --- command decoding --------------------------------------------------------------------

@pytest.mark.parametrize("cw, cmd", [
    (0x06, Command.SHUTDOWN), (0x0E, Command.SHUTDOWN),
    (0x07, Command.SWITCH_ON), (0x0F, Command.ENABLE_OPERATION),
    (0x00, Command.DISABLE_VOLTAGE), (0x0D, Command.DISABLE_VOLTAGE), (0x04, Command.DISABLE_VOLTAGE),
    (0x02, Command.QUICK_STOP), (0x0B, Command.QUICK_STOP), (0x03, Command.QUICK_STOP),
    (0x80, Command.FAULT_RESET), (0x8F, Command.FAULT_RESET),
])
def test_decode_command(cw, cmd):
    assert decode_command(cw, previous_controlword=0) is cmd


def test_decode_fault_reset_needs_rising_edge():
    assert decode_command(0x80, previous_controlword=0x80) is None
    assert decode_command(0x80, previous_controlword=0x0F) is Command.FAULT_RESET


# --- the transition table ----------------------------------------------------------------

TRANSITIONS = [
    # (from, controlword, transition, to)
    (S.SWITCH_ON_DISABLED, SHUTDOWN, 2, S.READY_TO_SWITCH_ON),
    (S.READY_TO_SWITCH_ON, SWITCH_ON, 3, S.SWITCHED_ON),
    (S.SWITCHED_ON, ENABLE_OP, 4, S.OPERATION_ENABLED),
    (S.OPERATION_ENABLED, DISABLE_OP, 5, S.SWITCHED_ON),
    (S.SWITCHED_ON, SHUTDOWN, 6, S.READY_TO_SWITCH_ON),
    (S.READY_TO_SWITCH_ON, DISABLE_VOLTAGE, 7, S.SWITCH_ON_DISABLED),
    (S.READY_TO_SWITCH_ON, QUICK_STOP, 7, S.SWITCH_ON_DISABLED),
    (S.OPERATION_ENABLED, SHUTDOWN, 8, S.READY_TO_SWITCH_ON),
    (S.OPERATION_ENABLED, DISABLE_VOLTAGE, 9, S.SWITCH_ON_DISABLED),
    (S.SWITCHED_ON, DISABLE_VOLTAGE, 10, S.SWITCH_ON_DISABLED),
    (S.SWITCHED_ON, QUICK_STOP, 10, S.SWITCH_ON_DISABLED),
    (S.OPERATION_ENABLED, QUICK_STOP, 11, S.QUICK_STOP_ACTIVE),
    (S.QUICK_STOP_ACTIVE, DISABLE_VOLTAGE, 12, S.SWITCH_ON_DISABLED),
    (S.FAULT, FAULT_RESET, 15, S.SWITCH_ON_DISABLED),
]


@pytest.mark.parametrize("start, cw, number, end", TRANSITIONS,
                         ids=[f"{t[2]}:{t[0].name}->{t[3].name}@{t[1]:#04x}" for t in TRANSITIONS])
def test_controlword_transition(start, cw, number, end):
    d = drive_in(start)
    assert d.on_controlword(cw) == number
    assert d.state is end
    assert d.history[-1] == number


# every (state, command) pair not in the standard's table leaves the state alone
_ALL_CW = [SHUTDOWN, SWITCH_ON, ENABLE_OP, DISABLE_VOLTAGE, QUICK_STOP]
_DEFINED = {(t[0], t[1]) for t in TRANSITIONS} | {(S.READY_TO_SWITCH_ON, ENABLE_OP)}


_UNDEFINED = [(s, cw) for s in State for cw in _ALL_CW if (s, cw) not in _DEFINED]


@pytest.mark.parametrize("state, cw", _UNDEFINED,
                         ids=[f"{s.name}@{cw:#04x}" for s, cw in _UNDEFINED])
def test_undefined_commands_change_nothing(state, cw):
    d = drive_in(state)
    before = list(d.history)
    assert d.on_controlword(cw) is None
    assert d.state is state
    assert d.history == before


def test_transitions_0_and_1_at_power_on():
    d = Cia402Drive(initialised=False)
    assert d.history == [0] and d.state is S.NOT_READY_TO_SWITCH_ON
    assert d.on_controlword(SHUTDOWN) is None  # commands ignored until initialised
    assert d.initialise() == 1
    assert d.state is S.SWITCH_ON_DISABLED
    assert d.initialise() is None
    assert Cia402Drive().history == [0, 1]


def test_switch_on_with_enable_goes_on_to_operation_enabled():
    d = drive_in(S.READY_TO_SWITCH_ON)
    assert d.on_controlword(ENABLE_OP) == 4
    assert d.state is S.OPERATION_ENABLED
    assert d.history[-2:] == [3, 4]


@pytest.mark.parametrize("state", list(State))
def test_transition_13_from_any_state(state):
    d = drive_in(state)
    result = d.fault(0x7500)
    assert d.error_code == 0x7500
    if state in (S.FAULT_REACTION_ACTIVE, S.FAULT):
        assert result is None
        assert d.state is state
    else:
        assert result == 13
        assert d.state is S.FAULT_REACTION_ACTIVE
        assert not d.torque_enabled


def test_transition_14_fault_reaction_complete():
    d = drive_in(S.FAULT_REACTION_ACTIVE)
    assert d.on_controlword(FAULT_RESET) is None  # no reset while reacting
    assert d.complete_fault_reaction() == 14
    assert d.state is S.FAULT
    assert d.complete_fault_reaction() is None


def test_transition_12_quick_stop_completed():
    d = drive_in(S.QUICK_STOP_ACTIVE, quick_stop_option_code=2)
    assert d.on_controlword(ENABLE_OP) is None     # option 2: no return to OE
    assert d.complete_quick_stop() == 12
    assert d.state is S.SWITCH_ON_DISABLED


def test_transition_16_quick_stop_option_5_to_8():
    d = drive_in(S.QUICK_STOP_ACTIVE, quick_stop_option_code=6)
    assert d.complete_quick_stop() is None         # stays in QUICK STOP ACTIVE
    assert d.state is S.QUICK_STOP_ACTIVE
    assert d.on_controlword(ENABLE_OP) == 16
    assert d.state is S.OPERATION_ENABLED


def test_fault_reset_only_on_rising_edge_of_bit_7():
    d = drive_in(S.OPERATION_ENABLED)
    d.on_controlword(0x80 | ENABLE_OP)   # bit 7 already high when the fault occurs
    d.fault(0x2310)
    d.complete_fault_reaction()
    assert d.on_controlword(0x80) is None          # still high: no edge
    assert d.state is S.FAULT
    assert d.on_controlword(0x80) is None
    assert d.on_controlword(0x00) is None          # falling edge does nothing
    assert d.state is S.FAULT
    assert d.error_code == 0x2310
    assert d.on_controlword(0x80) == 15            # rising edge
    assert d.state is S.SWITCH_ON_DISABLED
    assert d.error_code == 0


def test_fault_ignores_other_commands():
    d = drive_in(S.FAULT)
    for cw in _ALL_CW:
        assert d.on_controlword(cw) is None
    assert d.state is S.FAULT


def test_full_cycle_history():
    d = Cia402Drive()
    d.set_mode_of_operation(10)
    for cw in (SHUTDOWN, SWITCH_ON, ENABLE_OP, DISABLE_OP, SHUTDOWN, DISABLE_VOLTAGE):
        d.on_controlword(cw)
    assert d.history == [0, 1, 2, 3, 4, 5, 6, 7]


# --- torque and modes of operation -------------------------------------------------------

@pytest.mark.parametrize("state", list(State))
def test_torque_only_in_operation_enabled(state):
    d = drive_in(state)
    assert d.torque_enabled == (state is S.OPERATION_ENABLED)
    assert d.applied_torque(1234) == (1234 if state is S.OPERATION_ENABLED else 0)


def test_torque_refused_before_operation_enabled_step_by_step():
    d = Cia402Drive()
    d.set_mode_of_operation(10)
    for cw in (SHUTDOWN, SWITCH_ON):
        d.on_controlword(cw)
        assert d.applied_torque(500) == 0
    d.on_controlword(ENABLE_OP)
    assert d.applied_torque(500) == 500
    d.on_controlword(DISABLE_OP)
    assert d.applied_torque(500) == 0


def test_torque_needs_cst_mode():
    d = Cia402Drive()
    for cw in (SHUTDOWN, SWITCH_ON, ENABLE_OP):
        d.on_controlword(cw)
    assert d.state is S.OPERATION_ENABLED
    assert d.mode_of_operation_display == 0
    assert not d.torque_enabled
    assert d.applied_torque(500) == 0
    assert not d.statusword & 0x1000
    d.set_mode_of_operation(10)
    assert d.torque_enabled and d.statusword & 0x1000


def test_unsupported_mode_rejected():
    d = Cia402Drive()
    with pytest.raises(ValueError, match="8"):
        d.set_mode_of_operation(8)
    assert d.mode_of_operation_display == 0
    d2 = Cia402Drive(supported_modes=(8, 9, 10))
    d2.set_mode_of_operation(8)
    assert d2.mode_of_operation_display == 8


# --- EDS -----------------------------------------------------------------------------------

canopen = pytest.importorskip("canopen")


@pytest.mark.parametrize("node_id", [1, 2, 42])
def test_eds_imports(node_id):
    od = canopen.import_od(str(EDS), node_id)
    assert od[0x1000].default == 0x00020192
    assert od[0x1005].default == 0x80
    assert od[0x1400][1].default == 0x200 + node_id
    assert od[0x1800][1].default == 0x180 + node_id
    assert [od[0x1600][i].default for i in (1, 2)] == [0x60400010, 0x60710010]
    assert [od[0x1A00][i].default for i in (1, 2)] == [0x60410010, 0x60640020]
    assert od[0x1016][0].default == 1
    for index, dtype in [(0x603F, 0x6), (0x6040, 0x6), (0x6041, 0x6), (0x6060, 0x2),
                         (0x6061, 0x2), (0x6064, 0x4), (0x606C, 0x4), (0x6071, 0x3)]:
        assert od[index].data_type == dtype, hex(index)
    assert od[0x60C2][1].data_type == 0x5 and od[0x60C2][2].data_type == 0x2
    for index in (0x1001, 0x1006, 0x1007, 0x1017, 0x1018):
        assert index in od


def test_local_node_from_eds_has_the_cyclic_pdos():
    net = canopen.Network()
    net.connect(interface="virtual", channel="test_cia402_eds")
    try:
        node = canopen.LocalNode(3, canopen.import_od(str(EDS), 3))
        net.add_node(node)
        node.rpdo.read(from_od=True)
        node.tpdo.read(from_od=True)
        assert node.rpdo[1].cob_id == 0x203
        assert [v.index for v in node.rpdo[1].map] == [0x6040, 0x6071]
        assert node.tpdo[1].cob_id == 0x183
        assert [v.index for v in node.tpdo[1].map] == [0x6041, 0x6064]
        assert node.tpdo[1].trans_type == 1
        assert node.sdo[0x1000].raw == 0x00020192
        # a master on the same (virtual) bus reads the device type over SDO
        master = canopen.Network()
        master.connect(interface="virtual", channel="test_cia402_eds")
        try:
            remote = master.add_node(3, str(EDS))
            assert remote.sdo[0x1000].raw == 0x00020192
            assert remote.sdo[0x60C2][2].raw == -3
        finally:
            master.disconnect()
    finally:
        net.disconnect()

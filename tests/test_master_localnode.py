"""The bench's CANopen master (controller_rt.master.DriveMaster, and ControllerRole for a short run)
against a strict CiA 402 drive written independently of the bench's simulator
(tests/localnode_drive.py, on canopen.LocalNode): the `drive-1ms` description, classical CAN, nodes
1 (x) and 2 (y), on a python-can `virtual` channel of its own per test."""
from __future__ import annotations

import contextlib
import logging
import struct
import threading
import time
import uuid
from dataclasses import replace

import can
import canopen
import pytest
from busrig import NO_ENVELOPE
from canopen.sdo.exceptions import SdoAbortedError
from localnode_drive import OE, QSA, READY, SOD, make_drives

from controller_rt import cyclic
from controller_rt.controller import ControllerRole
from controller_rt.cyclic import EnvelopeStop
from controller_rt.master import BootError, DriveMaster
from hil.can import schedule as cs
from hil.config import BusConfig, RunConfig
from hil.drives import PRESETS

pytestmark = pytest.mark.timeout(30)

D1MS = PRESETS["drive-1ms"]
PERIOD = 1e-3
BOOT_TIMEOUT = 3.0


@contextlib.contextmanager
def bench(description=D1MS, **drive_options):
    """Two drives of `description` on a fresh virtual channel, and the master's bus. Closes
    everything, even when the test fails."""
    channel = f"ln-{uuid.uuid4().hex}"
    drives = make_drives(description, channel, **drive_options)
    bus = can.Bus(interface="virtual", channel=channel)
    masters: list[DriveMaster] = []
    try:
        yield channel, drives, bus, masters
    finally:
        for m in masters:
            with contextlib.suppress(Exception):
                m.stop_heartbeat()
                m.detach()
        with contextlib.suppress(Exception):
            bus.shutdown()
        for d in drives:
            d.close()


@pytest.fixture(autouse=True)
def no_threads_left():
    """Every thread a test starts (the drives' notifiers, heartbeat tasks, the role's thread) has
    ended when it is over."""
    before = set(threading.enumerate())
    yield
    end = time.monotonic() + 3.0
    while (left := [t for t in threading.enumerate() if t not in before and t.is_alive()]) and time.monotonic() < end:
        time.sleep(0.01)
    assert not left, f"threads left running: {[t.name for t in left]}"


def new_master(bus, masters, stamped=False, lockstep=False, drives=D1MS) -> DriveMaster:
    m = DriveMaster(bus, cs.make_profile("classical", (1, 2), stamped=stamped), period=PERIOD, drives=drives,
                    lockstep=lockstep)
    masters.append(m)
    return m


def mapping(drive, index):
    return [drive.value(index, s) for s in range(1, drive.value(index, 0) + 1)]


def assert_no_drive_errors(drives):
    for d in drives:
        assert d.errors == [], d.errors


def left_by_shutdown_rpdo(drive) -> bool:
    """The drive left Operation Enabled by the Shutdown the master sent in its RPDO (transition 8)."""
    return ("RPDO at SYNC: shutdown", OE, READY) in drive.history


# -- the drive itself: CiA 301 abort codes, boot-up ---------------------------------------------

def test_the_drive_answers_with_the_cia301_abort_codes():
    """The drive, seen by a plain canopen SDO client: absent object 0x06020000, absent sub-index
    0x06090011 (also of an array: canopen's ODArray alone would make up 0x1016:02), read-only
    0x06010002, the vendor's 0x2100 not mappable 0x06040041, 0x1019 written while 0x1006 is not 0
    0x08000022; NMT reset -> boot-up [0] -> pre-operational, where a SYNC gets no TPDO."""
    with bench(per_node={1: {"absent": {0x1019, (0x1400, 5)}, "vendor_2100": True}}) as (_channel, drives, bus, _):
        net = canopen.Network(bus)
        net.notifier = can.Notifier(bus, net.listeners, 0.05)
        try:
            node = net.add_node(canopen.RemoteNode(1, canopen.ObjectDictionary()))
            node.sdo.RESPONSE_TIMEOUT = 0.5
            booted = threading.Event()
            net.subscribe(0x701, lambda cob, data, ts: bytes(data) == b"\x00" and booted.set())
            node.nmt.send_command(0x82)
            assert booted.wait(2.0), "no boot-up message 0x701 [0] after NMT reset communication"
            for index, sub, code in ((0x1019, 0, 0x06020000), (0x1400, 5, 0x06090011), (0x1016, 2, 0x06090011),
                                     (0x6041, 1, 0x06090011), (0x5FFF, 0, 0x06020000)):
                with pytest.raises(SdoAbortedError) as exc:
                    node.sdo.upload(index, sub)
                assert exc.value.code == code, f"0x{index:04X}:{sub:02X}: {exc.value}"
            with pytest.raises(SdoAbortedError) as exc:
                node.sdo.download(0x6041, 0, b"\x00\x00")
            assert exc.value.code == 0x06010002
            assert node.sdo.upload(0x2100, 0) == bytes([35])  # a temperature, not a SYNC counter echo
            node.sdo.download(0x1800, 1, struct.pack("<I", 0x80000181))
            node.sdo.download(0x1A00, 0, b"\x00")
            with pytest.raises(SdoAbortedError) as exc:
                node.sdo.download(0x1A00, 1, struct.pack("<I", 0x21000008))
            assert exc.value.code == 0x06040041
            with pytest.raises(SdoAbortedError) as exc:  # a write of an absent object
                node.sdo.download(0x1019, 0, b"\xf0")
            assert exc.value.code == 0x06020000
            node.sdo.download(0x1006, 0, struct.pack("<I", 1000))
            with pytest.raises(SdoAbortedError) as exc:  # the other drive has 0x1019: only while 0x1006 is 0
                drive2 = net.add_node(canopen.RemoteNode(2, canopen.ObjectDictionary()))
                drive2.sdo.RESPONSE_TIMEOUT = 0.5
                drive2.sdo.download(0x1006, 0, struct.pack("<I", 1000))
                drive2.sdo.download(0x1019, 0, b"\xf0")
            assert exc.value.code == 0x08000022
            # PDOs in operational only: a SYNC in pre-operational is not answered
            assert drives[0].nmt_state == "PRE-OPERATIONAL"
            bus.send(can.Message(arbitration_id=0x80, data=[1], is_extended_id=False))
            time.sleep(0.05)
            assert drives[0].syncs == 0 and drives[0].tpdos_sent == 0
        finally:
            net.notifier.stop(1.0)
        assert_no_drive_errors(drives)


# -- 1. boot against the full drive ---------------------------------------------------------------

def heartbeats(channel, timeout=0.5) -> dict[int, int]:
    """{node ID: NMT state} from the drives' heartbeats (0x700 + ID) seen within `timeout`."""
    seen = {}
    listener = can.Bus(interface="virtual", channel=channel)
    try:
        end = time.monotonic() + timeout
        while len(seen) < 2 and (left := end - time.monotonic()) > 0:
            msg = listener.recv(left)
            if msg is not None and msg.arbitration_id in (0x701, 0x702) and len(msg.data) == 1:
                seen[msg.arbitration_id - 0x700] = msg.data[0]
    finally:
        listener.shutdown()
    return seen


def test_boot_configures_and_enables_the_full_drive():
    with bench() as (channel, drives, bus, masters):
        m = new_master(bus, masters)
        m.boot(BOOT_TIMEOUT)
        assert heartbeats(channel) == {1: 0x05, 2: 0x05}  # 0x1017 = 100 ms, operational
        assert m.setup_record() == {"missing": [], "notes": [], "tpdo_matched_by": "arrival after the SYNC"}
        for node_id, d in zip((1, 2), drives):
            assert d.nmt_state == "OPERATIONAL"
            assert d.state == OE and d.value(0x6041) & 0x6F == 0x27
            assert d.value(0x1006) == 1000
            assert d.value(0x1019) == cs.SYNC_COUNTER_OVERFLOW
            assert (d.value(0x60C2, 1), d.value(0x60C2, 2)) == (100, -5)  # 100 x 10^-5 s = 1 ms
            assert d.value(0x1016, 1) == (0x7F << 16) | 1000
            assert d.value(0x1017) == 100
            assert d.value(0x1007) == 500  # half a period (drive-1ms)
            assert d.value(0x1400, 5) == 3  # RPDO deadline: 3 periods, in ms
            assert d.value(0x6007) == 3  # quick stop on a lost master
            assert d.value(0x6060) == 10 and d.value(0x6061) == 10
            assert d.value(0x1400, 1) == 0x200 + node_id and d.value(0x1400, 2) == 1
            assert d.value(0x1800, 1) == 0x180 + node_id and d.value(0x1800, 2) == 1
            assert mapping(d, 0x1600) == [0x60400010, 0x60710010]
            assert mapping(d, 0x1A00) == [0x60410010, 0x60640020]
        m.shutdown()
        for d in drives:
            assert d.wait(lambda d=d: d.state != OE and d.nmt_state == "STOPPED", 2.0), (d.state, d.history)
        assert_no_drive_errors(drives)


def test_boot_refuses_drives_of_another_description():
    """The check the first test passes fails where the drives are not those described: drives of
    drive-250us (400 N rated force, max 2500 ‰) against the description drive-1ms."""
    with bench(PRESETS["drive-250us"]) as (_, drives, bus, masters):
        m = new_master(bus, masters)
        with pytest.raises(BootError) as exc:
            m.boot(BOOT_TIMEOUT)
        text = str(exc.value)
        assert "0x6076:00 is 400000 on the drive, 250000 in the description" in text
        assert "0x6072:00 is 2500 on the drive, 3000 in the description" in text
        assert all(d.state == SOD for d in drives)


# -- 2. optional objects the drive does not have ----------------------------------------------

ABSENT_CASES = [
    pytest.param({0x1019}, False, ["0x1019:00"], 0x06020000, id="0x1019"),
    pytest.param({0x60C2}, False, ["0x60C2:01", "0x60C2:02"], 0x06020000, id="0x60C2"),
    pytest.param({0x1016}, False, ["0x1016:01"], 0x06020000, id="0x1016"),
    pytest.param({(0x1016, 1)}, False, ["0x1016:01"], 0x06090011, id="0x1016-sub1"),
    pytest.param({(0x1400, 5)}, False, ["0x1400:05"], 0x06090011, id="0x1400-sub5-realtime"),
    pytest.param({(0x1400, 5)}, True, [], None, id="0x1400-sub5-lockstep"),
    pytest.param({0x6502}, False, [], None, id="0x6502"),
]


@pytest.mark.parametrize("absent,lockstep,objects,code", ABSENT_CASES)
def test_boot_without_an_optional_object(absent, lockstep, objects, code):
    with bench(absent=absent) as (_, drives, bus, masters):
        m = new_master(bus, masters, lockstep=lockstep)
        m.boot(BOOT_TIMEOUT)
        assert all(d.state == OE for d in drives)
        missing = m.setup_record()["missing"]
        assert sorted((e["node"], e["object"], e["abort"]) for e in missing) == sorted(
            (n, o, f"0x{code:08X}") for n in (1, 2) for o in objects)
        if lockstep:  # 0x1400:05 is a clock-bound monitor: not written at all in lockstep
            assert all((s.index, s.sub) != (0x1400, 5) for i in range(2) for s in m.protections(i))
            assert any("RPDO deadline 0x1400:05" in n for n in m.notes)
            assert all(d.value(0x1007) == 0 for d in drives)  # nor the synchronous window
        if absent == {0x6502}:
            assert [n for n in m.notes if "0x6502" in n] == [
                f"node {n} axis {a}: no 0x6502 supported drive modes; CST is checked by 0x6061 (modes of "
                "operation display) once set" for n, a in ((1, "x"), (2, "y"))]
        m.shutdown()
        assert_no_drive_errors(drives)


def test_boot_stops_where_a_drive_says_absent_with_a_code_cia301_does_not_use():
    """The tests above pass because the drive answers with CiA 301's codes: the same absence
    answered with 0x08000000 (general error) stops the boot."""
    with bench(absent={0x1019}, absent_abort=0x08000000) as (_, drives, bus, masters):
        m = new_master(bus, masters)
        with pytest.raises(BootError) as exc:
            m.boot(BOOT_TIMEOUT)
        assert "0x1019" in str(exc.value) and "0x08000000" in str(exc.value)
        assert all(d.state == SOD for d in drives)


# -- 3. a vendor object at 0x2100 that is not a SYNC counter echo -----------------------------

def test_a_vendor_0x2100_of_another_meaning_is_not_mapped():
    with bench(vendor_2100=True) as (_, drives, bus, masters):
        m = new_master(bus, masters, stamped=True)
        m.boot(BOOT_TIMEOUT)
        assert m.profile.stamped is False
        assert m.setup_record()["tpdo_matched_by"] == "arrival after the SYNC"
        assert any("names no SYNC counter echo" in n for n in m.notes)
        for d in drives:
            assert d.state == OE
            assert mapping(d, 0x1A00) == [0x60410010, 0x60640020]
        m.shutdown()
        assert_no_drive_errors(drives)


def test_a_description_that_calls_the_vendor_0x2100_an_echo_fails_the_boot():
    """The broken variant: a description naming 0x2100 as the SYNC counter echo makes the master
    map it, and the drive refuses (0x06040041, not mappable)."""
    wrong = replace(D1MS, x=replace(D1MS.x, sync_counter_echo=0x2100), y=replace(D1MS.y, sync_counter_echo=0x2100))
    with bench(vendor_2100=True) as (_, _drives, bus, masters):
        m = new_master(bus, masters, stamped=True, drives=wrong)
        with pytest.raises(BootError) as exc:
            m.boot(BOOT_TIMEOUT)
        assert "0x1A00 sub 3" in str(exc.value) and "0x06040041" in str(exc.value)


# -- 4. a write the drive refuses for another reason ---------------------------------------------

def test_a_refused_abort_connection_option_stops_the_boot():
    with bench(per_node={2: {"refuse": {(0x6007, 0): 0x06090030}}}) as (_, drives, bus, masters):
        m = new_master(bus, masters)
        with pytest.raises(BootError) as exc:
            m.boot(BOOT_TIMEOUT)
        text = str(exc.value)
        assert text.startswith("node 2: SDO write of abort connection option code 0x6007 (0x6007 sub 0 = 3) refused")
        assert "0x06090030" in text
        assert m.missing == []  # not taken for an absent object
        assert all(d.state == SOD for d in drives)  # nothing enabled


# -- 5. a short lockstep run -----------------------------------------------------------------------

@pytest.fixture(autouse=True)
def tpdo_wait_of_a_lockstep_without_losses(monkeypatch):
    """No TPDO is lost in these runs, and the drives answer from threads of this test process,
    whose garbage collector can pause it for longer than a lockstep cycle's 0.1 s floor: each
    cycle waits the whole 0.5 s for its TPDOs, so that only a drive that does not answer is
    late."""
    monkeypatch.setattr(cyclic, "LOCKSTEP_TPDO_WAIT_MIN_S", cyclic.LOCKSTEP_TPDO_WAIT_S)


def run_role(channel, duration=2.0, envelope=None, timeout=20.0, mode="lockstep"):
    cfg = RunConfig(duration=duration, telemetry_hub=None, drives="drive-1ms", profile="classical", period=PERIOD,
                    mode=mode, envelope=dict(envelope or NO_ENVELOPE), boot_timeout=BOOT_TIMEOUT)
    cfg.bus = BusConfig(interface="virtual", channel=channel, fd=False).to_dict()
    cfg = cfg.validate()
    role = ControllerRole(cfg, bus=can.Bus(interface="virtual", channel=channel), close_bus=True)
    raised = []

    def target():
        try:
            role.run()
        except BaseException as exc:  # the test looks at it
            raised.append(exc)

    t = threading.Thread(target=target, name="controller-role", daemon=True)
    t.start()
    t.join(timeout)
    if t.is_alive():
        role.cyclic.stop_requested = True
        t.join(5.0)
        pytest.fail(f"ControllerRole.run did not end within {timeout:g} s")
    return role, raised


def test_a_short_lockstep_run_against_the_strict_drive():
    with bench() as (channel, drives, _, _m):
        role, raised = run_role(channel)
        assert raised == []
        assert role.cyclic.k == 2000
        assert role.cyclic.counts["late_tpdo"] == 0 and role.cyclic.counts["stale_tpdo"] == 0, role.cyclic.counts
        rec = role.cyclic.record()
        assert not rec["held"].any()
        assert abs(rec["cmd_x"]).max() <= 3000 and abs(rec["cmd_y"]).max() <= 3000  # ‰, within 0x6072
        assert len(set(rec["enc_x"])) > 100 and len(set(rec["enc_y"])) > 100  # the drives' masses moved
        for d in drives:
            assert d.wait(lambda d=d: d.nmt_state == "STOPPED", 2.0)
            assert d.state != OE and d.value(0x6041) & 0x6F != 0x27
            assert left_by_shutdown_rpdo(d), d.history[-3:]  # by the master's Shutdown, not 0x6007
            # the run's 2000 SYNCs and the end phase's two: the Shutdown goes out right after the
            # first and takes effect at the second, which the TPDOs confirm
            assert d.syncs == 2002 and d.tpdos_sent == 2002
            assert not [e for e in d.events if e[0] in ("rpdo_discarded", "rpdo_too_short", "sync_length")]
        assert_no_drive_errors(drives)


# -- what the master does wrong against a strict drive ----------------------------------------

def test_realtime_shutdown_disables_by_its_rpdo(caplog):
    """The Shutdown goes out right after a SYNC, inside the synchronous window the master set,
    and takes effect at the next one. The master of 1ffa95f sent it long after the loop's last
    SYNC: a strict drive discarded it and stayed enabled ('node 1 axis 1 still enabled')."""
    # realtime: 0x1007 = 500 us; without the RPDO deadline, which a loaded host's 3 ms between the
    # test's last RPDO and the end phase's first would trip (its own test is below)
    no_deadline = replace(D1MS, x=replace(D1MS.x, rpdo_deadline_cycles=0), y=replace(D1MS.y, rpdo_deadline_cycles=0))
    with bench() as (_, drives, bus, masters):
        m = new_master(bus, masters, drives=no_deadline)
        m.boot(BOOT_TIMEOUT)
        # the loop's last cycle: SYNC, then its RPDO within the window; the loop ends 1.5 ms later
        profile = m.profile
        bus.send(profile.sync_message(0))
        for cob_id, data in profile.encode_rpdo(0x0F, 100, -100):
            bus.send(profile.message(cob_id, data))
        time.sleep(0.0015)
        m.cycles_done = 1
        with caplog.at_level(logging.WARNING, logger="hil.controller"):
            m.shutdown()
        for d in drives:
            assert d.wait(lambda d=d: d.nmt_state == "STOPPED", 2.0)
        for d in drives:
            assert left_by_shutdown_rpdo(d), (d.history[-3:], d.events)
        assert "still enabled" not in caplog.text, caplog.text


def test_an_envelope_stop_quick_stops_the_drives():
    """After a stop the end phase repeats the quick stop across SYNCs and sends nothing else: the
    drives take transition 11 (QUICK STOP ACTIVE, braking). The master of 1ffa95f sent Shutdown
    before the next SYNC, which overwrote the quick stop: transition 8, the axis coasted."""
    with bench() as (channel, drives, _, _m):
        role, raised = run_role(channel, duration=2.0, envelope=dict(NO_ENVELOPE, speed_mps=0.01))
        assert len(raised) == 1 and isinstance(raised[0], EnvelopeStop), raised
        assert role.outcome == "envelope"
        for d in drives:
            assert d.wait(lambda d=d: d.nmt_state == "STOPPED", 2.0)
        assert_no_drive_errors(drives)
        for d in drives:
            assert ("RPDO at SYNC: quick stop", OE, QSA) in d.history, (d.history[-3:], d.events)


def test_a_drive_that_quick_stops_itself_is_detected_within_two_cycles():
    """A drive's own protective stop (its 0x6007 reaction to a SYNC loss, say) leaves OPERATION
    ENABLED without the fault bit: the master stops the run, naming the node and the state. The
    master of 1ffa95f checked the fault bit alone and went on commanding."""
    with bench() as (channel, drives, _, _m):
        stopped_at = []

        def stop_itself():
            d = drives[1]
            if d.wait(lambda: d.syncs >= 500, 15.0):
                with d.lock:
                    stopped_at.append(d.syncs)
                    d.controlword(0x02, "the drive's own quick stop")

        t = threading.Thread(target=stop_itself, daemon=True)
        t.start()
        role, raised = run_role(channel)
        t.join(5.0)
        assert stopped_at, "the drive never got to cycle 500"
        assert len(raised) == 1 and "node 2 axis y left OPERATION ENABLED" in str(raised[0]), raised
        assert role.outcome == "fault" and getattr(raised[0], "role_exit_code", None) == 5
        assert 0 <= raised[0].k - stopped_at[0] <= 2, (raised[0].k, stopped_at)


# -- the drive's own monitors, and a realtime run --------------------------------------------------

def emcy_codes(listener, timeout: float) -> dict[int, list[int]]:
    """{node ID: [EMCY codes]} of the EMCYs (0x81, 0x82) seen within `timeout`."""
    seen: dict[int, list[int]] = {}
    end = time.monotonic() + timeout
    while (left := end - time.monotonic()) > 0:
        msg = listener.recv(left)
        if msg is not None and msg.arbitration_id in (0x81, 0x82) and len(msg.data) == 8:
            seen.setdefault(msg.arbitration_id - 0x80, []).append(struct.unpack_from("<H", bytes(msg.data))[0])
    return seen


def test_a_master_that_falls_silent_is_quick_stopped_by_the_drives_heartbeat_consumer():
    """The master sets 0x1016:01 = its node ID 0x7F, 1000 ms. When its heartbeat stops, each drive
    reports EMCY 0x8130 and takes its 0x6007 reaction, quick stop: the drives stop a dead master's
    axes on their own."""
    with bench() as (channel, drives, bus, masters):
        m = new_master(bus, masters)
        m.boot(BOOT_TIMEOUT)
        assert all(d.state == OE for d in drives)
        m.start_heartbeat()  # as the role does once the drives are enabled: the consumers arm on it
        time.sleep(0.3)
        listener = can.Bus(interface="virtual", channel=channel)
        try:
            m.stop_heartbeat()
            seen = emcy_codes(listener, 1.6)
        finally:
            listener.shutdown()
        assert seen == {1: [0x8130], 2: [0x8130]}
        for d in drives:
            assert ("abort connection (heartbeat lost): quick stop", OE, QSA) in d.history, d.history[-3:]
            assert d.wait(lambda d=d: d.state == SOD, 1.0), d.history[-3:]  # the ramp ends without SYNCs
        assert_no_drive_errors(drives)


def test_an_rpdo_deadline_quick_stops_the_drive():
    """Realtime boot: 0x1400:05 = 3 ms. SYNCs go on every millisecond, RPDOs stop: within the
    deadline and a monitor's half millisecond each drive reports EMCY 0x8250 and quick-stops."""
    with bench() as (channel, drives, bus, masters):
        m = new_master(bus, masters)
        m.boot(BOOT_TIMEOUT)
        profile = m.profile
        listener = can.Bus(interface="virtual", channel=channel)
        try:
            for k in range(5):  # a few cycles as the loop runs them: SYNC, then the RPDOs
                bus.send(profile.sync_message(k))
                for cob_id, data in profile.encode_rpdo(0x0F, 0, 0):
                    bus.send(profile.message(cob_id, data))
                time.sleep(PERIOD)
            stopped = time.monotonic()
            for k in range(5, 20):  # the master's RPDOs are lost from here
                bus.send(profile.sync_message(k))
                time.sleep(PERIOD)
            seen = emcy_codes(listener, 0.2)
        finally:
            listener.shutdown()
        # once per episode: a loaded host that sleeps past 3 ms in the first cycles makes two
        assert sorted(seen) == [1, 2] and all(set(codes) == {0x8250} for codes in seen.values()), seen
        for d in drives:
            assert d.wait(lambda d=d: d.state != OE, 1.0)
            assert ("abort connection (RPDO deadline): quick stop", OE, QSA) in d.history, d.history[-3:]
        assert time.monotonic() - stopped < 1.0
        assert_no_drive_errors(drives)


def test_a_realtime_run_ends_with_the_drives_disabled_confirmed_by_their_statusword():
    """A 1 s realtime run at 1 ms against the drives with their monitors on (0x1007 = 0.5 ms,
    0x1400:05 = 3 ms, heartbeat consumer). It ends with the Shutdown taken at a SYNC; or, where a
    stall of this process kept RPDOs from the drives for longer than their deadline, with the
    drives' own quick stop, which the master detects and confirms. Either way each drive ends
    disabled, and the master's end phase has its statusword's word for it."""
    with bench() as (channel, drives, _, _m):
        role, raised = run_role(channel, duration=1.0, mode="realtime")
        assert raised == [] or "left OPERATION ENABLED" in str(raised[0]), raised
        for d in drives:  # a quick stop's ramp ends two periods after the last SYNC
            assert d.wait(lambda d=d: d.nmt_state == "STOPPED" and d.state in (SOD, READY), 2.0), d.history[-3:]
        if not raised:
            assert all(left_by_shutdown_rpdo(d) for d in drives), [d.history[-3:] for d in drives]
        assert role.master.confirmed_disabled is True
        assert_no_drive_errors(drives)

"""The master against the bench's simulator as a strict CiA 402 drive (hil.drives.AxisDrive:
`transitions = "at_sync"`, the default, and `absent_objects`): whole runs, as processes over
hostbus, at 1 ms on the classical profile with the `drive-1ms` description on both sides, as a
real drive would be run. The same cases against a second implementation of such a drive, on
canopen's LocalNode, are in test_master_localnode.py."""
from __future__ import annotations

import re

import pytest
from busrig import NO_ENVELOPE

from hil.cli import main
from hil.config import BusConfig, RunConfig
from hil.drives import OPTIONAL_OBJECTS
from hil.experiments import run as hilrun
from hil.faults import parse_spec
from hil.record import load_record

pytestmark = pytest.mark.timeout(120)

DISABLED = {"SWITCH_ON_DISABLED", "READY_TO_SWITCH_ON"}  # what a confirmed Shutdown or quick stop leaves


def run_1ms(tmp_path, mode: str, duration: float = 1.0, **kw) -> dict:
    cfg = RunConfig(controller="dcarc", period=1e-3, profile="classical", drives="drive-1ms", mode=mode,
                    duration=duration, telemetry_hub=None, envelope=dict(NO_ENVELOPE), **kw)
    cfg, busload = hilrun.prepare(cfg, BusConfig(), None)
    return hilrun.run(cfg, tmp_path, busload)


def test_a_lockstep_run_completes_and_ends_with_the_drives_disabled(tmp_path):
    idx = run_1ms(tmp_path, "lockstep")
    assert idx["outcome"] == "completed" and idx["cycles"] == 1000
    assert set(idx["drives_end"]) <= DISABLED, idx["drives_end"]


@pytest.mark.realtime
def test_a_realtime_run_ends_with_every_drive_disabled_confirmed_by_its_statusword(tmp_path):
    """The Shutdown goes out right after a SYNC, inside the 0.5 ms synchronous window the master
    sets, takes effect at the next SYNC, and the TPDOs of that one confirm it. A VM's stall makes
    the run INVALID by its timing verdict, or, where the master's SYNC comes more than 1.5 periods
    after the last, the drives' SYNC timeout quick-stops them and the master stops the run: the
    end is then the quick stop, repeated until confirmed, and must hold the same."""
    try:
        idx = run_1ms(tmp_path, "realtime")
        assert idx["outcome"] in ("completed", "invalid") and idx["stop"] is None, idx.get("stop")
    except hilrun.RunError as exc:
        idx = exc.indexes
        assert idx is not None and idx["outcome"] == "fault", exc
        assert "left OPERATION ENABLED: QUICK STOP ACTIVE" in idx["stop"]["reason"], idx["stop"]
    assert set(idx["drives_end"]) <= DISABLED and len(idx["drives_end"]) == 2, idx["drives_end"]
    assert idx["drives_confirmed_disabled"] is True


@pytest.mark.realtime
def test_a_drive_that_quick_stops_itself_is_detected_within_two_cycles(tmp_path):
    """RPDOs lost for 20 ms from 0.5 s: each drive's RPDO deadline (0x1400:05 = 3 ms) runs out
    and its 0x6007 = quick stop takes it to QUICK STOP ACTIVE, no fault bit. The master stops the
    run (exit 5) naming the node and the state, at most 2 cycles after the drive left OPERATION
    ENABLED, by the plant's own record of when it did. The simulated drives have no minimum cycle,
    hence no SYNC timeout: on a loaded host a late SYNC at the run's start would quick-stop them
    before their TPDOs flow, and the subject here is the detection of a stop in a running loop."""
    sim = tmp_path / "no-sync-timeout.toml"
    sim.write_text('version = 1\npreset = "drive-1ms"\n[x]\nmin_cycle_s = 0.0\n[y]\nmin_cycle_s = 0.0\n')
    with pytest.raises(hilrun.RunError) as exc:
        run_1ms(tmp_path, "realtime", sim_drives=str(sim),
                faults=[parse_spec("drop:frames=RPDO,at=0.5,for=20ms").to_dict()])
    idx = exc.value.indexes
    assert idx["outcome"] == "fault", idx.get("stop")
    reason = idx["stop"]["reason"]
    assert "left OPERATION ENABLED" in reason and ("QUICK STOP ACTIVE" in reason or "SWITCH ON DISABLED" in reason)
    # the EMCYs named are the stopping drive's, its reaction's among them (RPDO deadline)
    node = re.match(r"node (\d+) ", reason)
    assert node and re.search(rf"EMCY [0-9A-Fx, ]*0x8250[0-9A-Fx, ]* from node {node[1]}\)", reason), reason
    left_at, stop = idx["faults"]["drives_disabled_at"], idx["stop"]["cycle"]
    assert left_at is not None and stop >= left_at["cycle"], (idx["stop"], left_at)
    # the cycles the master ran with a fresh TPDO after the drive left: one it held for want of a
    # TPDO cannot show it the state, nor can the ticks a stall of the host skipped (no SYNC went
    # out, the record has no row); a stall of 3 ms runs out the drives' RPDO deadline by itself
    c = load_record(tmp_path / "controller.rec")
    after = (c["k"] > left_at["cycle"]) & (c["k"] <= stop)
    shown = int((after & (c["held"] == 0)).sum())
    assert shown <= 2, (idx["stop"], left_at, c[["k", "held", "overrun"]][after | (c["k"] == left_at["cycle"])])


def lacking(tmp_path, *absent: str) -> str:
    """A drive-1ms simulator without `absent`, both axes."""
    sim = tmp_path / "lacking.toml"
    body = f"absent_objects = {list(absent)!r}\n".replace("'", '"')
    sim.write_text(f'version = 1\npreset = "drive-1ms"\n[x]\n{body}[y]\n{body}')
    return str(sim)


def test_a_run_without_the_optional_objects_completes_and_its_record_names_them(tmp_path):
    """Realtime (so that the boot writes the monitors 0x1007 and 0x1400:05 too): every optional
    object the master would write is absent; the run completes and indexes.json lists each, per
    node, with CiA 301's abort code."""
    writes = [o for o in OPTIONAL_OBJECTS if o not in ("0x6502", "0x1016")]  # 0x6502 is read; 0x1016 whole below
    try:
        idx = run_1ms(tmp_path, "realtime", duration=0.3, sim_drives=lacking(tmp_path, *writes))
    except hilrun.RunError as exc:  # a VM's stall can trip the drives' SYNC timeout: not this test's subject
        idx = exc.indexes
        assert idx is not None and "QUICK STOP ACTIVE" in idx["stop"]["reason"], exc
    missing = {(m["node"], m["object"], m["abort"]) for m in idx["drives_setup"]["missing"]}
    assert missing == {(n, o, c) for n in (1, 2) for o, c in (("0x1019:00", "0x06020000"), ("0x60C2:01", "0x06020000"),
                                                            ("0x60C2:02", "0x06020000"), ("0x1016:01", "0x06090011"),
                                                            ("0x1400:05", "0x06090011"))}, missing


@pytest.mark.parametrize("absent", OPTIONAL_OBJECTS)
def test_a_boot_without_an_optional_object_succeeds_and_names_it(tmp_path, capsys, absent):
    sim = lacking(tmp_path, absent)
    rc = main(["run", "--dry-run", "--mode", "realtime", "--drives", "drive-1ms", "--sim-drives", str(sim),
               "--profile", "classical", "--period", "0.001", "--out", str(tmp_path / "dry")])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "the drives match the description" in out
    if absent == "0x6502":  # read, not written: a note
        assert "no 0x6502 supported drive modes" in out, out
    else:
        shown = [line for line in out.splitlines() if line.startswith(("node 1: no 0x", "node 2: no 0x"))]
        assert len(shown) == 2 * (2 if absent == "0x60C2" else 1), out
        code = "0x06090011" if ":" in absent else "0x06020000"
        assert all(absent.split(":")[0] in line and f"abort {code}" in line for line in shown), out
        assert f"{absent.split(':')[0]}" not in "".join(line for line in out.splitlines() if "would get" in line)


@pytest.mark.parametrize("transitions, state", [("at_sync", "READY_TO_SWITCH_ON"),
                                                ("on_arrival", "SWITCH_ON_DISABLED")])
def test_the_c_loop_holds_a_controlword_to_the_sync_the_last_one_winning(tmp_path, transitions, state):
    """The plant's cyclic path in C (hostbus), lockstep: SYNC 0, then a quick stop and a Shutdown
    in two RPDOs, then SYNC 1. The strict drive takes the Shutdown alone, at SYNC 1 (transition
    8); the lenient one, by name, took the quick stop as it came, which the simulator ends at once
    (CST without a ramp: SWITCH ON DISABLED), and no Shutdown from QUICK STOP ACTIVE."""
    import uuid

    from hil.can import cia
    from hil.can import schedule as cs
    from hil.can.bus import open_bus
    from plant_fmu.plant import Plant

    sim = tmp_path / "sim.toml"
    sim.write_text(f'version = 1\n[x]\ntransitions = "{transitions}"\n[y]\ntransitions = "{transitions}"\n')
    cfg = RunConfig(profile="fd", duration=0.01, telemetry_hub=None, sim_drives=str(sim),
                    bus=BusConfig(interface="hostbus", channel=f"strict-{uuid.uuid4().hex[:8]}").to_dict()).validate()
    master = open_bus(BusConfig(**cfg.bus))
    plant = Plant(cfg, bus=open_bus(BusConfig(**cfg.bus)))
    profile = cs.FdProfile(1)
    try:
        plant.open()
        assert plant.cycle_in == "c"
        node = plant.nodes[0]
        node.nmt_state = cia.OPERATIONAL
        for d in node.cia402:
            d.set_mode_of_operation(cia.MODE_CST)
            for cw in (0x06, 0x07, 0x0F):
                d.on_controlword(cw)
        frames = [profile.sync_message(0), *(profile.message(c, d) for c, d in profile.encode_rpdo(0x0F, 0, 0)),
                  *(profile.message(c, d) for cw in (0x02, 0x06) for c, d in profile.encode_rpdo(cw, 0, 0)),
                  profile.sync_message(1)]
        for msg in frames:
            master.send(msg)
        with pytest.raises(TimeoutError):
            plant.serve(timeout=0.3)
        assert [d.state.name for d in node.cia402] == [state, state]
    finally:
        plant.close()
        master.shutdown()

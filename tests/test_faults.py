"""Fault injection (issue 12): the grammar, the bus layer, and for each fault kind its detection and
the reaction, as the controller and the drives can see them (never the injector's knowledge).

Most kinds run in-process (tests/busrig.py: plant and controller on a python-can virtual bus, in
lockstep, the faults from the run configuration, as `hil run` passes them); the process faults,
the babbling node and the record in indexes.json go through `hil run` over the host transport.
The fault starts at t = 0.1 s, cycle 500, unless said otherwise.
"""
from __future__ import annotations

import contextlib
import json
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from busrig import NO_ENVELOPE, Rig

from controller_rt.core import ControllerCore
from controller_rt.cyclic import START_TPDO_WAIT_S, CyclicError, CyclicMaster
from hil.can import cia
from hil.can import schedule as cs
from hil.cli import main
from hil.config import BusConfig, EnvelopeLimits, RunConfig
from hil.errors import ConfigError, RunError
from hil.experiments import run as hilrun
from hil.experiments.fault_matrix import STANDARD, format_table, row_of
from hil.faults import KINDS, Fault, fault_list, load_scenario, parse_spec
from hil.net import free_port
from hil.record import load_record
from hil.telemetry.recording import read_recording
from plant_fmu.cia402 import STATUSWORD_VALUE, State

K0 = 500                       # the faults' cycle (t = 0.1 s)
STALE = EnvelopeLimits().stale_cycles  # N: cycles in a row without a fresh TPDO that stop the run
ENABLED = STATUSWORD_VALUE[State.OPERATION_ENABLED]


def rig_run(specs: list[str], controller: str = "arc", duration: float = 0.4, profile: str = "fd", **extra):
    """Plant and controller in one process, the faults from the configuration; returns the
    fault record `hil run` would write, the controller's rows and the roles."""
    cfg = RunConfig(duration=duration, controller=controller, telemetry_hub=None, profile=profile, **extra)
    cfg.faults = [f.to_dict() for f in fault_list(specs)]
    with Rig(cfg) as rig:
        with contextlib.suppress(Exception):  # a fault stop or an envelope stop: its outcome is in the role
            rig.run_controller()
        role = rig.role
        time.sleep(0.05)  # the plant thread handles the last frames
        outcome = role.outcome
        done = {"controller": role.done_report(), "plant": rig.plant.done_report()}
        record = hilrun.fault_record(cfg, done, outcome, [], [])
        return record, role.cyclic.record(), role, rig.plant


def first(record) -> dict:
    return record["faults"][0]


@pytest.fixture(scope="module")
def fault_free():
    return {c: rig_run([], controller=c)[1] for c in ("pid", "arc")}


def peak_um(rows, start=K0) -> float:
    return float(np.abs(rows["eps_c"][start:]).max() * 1e6)


# -- the grammar -----------------------------------------------------------------------------

def test_every_documented_example_parses():
    examples = ["drop:frames=TPDO,at=1.0,burst=5", "drop:frames=RPDO,at=0.5,for=1.0,p=0.05,seed=3",
                "delay:frames=TPDO,at=1.0,for=0.5,by=120us", "delay:frames=TPDO,at=1,for=1,by=50us..300us,seed=1",
                "duplicate:frames=TPDO,at=1.0,for=0.2", "corrupt:frames=SYNC,at=1.0,burst=2",
                "busoff:at=1.0,for=20ms", "babble:cob=0x001,load=0.3,at=1.0,for=0.5",
                "drive_fault:at=1.0,node=1,code=0x5530", "encoder_glitch:at=1.0,axis=x,counts=400",
                "encoder_freeze:at=1.0,for=50ms,axis=y", "torque_derate:at=1.0,factor=0.5,for=0.2",
                "torque_saturate:at=1.0,limit=2V", "drive_reset:cycle=5000,node=1", "payload_step:at=1.0,kg=3",
                "friction:at=1.0,factor=1.5", "cogging:at=1.0,factor=2", "disturbance:at=1.0,axis=y,step=0.3V",
                "disturbance:at=1,axis=x,impulse=1V,for=5ms", "disturbance:at=1,axis=y,sine=200mV,hz=10",
                "stall:role=controller,at=1.0,for=50ms", "kill:role=logger,at=1.0", "kill:role=hub,at=1.0"]
    faults = [parse_spec(e, i) for i, e in enumerate(examples)]
    assert {f.kind for f in faults} == set(KINDS)
    assert faults[1].seed == 3 and faults[0].seed == 1 and faults[2].seed == 3  # default seed: place + 1
    assert faults[2].params["by_s"] == pytest.approx((120e-6, 120e-6))
    assert faults[3].params["by_s"] == pytest.approx((50e-6, 300e-6))
    assert faults[13].start_cycle(2e-4) == 5000 and faults[10].end_cycle(2e-4) == 5000 + 250
    assert faults[19].params["sine_V"] == pytest.approx(0.2)
    assert Fault.from_dict(faults[8].to_dict()) == faults[8]


@pytest.mark.parametrize("spec, names", [
    ("jitter:at=1", "unknown fault kind 'jitter'"),
    ("drop:frames=TPDO,burst=5", "exactly one of at=SECONDS or cycle=N"),
    ("drop:frames=TPDO,at=1", "drop needs for=DURATION or burst=N"),
    ("drop:frames=FOO,at=1,burst=1", "frames='FOO' is neither a frame class"),
    ("drop:frames=0x900,at=1,burst=1", "an 11-bit COB-ID"),
    ("drop:frames=TPDO,at=1,burst=1,p=2", "p=2.0 must be in (0, 1]"),
    ("delay:frames=TPDO,at=1,for=1,by=5parsecs", "unknown unit 'parsecs'"),
    ("delay:frames=TPDO,at=1,for=1,by=300us..50us", "0 <= low <= high"),
    ("busoff:at=1", "busoff needs for"),
    ("stall:role=logger,at=1,for=1", "role='logger' is not one of controller, plant"),
    ("kill:role=plant,at=1", "role='plant' is not one of logger, hub"),
    ("disturbance:at=1,axis=y", "one of step=, impulse= or sine="),
    ("disturbance:at=1,axis=z,step=1V", "axis='z' is not one of x, y"),
    ("payload_step:at=1,kg=3,colour=red", "has no field 'colour'"),
    ("payload_step:at=1,kg", "'kg' is not NAME=VALUE"),
    ("friction:at=-1,factor=2", "before the run starts"),
])
def test_a_bad_spec_names_the_bad_part(spec, names):
    with pytest.raises(ConfigError, match=None) as exc:
        parse_spec(spec)
    assert names in str(exc.value) and spec in str(exc.value)


def test_a_bad_spec_on_the_command_line_runs_nothing(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", "--duration", "0.2", "--fault", "drop:frames=TPDO,at=0.1", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "--fault 'drop:frames=TPDO,at=0.1': drop needs for=DURATION or burst=N" in err
    assert "Traceback" not in err and not out.exists()


def test_a_scenario_file(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text('version = 1\n[[fault]]\nkind = "drop"\nframes = "TPDO"\nat = 0.5\nburst = 3\n'
                    '[[fault]]\nkind = "drive_fault"\ncycle = 4000\nnode = 1\n')
    faults = load_scenario(path)
    assert [f.kind for f in faults] == ["drop", "drive_fault"] and faults[1].cycle == 4000
    assert [f.kind for f in fault_list(["busoff:at=1,for=1ms"], path)] == ["busoff", "drop", "drive_fault"]
    for text, names in (('version = 2\n[[fault]]\nkind = "drop"', "version = 2"),
                        ('version = 1\n', "no [[fault]]"),
                        ('version = 1\n[[fault]]\nframes = "TPDO"\n', "fault 1 needs a kind"),
                        ('version = 1\n[[fault]]\nkind = "drop"\nframes = "TPDO"\nat = 1\nburst = 0\n',
                         "fault 1 (drop): burst=0 must be at least 1"),
                        ('version = 1\nfaults = 3\n', "unknown key 'faults'"), ('version = [', "cannot read")):
        path.write_text(text)
        with pytest.raises(ConfigError, match=None) as exc:
            load_scenario(path)
        assert names in str(exc.value) and str(path) in str(exc.value)


def test_every_kind_has_a_test_here_and_a_row_in_the_matrix():
    tested = set(BUS_CASES) | set(DRIVE_CASES) | {"babble", "stall", "kill", "payload_step", "friction",
                                                   "cogging", "disturbance", "encoder_glitch"}
    assert tested == set(KINDS)
    assert {s.split(":")[0] for s in STANDARD} == set(KINDS)


# -- bus faults ------------------------------------------------------------------------------

BUS_CASES = {
    "drop": "drop:frames=TPDO,at=0.1,burst=3",
    "delay": "delay:frames=TPDO,at=0.1,for=1ms,by=300us",
    "duplicate": "duplicate:frames=RPDO,at=0.1,for=1ms",
    "corrupt": "corrupt:frames=SYNC,at=0.1,burst=2",
    "busoff": "busoff:at=0.1,for=20ms",
}


def test_dropped_tpdos_are_held_and_the_run_goes_on():
    record, rows, role, _ = rig_run([BUS_CASES["drop"]])
    row = first(record)
    assert record["outcome"] == "completed" and row["frames"] == 3
    assert row["detected_by"] == "controller" and row["detected_as"] == "tpdo_missing" and row["detected_cycle"] == K0
    assert list(np.flatnonzero(rows["held"])) == [K0, K0 + 1, K0 + 2]  # the last command held, for 3 cycles
    assert rows["cmd_x"][K0] == rows["cmd_x"][K0 - 1] and role.cyclic.counts["late_tpdo"] == 3
    assert record["drives_disabled"]


def test_a_tpdo_missing_for_n_cycles_stops_the_run_with_a_quick_stop():
    """N = EnvelopeLimits.stale_cycles (25: 5 ms at 0.2 ms): the (N+1)-th cycle in a row without
    a fresh TPDO stops the run, outcome `fault`."""
    record, _rows, _role, plant = rig_run(["drop:frames=TPDO,at=0.1,for=20ms"])
    assert record["outcome"] == "fault" and record["stop"]["cycle"] == K0 + STALE
    assert f"no fresh TPDO for {STALE + 1} cycles in a row" in record["stop"]["reason"]
    assert record["drives_disabled"] and not any(s == "OPERATION_ENABLED" for s in record["drives_end"])
    assert plant.disabled_at["cycle"] >= K0 + STALE  # the quick stop reached the drives
    assert first(record)["reaction_latency_s"] == pytest.approx((plant.disabled_at["cycle"] - K0) * 2e-4)


class ScriptedDrive:
    """A bus on which a drive answers SYNC k with its TPDO where `answers(k)`, at once, positions
    `enc`, and stays silent otherwise; it keeps the RPDOs the master sends, by cycle. With
    tpdo_timeout=0 the master's lockstep loop takes a silent cycle as held at once, so thousands of
    cycles run in a fraction of a second."""

    def __init__(self, profile, answers, enc=(0, 0)):
        self.profile, self.answers, self.enc = profile, answers, enc
        self.k = -1
        self.queue: list = []
        self.rpdos: list = []  # (cycle, torques)

    def send(self, msg):
        if msg.arbitration_id == cia.SYNC:
            self.k += 1
            if self.answers(self.k):
                for cob_id, data in self.profile.encode_tpdo(ENABLED, *self.enc, counter=cs.sync_counter(self.k)):
                    self.queue.append(self.profile.message(cob_id, data))
        else:
            self.rpdos.append((self.k, self.profile.decode_rpdo(msg.arbitration_id, bytes(msg.data))[2]))

    def recv(self, timeout=None):
        if not self.queue:
            return None
        msg = self.queue.pop(0)
        msg.timestamp = time.time()  # received after the SYNC went out
        return msg


# an envelope that does not look at where the gantry is: these runs are about the TPDOs alone
BLIND = EnvelopeLimits(contour_error_m=1e3, following_error_m=1e3, speed_mps=1e6, x_range_m=(-1e6, 1e6),
                       y_range_m=(-1e6, 1e6))


def scripted(answers, cycles=None, enc=(0, 0)) -> tuple[CyclicMaster, ScriptedDrive]:
    """A master in lockstep against a ScriptedDrive; run it with master.run_lockstep()."""
    profile = cs.make_profile("fd", None)
    drive = ScriptedDrive(profile, answers, enc)
    master = CyclicMaster(drive, profile, ControllerCore("arc", "circle", 2e-4), cycles=cycles, tpdo_timeout=0.0,
                          limits=BLIND)
    return master, drive


def test_communication_loss_is_watched_once_the_drives_answer_in_time():
    """In the run's first START_TPDO_WAIT_S (0.5 s: 2500 cycles at 0.2 ms) the master holds for a
    drive simulator that is still warming up, or working off a backlog of SYNCs, until it has
    answered in time N cycles in a row; from then on, and after that time in any case, N + 1
    held cycles in a row stop the run. A master that watched from cycle 0, or from the first
    fresh TPDO, would have stopped at cycle N + 1."""
    start = round(START_TPDO_WAIT_S / 2e-4)
    assert start == 2500 > STALE
    waiting, _ = scripted(lambda k: False)  # a drive that never answers in time
    with pytest.raises(CyclicError, match=f"cycle {start}: no fresh TPDO for {start + 1} cycles in a row \\(the "
                                          f"drives never answered in time for {STALE} cycles in a row\\)"):
        waiting.run_lockstep()
    assert waiting.counts["late_tpdo"] == start + 1
    # answers now and then, with runs of held cycles longer than N between: it runs to the end
    warming, _ = scripted(lambda k: k % (2 * STALE) == 0, cycles=40 * STALE)
    warming.run_lockstep()
    assert warming.k == 40 * STALE and warming.counts["late_tpdo"] == 20 * (2 * STALE - 1)
    in_step, _ = scripted(lambda k: k < STALE)
    with pytest.raises(CyclicError, match=rf"cycle {2 * STALE}: no fresh TPDO for {STALE + 1} cycles in a row "
                                          rf"\(limit {STALE}\)"):
        in_step.run_lockstep()
    late, _ = scripted(lambda k: k == start)  # past the start: watched, in step or not
    with pytest.raises(CyclicError, match=f"cycle {start + STALE + 1}: no fresh TPDO for {STALE + 1} cycles in a row"):
        late.run_lockstep()


def test_a_master_not_yet_in_step_holds_with_zero_torque():
    """A held cycle's RPDO carries zero torque until the drives have answered in time N cycles in
    a row, the last command from then on: a command held for cycles on end without feedback runs
    a cold start away (tens of mm of contour error before the envelope next looks). A master
    that always held the last command fails the first check. The drive answers every cycle but
    1 and N + 2, with positions away from the reference, so that the law commands torque."""
    m, drive = scripted(lambda k: k not in (1, STALE + 2), cycles=STALE + 3, enc=(2000, -1000))
    m.run_lockstep()
    sent = dict(drive.rpdos)
    assert sent[0] != (0, 0)  # the law's command from the one fresh sample
    assert sent[1] == (0, 0)
    assert sent[STALE + 1] != (0, 0) and sent[STALE + 2] == sent[STALE + 1]
    assert m.record()["held"].nonzero()[0].tolist() == [1, STALE + 2]


def test_delayed_tpdos_arrive_stale_and_are_not_used():
    record, rows, role, _ = rig_run([BUS_CASES["delay"]])
    assert record["outcome"] == "completed" and first(record)["detected_as"] == "tpdo_missing"
    assert role.cyclic.counts["stale_tpdo"] >= 4  # 300 µs: each TPDO one SYNC late, told by its counter
    assert rows["held"][K0:K0 + 5].all() and not rows["held"][K0 + 10:].any()


def test_duplicated_rpdos_are_seen_by_the_drive():
    record, _rows, _, _plant = rig_run([BUS_CASES["duplicate"]])
    assert record["outcome"] == "completed"
    assert first(record)["detected_by"] == "plant" and first(record)["detected_as"] == "rpdo_duplicate"
    assert first(record)["frames"] == 5


def test_a_corrupt_sync_is_lost_and_counted_as_a_bus_error():
    record, _rows, _, plant = rig_run([BUS_CASES["corrupt"]])
    assert record["outcome"] == "completed" and record["bus_errors"] == 2
    assert first(record)["detected"] and first(record)["detection_latency_s"] <= 2e-4
    assert plant.counts["syncs_missed"] == 2  # the counter of the next SYNC tells the drive


def test_bus_off_stops_the_run():
    record, _rows, _, _ = rig_run([BUS_CASES["busoff"]])
    assert record["outcome"] == "fault" and first(record)["detected_as"] == "tpdo_missing"
    assert record["stop"]["cycle"] == K0 + STALE and record["drives_disabled"]


def test_lost_heartbeats_fault_the_drive_within_the_consumer_time_plus_one_period(tmp_path):
    """The master's heartbeat stops reaching the drive (realtime, consumer time 100 ms): the drive
    faults, with its EMCY; the master quick-stops. The drive checks its consumer at least once a
    period; tolerated on top: 2 ms, a scheduling delay of the plant's process on this shared
    2-core VM (the check itself is exact to the loop pass)."""
    cfg = RunConfig(duration=1.0, mode="realtime", period=REALTIME_PERIOD_S, consumer_timeout_ms=100, heartbeat_ms=20,
                    telemetry_hub=None, envelope=NO_ENVELOPE,  # a late TPDO, or a stall's contour error, must not end it first
                    faults=[parse_spec("drop:frames=HEARTBEAT,at=0.2,for=2s").to_dict()])
    idx = _hil_run(cfg, tmp_path)
    f = idx["faults"]
    lost = [d for d in f["detections"] if d["what"] == "heartbeat_lost"]
    assert lost and lost[0]["by"] == "plant", (f["stop"], f["detections"][-6:])
    assert lost[0]["lost_for_s"] <= 0.100 + cfg.period + 0.002
    assert f["outcome"] == "fault" and f["drives_disabled"], f["stop"]


# -- drive faults ----------------------------------------------------------------------------

DRIVE_CASES = {
    "drive_fault": "drive_fault:at=0.1",
    "drive_reset": "drive_reset:at=0.1",
    "encoder_freeze": "encoder_freeze:at=0.1,for=0.2,axis=x",
    "torque_derate": "torque_derate:at=0.1,factor=0,for=0.3",
    "torque_saturate": "torque_saturate:at=0.1,limit=0.2V",
}


@pytest.mark.parametrize("profile", ["fd", "classical"])
def test_a_drive_fault_is_seen_within_two_cycles_and_every_axis_quick_stops(profile):
    node = 1 if profile == "fd" else 2
    record, _rows, _role, _plant = rig_run([f"drive_fault:at=0.1,node={node}"], profile=profile)
    row = first(record)
    assert record["outcome"] == "fault" and row["detected_by"] == "controller"
    assert row["detected_as"] in ("drive_fault", "emcy") and row["detection_latency_s"] <= 2 * 2e-4
    assert f"node {node} reports FAULT (statusword 0x" in record["stop"]["reason"]
    # every axis, also the healthy node's, ends disabled
    assert record["drives_disabled"] and len(record["drives_end"]) == 2
    assert not any(s == "OPERATION_ENABLED" for s in record["drives_end"])


def test_a_drive_reset_is_seen_from_its_boot_up_message():
    record, _rows, _role, plant = rig_run([DRIVE_CASES["drive_reset"]])
    row = first(record)
    assert record["outcome"] == "fault" and row["detected_as"] == "drive_reset"
    assert row["detection_latency_s"] <= 2 * 2e-4 and "boot-up" in record["stop"]["reason"]
    assert plant.nodes[0].nmt_state != 0x05  # back in pre-operational, not operational
    assert record["drives_disabled"]


@pytest.mark.parametrize("kind", ["encoder_freeze", "torque_derate", "torque_saturate"])
def test_a_drive_that_cannot_follow_is_stopped_by_the_envelope(kind):
    record, _rows, _role, _plant = rig_run([DRIVE_CASES[kind]], duration=0.6)
    row = first(record)
    assert record["outcome"] == "envelope" and row["detected_by"] == "controller" and row["detected_as"] == "envelope"
    assert "error" in record["stop"]["reason"] and record["drives_disabled"]  # contour or following error
    assert row["reaction_latency_s"] is not None and row["reaction_latency_s"] <= row["detection_latency_s"] + 2 * 2e-4


def test_an_encoder_glitch_shows_in_the_contour_error(fault_free):
    record, rows, _role, _plant = rig_run(["encoder_glitch:at=0.1,counts=40"])  # both axes, 20 µm
    assert record["outcome"] == "completed" and not first(record)["detected"]  # within the envelope
    assert peak_um(rows) > 2 * peak_um(fault_free["arc"])
    assert (rows["enc_x"][K0] - fault_free["arc"]["enc_x"][K0]) == pytest.approx(40, abs=3)
    big, *_ = rig_run(["encoder_glitch:at=0.1,axis=x,counts=20000"])
    assert big["outcome"] == "envelope" and first(big)["detection_latency_s"] == 0.0


# -- plant faults: nothing on the bus shows them; the law rides through ------------------------

@pytest.mark.parametrize("spec, law, factor", [
    ("payload_step:at=0.1,kg=40", "pid", 1.1),
    ("friction:at=0.1,factor=3", "arc", 3.0),
    ("cogging:at=0.1,factor=3", "arc", 1.5),
    ("disturbance:at=0.1,axis=y,step=0.3V", "arc", 2.0),
    ("disturbance:at=0.1,axis=x,impulse=1V,for=5ms", "arc", 2.0),
    ("disturbance:at=0.1,axis=y,sine=0.3V,hz=20", "arc", 2.0),
])
def test_a_plant_fault_raises_the_error_within_the_envelope(spec, law, factor, fault_free):
    record, rows, _role, _plant = rig_run([spec], controller=law)
    assert record["outcome"] == "completed" and not first(record)["detected"]
    assert first(record)["injected"] and first(record)["cycle"] == K0
    assert peak_um(rows) > factor * peak_um(fault_free[law])


def test_arc_adapts_to_a_disturbance_step(fault_free):
    """ARC's lumped-disturbance estimate (theta_hat[7], y) moves toward the step it cannot see."""
    _record, rows, *_ = rig_run(["disturbance:at=0.1,axis=y,step=0.3V"], duration=0.8)
    before = fault_free["arc"]["theta_hat"][K0 - 1, 7]
    assert rows["theta_hat"][-1, 7] - before > 0.1


# -- through `hil run`: process faults, babble, the record, reproducibility ----------------------

# The realtime fault tests run at 1 ms: they are about what the roles detect, and on a noisy
# 2-core VM a 0.2 ms run can be held from its first cycles before the fault comes (then the
# envelope stops it before the heartbeat's fault, and a run already held sees no new
# tpdo_missing at the plant's stall).
REALTIME_PERIOD_S = 1e-3


def _hil_run(cfg: RunConfig, out, bus: BusConfig | None = None) -> dict:
    cfg, busload = hilrun.prepare(cfg, BusConfig(), bus)
    try:
        return hilrun.run(cfg, out, busload)
    except RunError as exc:
        assert exc.indexes is not None, str(exc)
        return exc.indexes


def test_a_babbling_node_is_seen_by_the_drive_and_the_run_goes_on(tmp_path):
    cfg = RunConfig(duration=0.5, telemetry_hub=None,
                    faults=[parse_spec("babble:cob=0x001,load=0.3,at=0.1,for=0.2").to_dict()])
    idx = _hil_run(cfg, tmp_path)
    row = idx["faults"]["faults"][0]
    assert idx["outcome"] == "completed" and row["frames"] > 100  # ~2200 frames/s of 8 bytes at 1 Mbit/s
    assert row["detected_by"] == "plant" and row["detected_as"] == "unexpected_frames"
    assert idx["faults"]["drives_disabled"]


def test_a_stalled_plant_stops_the_realtime_run(tmp_path):
    cfg = RunConfig(duration=0.5, mode="realtime", period=REALTIME_PERIOD_S, telemetry_hub=None,
                    envelope={**NO_ENVELOPE, "stale_cycles": 25},  # a stall of the host must not trip the envelope first
                    faults=[parse_spec("stall:role=plant,at=0.2,for=50ms").to_dict()])
    idx = _hil_run(cfg, tmp_path)
    f = idx["faults"]
    assert f["outcome"] == "fault" and f["faults"][0]["detected_as"] in ("tpdo_missing", "tpdo_lost"), (f["faults"], f["detections"][-8:])
    # the first cycle it does not answer, give or take: counted in the run's own cycles (from the
    # cycle the injector acted in, and the one its SIGSTOP went out in, to the controller's first
    # held one), not on the wall clock of this busy machine, where the injector itself may be
    # scheduled out between the two
    row = f["faults"][0]
    assert row["cycle"] <= row["detected_cycle"] <= row["signalled_cycle"] + round(0.005 / REALTIME_PERIOD_S), row
    assert f["drives_disabled"] and f["faults"][0]["reaction_latency_s"] >= 0.045  # only once it runs again


def test_a_stalled_controller_faults_the_drives_by_their_heartbeat_consumer(tmp_path):
    cfg = RunConfig(duration=0.6, consumer_timeout_ms=200, telemetry_hub=None,
                    faults=[parse_spec("stall:role=controller,at=0.2,for=0.5").to_dict()])
    idx = _hil_run(cfg, tmp_path)
    row = idx["faults"]["faults"][0]
    assert idx["outcome"] == "fault" and row["detected_by"] == "plant" and row["detected_as"] == "heartbeat_lost"
    assert 0.1 <= row["detection_latency_s"] <= 0.2 + 0.05  # after the consumer time since the last heartbeat
    assert idx["faults"]["drives_disabled"]


@pytest.mark.parametrize("role", ["logger", "hub"])
def test_a_killed_logger_or_hub_never_stops_the_run(tmp_path, role):
    # killed 2 s into 3 s of lockstep: the logger has written chunks by then (it closes one every
    # FLUSH_EVERY_S), however fast the lockstep cycles go
    cfg = RunConfig(duration=3.0, telemetry_hub=f"tcp/127.0.0.1:{free_port()}",
                    faults=[parse_spec(f"kill:role={role},at=2.0").to_dict()])
    cycles = 15000  # the run's: 3 s at 0.2 ms
    idx = _hil_run(cfg, tmp_path)
    f = idx["faults"]
    c, p = load_record(tmp_path / "controller.rec"), load_record(tmp_path / "plant.rec")
    # every cycle, from the roles' records; else what each role recorded, to tell which lost what
    assert idx["outcome"] == "completed" and idx["cycles"] == cycles, (
        idx["outcome"], idx["cycles"], len(c), len(p), np.setdiff1d(np.arange(cycles), p["k"])[:8].tolist(),
        c["k"][c["held"] != 0][:8].tolist(), {k: v for k, v in (idx.get("plant_counts") or {}).items() if v},
        idx.get("stop"), f["detections"][-6:] if "detections" in f else None)
    assert f"{role} was killed by SIGKILL during the run" in f["telemetry_lost"]
    assert f["faults"][0]["detected_by"] == "supervisor" and f["faults"][0]["detection_latency_s"] < 0.5
    assert idx["timing"]["valid"]
    # the surviving roles lost nothing; the recording reads up to where it was cut
    assert len(c) == cycles and np.array_equal(c["k"], np.arange(cycles)) and len(p) >= cycles
    rec = read_recording(tmp_path / "recording.mcap")
    # how much of it reached the disk before the kill depends on how far the logger had got, which
    # a loaded host sets: at least one complete chunk, and no more rows than the run had
    assert f["recording"]["readable"] and 0 < rec.controller.size <= cycles
    assert np.array_equal(rec.controller["k"], np.arange(rec.controller.size))  # no gap before the cut
    assert main(["report", str(tmp_path / "recording.mcap"), "--out", str(tmp_path / "offline")]) == 0


def test_a_lockstep_run_with_faults_is_reproducible_from_its_seeds(tmp_path):
    specs = ["drop:frames=TPDO,at=0.1,for=0.1,p=0.1,seed=7", "delay:frames=TPDO,at=0.25,for=2ms,by=100us..500us,seed=3",
             "corrupt:frames=RPDO,at=0.3,for=50ms,p=0.2,seed=11", "payload_step:at=0.2,kg=10"]

    def once(name, seeds=None):
        faults = fault_list(specs)
        if seeds:
            faults = [Fault(**{**f.to_dict(), "seed": s}) for f, s in zip(faults, seeds)]
        cfg = RunConfig(duration=0.4, telemetry_hub=None, faults=[f.to_dict() for f in faults])
        idx = _hil_run(cfg, tmp_path / name)
        return idx, load_record(tmp_path / name / "cycles.rec")

    # three runs at once: each is in virtual time, so neighbours change no frame of it
    with ThreadPoolExecutor(3) as pool:
        runs = [pool.submit(once, "a"), pool.submit(once, "b"), pool.submit(once, "c", seeds=[8, 3, 11, 4])]
        (a, ca), (b, cb), (_c, cc) = (run.result() for run in runs)
    assert [r["seed"] for r in a["faults"]["faults"]] == [7, 3, 11, 4]  # recorded
    assert a["faults"]["faults"][0]["frames"] > 5 and a["faults"]["faults"][2]["frames"] > 5
    for name in ("eps_c", "cmd_x", "cmd_y", "enc_x", "enc_y", "theta_hat", "x", "y"):
        assert np.array_equal(ca[name], cb[name]), name
    assert [r["frames"] for r in a["faults"]["faults"]] == [r["frames"] for r in b["faults"]["faults"]]
    assert not np.array_equal(ca["cmd_x"], cc["cmd_x"])  # another seed, other frames lost


def test_hil_run_prints_the_fault_record_and_exits_with_the_outcome(tmp_path, capsys):
    rc = main(["run", "--duration", "0.3", "--no-telemetry", "--fault", "drive_fault:at=0.1", "--out", str(tmp_path)])
    out = capsys.readouterr()
    assert rc == 5, out.err
    assert "drive_fault at t = 0.1 s (cycle 500): detected by the controller" in out.out
    idx = json.loads((tmp_path / "indexes.json").read_text())
    assert idx["outcome"] == "fault" and idx["faults"]["grammar"] == 1


def test_the_matrix_table_names_a_failure_and_every_column():
    ok = row_of("drive_fault:at=0.3", "arc", {"outcome": "fault", "ec_rms_um": 1.0, "ec_max_um": 2.0, "faults": {
        "faults": [{"detected": True, "detected_by": "controller", "detected_as": "emcy", "detection_latency_s": 0.0,
                    "reaction_latency_s": 0.0002}], "drives_disabled": True, "drives_end": ["FAULT"],
        "recording": {"readable": True, "samples_lost": 0}}}, {"ec_rms_um": 0.9, "ec_max_um": 1.5})
    bad = row_of("busoff:at=0.3,for=1ms", "pid", {"failure": "plant exited with code 3"}, None)
    table = format_table([ok, bad])
    assert "| `drive_fault:at=0.3` | arc | fault | controller (emcy) | 0.0 | 0.2 | 1.00 (0.90) | 2.00 (1.50) | yes | 0 | reads |" in table
    assert "bench failure: plant exited with code 3" in table

"""The plant's SYNC answer in C (plant_fmu/sync_answer.py, src/sync_answer.c): realtime over
hostbus, the TPDOs go out microseconds after the SYNC, with the position the plant latches."""
import threading
import time
import types
import uuid
from dataclasses import replace

import can
import numpy as np

import hil.config
from hil.can import cia
from hil.can import schedule as cs
from hil.can.bus import open_bus
from hil.config import BusConfig, RunConfig
from plant_fmu.cia402 import MODE_CST, State
from plant_fmu.plant import Plant, _NoBus
from plant_fmu.sync_answer import SyncAnswer

RESOLUTION = 1e-7  # m per count
# the longest the C answer carries a position on: a period on a run; 1 s here, so that a test
# process preempted between arming and its SYNC does not make a case the Python path's
CARRY_US = 1_000_000


def _peer_pair():
    channel = f"answer-{uuid.uuid4().hex[:8]}"
    cfg = BusConfig(interface="hostbus", channel=channel, fd=True)
    return open_bus(cfg), open_bus(cfg)


def test_the_c_answer_carries_the_position_on_exactly_as_the_plant_does():
    """1000 random states stepped ahead to a grid time, SYNCs received 0-60 µs after it: the
    counts and latch time the C answer sends are those Plant._extrapolated gives at the SYNC's
    receive time, to the bit (no fused multiply-add, the same rounding), and the TPDO carries
    them with the statuswords and the SYNC counter echo as the profile encodes them."""
    plant_bus, master = _peer_pair()
    profile = cs.make_profile("fd", None, stamped=True)
    fake = types.SimpleNamespace(_resolution=RESOLUTION)
    rng = np.random.default_rng(7)
    try:
        answer = SyncAnswer(plant_bus, period_us=CARRY_US, max_gap_us=10 * CARRY_US, resolution=RESOLUTION)
        t0_us = int(round(time.time() * 1e6))
        answer.set_frames(profile, profile.encode_tpdo((0x1237, 0x0637), 0, 0))
        answer.set_peers()
        got = []
        for i in range(1000):
            x, y = rng.uniform(-0.2, 0.2, 2)
            vx, vy, vx0, vy0 = rng.uniform(-1.0, 1.0, 4)
            h_us = int(rng.integers(150, 400))
            due_us = int(round(time.time() * 1e6)) - t0_us - int(rng.integers(0, 60))
            out = (int(np.floor(x / RESOLUTION + 0.5)), int(np.floor(y / RESOLUTION + 0.5)), x, y, vx, vy, 0.0, 0.0)
            spec = (due_us, out, (0, 0, 0.0, 0.0, vx0, vy0, 0.0, 0.0), h_us)
            echo = cs.sync_counter(i)
            answer.arm(echo, echo, t0_us, due_us - 200, spec, None)
            master.send(can.Message(arbitration_id=cia.SYNC, data=[echo], is_extended_id=False))
            frames = answer.wait(0.0, time.time() + 0.01, time.time() + 0.5)
            assert frames and frames[0][0] == cia.SYNC and answer.answered, f"SYNC {i} not answered"
            latch_us, enc_x, enc_y, _, _, _ = answer.answer()
            assert latch_us == int(round(frames[0][2] * 1e6)) - t0_us
            want = Plant._extrapolated(fake, spec, latch_us)
            assert (enc_x, enc_y) == want[:2], f"case {i}: C {enc_x, enc_y}, Python {want[:2]}"
            tpdo = master.recv(0.5)
            got.append((profile.decode_tpdo(tpdo.arbitration_id, tpdo.data), enc_x, enc_y, latch_us, echo))
    finally:
        plant_bus.shutdown()
        master.shutdown()
    for t, enc_x, enc_y, latch_us, echo in got:
        assert t.statusword == (0x1237, 0x0637) and t.position == (enc_x, enc_y)
        assert t.stamp_us == latch_us and t.counter == echo
    assert len({g[1] for g in got}) > 900  # the cases differ


def test_a_sync_it_may_not_answer_goes_to_python_unanswered():
    """Not armed, the wrong counter, a SYNC later than a period after its grid time (ticks were
    skipped; 2 s after with a "period" of 1 s here), a newer SYNC queued behind it: no TPDO from C, the SYNC goes back to the plant."""
    plant_bus, master = _peer_pair()
    profile = cs.make_profile("fd", None, stamped=True)
    out = (0, 0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    try:
        answer = SyncAnswer(plant_bus, period_us=CARRY_US, max_gap_us=10 * CARRY_US, resolution=RESOLUTION)
        answer.set_frames(profile, profile.encode_tpdo((0x1237, 0x1237), 0, 0))
        answer.set_peers()
        t0_us = int(round(time.time() * 1e6))

        def case(arm, counters):
            now_us = int(round(time.time() * 1e6)) - t0_us
            if arm is not None:
                due_us = now_us - arm["early_us"]
                answer.arm(arm["expect"], 1, t0_us, due_us - 200, (due_us, out, out, 200), None)
            for c in counters:
                master.send(can.Message(arbitration_id=cia.SYNC, data=[c], is_extended_id=False))
            time.sleep(0.002)
            frames = answer.wait(0.0, time.time() + 0.01, time.time() + 0.5)
            return [f[1][0] for f in frames], answer.answered, master.recv(0.01)

        assert case(None, [1]) == ([1], False, None)                                # not armed
        assert case(dict(expect=1, early_us=0), [2]) == ([2], False, None)           # another counter
        assert case(dict(expect=1, early_us=2 * CARRY_US), [1]) == ([1], False, None)  # 2 s after its grid time
        assert case(dict(expect=1, early_us=0), [1, 2]) == ([1, 2], False, None)     # a newer one queued
        frames, answered, tpdo = case(dict(expect=1, early_us=0), [1])              # and one it answers
        assert frames == [1] and answered and tpdo is not None and tpdo.arbitration_id == 0x181
    finally:
        plant_bus.shutdown()
        master.shutdown()


def _operational(plant) -> None:
    """The fd drive in OPERATIONAL, Operation Enabled in CST, counting its SYNCs, stamped TPDOs."""
    node = plant.nodes[0]
    node.nmt_state = cia.OPERATIONAL
    node.values[(cia.SYNC_COUNTER_OVERFLOW_VALUE, 0)] = cs.SYNC_COUNTER_OVERFLOW
    node.stamped = True
    plant.profile = cs.make_profile("fd", None, stamped=True)
    for d in node.cia402:
        d.state, d.mode_of_operation_display = State.OPERATION_ENABLED, MODE_CST


def _replayed(cfg, seen) -> np.ndarray:
    """The frames a plant handled, at the times it received them, through a plant that steps its
    FMU in Python, with the same policy (stepping ahead unless the served plant did not, as
    when a newer SYNC was queued): its record."""
    plant = Plant(replace(cfg, out=None), bus=_NoBus())
    plant.open_scratch()
    _operational(plant)
    plant._answer = types.SimpleNamespace(steps_fmu=False)  # the policy of a plant answering in C
    skip = [False]
    plant._sync_queued = lambda: skip[0]
    try:
        for cob_id, data, ts, stepped_ahead in seen:
            skip[0] = not stepped_ahead
            plant.on_frame(cob_id, data, ts)
        return plant.record()
    finally:
        plant.close()


PHYSICS = ("k", "t", "enc_x", "enc_y", "x", "y", "vx", "vy", "force_x", "force_y", "d_x", "d_y", "torque_x", "torque_y")


def test_over_hostbus_the_plant_answers_its_syncs_in_c_with_what_it_latched(tmp_path, monkeypatch):
    """A realtime plant serving a master over hostbus (two threads; 1 ms period, so that the
    test's own loop keeps it): 600 SYNCs on a grid, each 0-150 µs late as the test's sleeps make
    it, an RPDO between them with a torque that changes every cycle. The plant answers them in C,
    with no mismatch to what its Python path latches, and each TPDO carries the position and time
    stamp the plant recorded for that SYNC (to one count: the record is the FMU stepped exactly to
    the SYNC, the TPDO the position carried on to it). The cyclic RPDOs wait in C for the SYNC
    and are handled after its TPDOs, yet each torque takes effect at the SYNC after it, as
    before. Timing tolerance: at least half the SYNCs answered and half the RPDOs held in C (a
    SYNC read more than a period after its grid time goes to Python); without the C answer none
    are, without the carrying-on the counts are tens off at 0.1 m/s, and an RPDO handled after
    its SYNC would put each torque one cycle late.

    C also steps the FMU after each answer (exactly to the SYNC, then ahead with the torque of
    the RPDO it held and the disturbance of set 3, switched on and off within the run): the
    record equals, to the bit, that of the same frames at the same times through a plant that
    steps its FMU in Python. (With C's step ahead using the torque in force instead of the held
    one, or no disturbance, the records differ.)"""
    period = 1e-3
    monkeypatch.setattr(hil.config, "SET3_ON_S", 0.2)
    monkeypatch.setattr(hil.config, "SET3_OFF_S", 0.4)
    channel = f"answer-{uuid.uuid4().hex[:8]}"
    cfg = RunConfig(profile="fd", mode="realtime", duration=1.0, period=period, out=str(tmp_path), telemetry_hub=None,
                    set=3, bus=BusConfig(interface="hostbus", channel=channel).to_dict()).validate()
    master = open_bus(BusConfig(**cfg.bus))
    plant = Plant(cfg, bus=open_bus(BusConfig(**cfg.bus)))
    n = 600
    tpdos = []
    try:
        plant.open()
        assert plant._answer is not None and plant._answer.steps_fmu
        _operational(plant)
        seen = []  # what the plant handled, and after each SYNC whether it had stepped ahead
        handle = plant.on_frame

        def on_frame(cob_id, data, ts, answered=None):
            handle(cob_id, data, ts, answered)
            seen.append((cob_id, bytes(data), ts, cob_id == cia.SYNC and plant._spec is not None))

        plant.on_frame = on_frame
        thread = threading.Thread(target=plant.serve, kwargs=dict(timeout=30), daemon=True)
        thread.start()
        def torque(j):
            return 100 + 100 * (j % 9)  # ‰, after SYNC j
        t0 = time.monotonic() + 0.05
        for k in range(n):
            while time.monotonic() < t0 + k * period:
                time.sleep(50e-6)
            master.send(can.Message(arbitration_id=cia.SYNC, data=[cs.sync_counter(k)], is_extended_id=False))
            while (msg := master.recv(0.0)) is not None:
                if msg.arbitration_id == 0x181:
                    tpdos.append(plant.profile.decode_tpdo(0x181, msg.data))
            while time.monotonic() < t0 + (k + 0.5) * period:
                time.sleep(50e-6)
            cob_id, data = plant.profile.encode_rpdo(cia.CONTROLWORD_ENABLE_OPERATION, torque(k), -torque(k))[0]
            master.send(plant.profile.message(cob_id, data))
        time.sleep(0.01)
        while (msg := master.recv(0.01)) is not None:
            if msg.arbitration_id == 0x181:
                tpdos.append(plant.profile.decode_tpdo(0x181, msg.data))
        plant.stop_requested = True
        thread.join(5)
        rows = plant.record()
    finally:
        plant.close()
        master.shutdown()
    assert plant.counts["sync_answer_mismatch"] == 0 and plant.counts["fmu_step_mismatch"] == 0, plant.counts
    assert plant.counts["syncs_answered_in_c"] >= n // 2, plant.counts
    assert plant.counts["rpdos_held_in_c"] >= n // 2, plant.counts
    assert plant.counts["fmu_stepped_in_c"] >= n // 2, plant.counts
    again = _replayed(cfg, seen)
    assert len(again) == len(rows) and set(rows["d_y"].tolist()) == {0.0, hil.config.SET3_DISTURBANCE_V}
    for name in PHYSICS:
        differ = np.flatnonzero(rows[name] != again[name])
        assert differ.size == 0, f"{name} differs from cycle {rows['k'][differ[0]]} on: {rows[name][differ[0]]!r} against {again[name][differ[0]]!r}"
    # a SYNC the plant did not get (its socket's queue full while the test's two threads shared
    # the GIL for milliseconds) leaves a gap in k; the cycles next to one are not judged
    ks = set(rows["k"].tolist())
    judged = [i for i, k in enumerate(rows["k"].tolist()) if k - 1 in ks and k - 2 in ks]
    assert len(judged) >= n // 2
    for i in judged:
        k = int(rows["k"][i])
        assert (rows["torque_x"][i], rows["torque_y"][i]) == (torque(k - 1), -torque(k - 1)), f"cycle {k}"
    by_stamp = {int(round(r["t"] * 1e6)): r for r in rows}  # the record's t is the latch time [s]
    assert len(tpdos) >= n // 2
    for t in tpdos:
        row = by_stamp[t.stamp_us]
        assert t.counter == cs.sync_counter(int(row["k"]))
        assert abs(t.position[0] - row["enc_x"]) <= 1 and abs(t.position[1] - row["enc_y"]) <= 1
    assert abs(rows["vx"][-1]) > 0.05  # it moved: carried on 100 µs at that speed is 50 counts


def test_with_an_fmi_3_fmu_c_answers_and_python_steps(tmp_path, caplog):
    """C steps FMI 2 FMUs only: with an FMI 3 one the plant says so, and C answers the SYNCs while
    the plant steps its FMU in Python."""
    cfg = RunConfig(profile="fd", mode="realtime", duration=0.01, fmi_version=3, telemetry_hub=None,
                    bus=BusConfig(interface="hostbus", channel=f"fmi3-{uuid.uuid4().hex[:8]}").to_dict()).validate()
    plant = Plant(cfg, bus=open_bus(BusConfig(**cfg.bus)))
    try:
        with caplog.at_level("INFO", logger="hil.plant"):
            plant.open()
        assert plant._fmu.fmi_version == "3.0" and plant._fmu.c_hot_path() is None
        assert plant._answer is not None and not plant._answer.steps_fmu
        assert "stepped in Python (FMI 3.0" in caplog.text
    finally:
        plant.close()


def test_without_a_c_compiler_the_plant_answers_in_python(monkeypatch, tmp_path, caplog):
    """No cc on PATH and no library in the cache: the plant says why and answers its SYNCs in
    Python, as on the other transports."""
    import plant_fmu.sync_answer as sa

    monkeypatch.setenv("HIL_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(sa.shutil, "which", lambda name: None)
    bus, peer = _peer_pair()
    try:
        cfg = RunConfig(profile="fd", mode="realtime", duration=0.01)
        with caplog.at_level("WARNING", logger="hil.plant"):
            assert sa.for_plant(bus, cfg, 200, 1_000_000, RESOLUTION) is None
        assert "answered in Python" in caplog.text and "no C compiler" in caplog.text
        monkeypatch.undo()
        monkeypatch.setenv("HIL_CACHE_DIR", str(tmp_path))
        assert sa.for_plant(bus, cfg, 200, 1_000_000, RESOLUTION) is not None  # with one: built
        assert sa.library_path().parent == tmp_path
    finally:
        bus.shutdown()
        peer.shutdown()

"""The time model of the realtime path (README, "Time model"): the plant latches at each SYNC
instant, the controller works at the real sample times, TPDOs are matched to their SYNC, the
envelope stops a run that leaves it, and the realtime verdict judges what it should."""
import struct
import time
import uuid

import can
import numpy as np
import pytest
from busrig import Rig

from controller_rt.core import ControllerCore
from controller_rt.cyclic import EnvelopeStop
from hil.can import cia
from hil.can import schedule as cs
from hil.can.bus import open_bus
from hil.config import BusConfig, RunConfig
from hil.drives import FMU_FORCE_CONSTANT, drive_to_fmu_volts
from hil.experiments.reference import run_reference
from hil.record import CONTROLLER_DTYPE, PLANT_DTYPE
from hil.rt.verdict import BUDGETS, TimingAccumulator, judge, realtime_figures
from plant_fmu.cia402 import MODE_CST, State
from plant_fmu.fmu import GantryFMU
from plant_fmu.plant import Plant


def test_the_law_differentiates_over_the_real_interval():
    core = ControllerCore("dcarc", "circle", 2e-4)
    core.step(0, 0, 0, t_ns=0)
    core.step(1, 100, -40, t_ns=300_000)  # the sample came 100 µs late
    assert core.v == pytest.approx((100 * 0.5e-6 / 3e-4, -40 * 0.5e-6 / 3e-4), rel=1e-12)
    assert core.t == pytest.approx(3e-4) and core.ref.xd == pytest.approx(0.2 * np.sin(2 * 3e-4), rel=1e-12)
    # without a time, cycle k is at k Ts (lockstep): the velocity over one nominal period
    lock = ControllerCore("dcarc", "circle", 2e-4)
    lock.step(0, 0, 0)
    lock.step(1, 100, -40)
    assert lock.v == pytest.approx((100 * 0.5e-6 / 2e-4, -40 * 0.5e-6 / 2e-4), rel=1e-12)


def _plant_ready(rig):
    plant = rig.plant
    plant.stop_requested = True
    rig.thread.join(2)
    node = plant.nodes[0]
    node.nmt_state = cia.OPERATIONAL
    node.values[(cia.SYNC_COUNTER_OVERFLOW_VALUE, 0)] = cs.SYNC_COUNTER_OVERFLOW
    node.stamped = True
    plant.profile = cs.make_profile("fd", None, stamped=True)
    return plant, node


def test_the_plant_latches_at_each_sync_instant_under_jitter(tmp_path):
    """Realtime: SYNCs 200 µs apart on average but jittered; the plant integrates each interval
    that ended with the torque in force, so the position it latches is the FMU's position at the
    latch time its TPDO states."""
    cfg = RunConfig(profile="fd", mode="realtime", duration=0.01)
    times = 1000.0 + np.cumsum([0.0, 2e-4, 3.4e-4, 0.6e-4, 2e-4, 2.9e-4, 2e-4])  # a late one, an early one
    with Rig(cfg, listen=True) as rig:
        plant, _node = _plant_ready(rig)
        for k, ts in enumerate(times):
            plant.on_sync(ts, cs.sync_counter(k))
        frames = [m for m in rig.frames() if m.arbitration_id == 0x181]
        rows = plant.record()
    assert len(frames) == len(times)
    stamps = [cs.make_profile("fd", stamped=True).decode_tpdo(0x181, m.data).stamp_us for m in frames]
    want_us = np.round((times - times[0]) * 1e6).astype(int)
    assert stamps == want_us.tolist()
    np.testing.assert_allclose(rows["t"], want_us * 1e-6, atol=1e-12)
    # the same FMU stepped by the same intervals from rest with the same (zero: not enabled)
    # torque and the drift of its initial state: positions equal at every latch
    with GantryFMU(plant.fmu_path, parameters=cfg.plant_parameter_values()) as fmu:
        expect = [fmu.read()[2]]
        for dt in np.diff(want_us) * 1e-6:
            fmu.set_inputs(0.0, 0.0, 0.0, 0.0)
            fmu.do_step(dt)
            expect.append(fmu.read()[2])
    np.testing.assert_array_equal(rows["x"], expect)


def test_a_duplicated_tpdo_is_stale_and_the_run_stays_bit_identical():
    """Every 50th TPDO reaches the controller twice; the second copy answers an earlier SYNC (its
    echoed counter says so) and is dropped, so lockstep still equals the reference bit for bit."""
    seen = {"n": 0}

    def duplicate_every_50th(msg):
        if msg.arbitration_id == 0x181:
            seen["n"] += 1
            if seen["n"] % 50 == 0:
                return (msg, msg)
        return (msg,)

    cfg = RunConfig(controller="arc", duration=0.2, profile="fd")
    with Rig(cfg, controller_faults=(None, duplicate_every_50th)) as rig:
        role = rig.run_controller()
        got = rig.cycles()
    ref = run_reference(RunConfig(controller="arc", duration=0.2))
    for field in ("enc_x", "enc_y", "cmd_x", "cmd_y", "x", "y"):
        np.testing.assert_array_equal(got[field], ref[field], err_msg=field)
    # the copy of the last cycle's TPDO comes after the last cycle: nobody reads it
    assert role.cyclic.counts["stale_tpdo"] == (cfg.cycles - 1) // 50 > 0
    assert role.master.profile.stamped


def test_without_stamps_a_plain_tpdo_layout_still_runs_equal_to_the_reference():
    """A drive that maps no counter and no time stamp (as most real drives): the master maps the
    plain TPDO, matches by receive time, and lockstep is unchanged."""
    cfg = RunConfig(controller="dcarc", duration=0.2, profile="classical", tpdo_stamp=False)
    with Rig(cfg) as rig:
        role = rig.run_controller()
        got = rig.cycles()
    ref = run_reference(RunConfig(controller="dcarc", duration=0.2))
    np.testing.assert_array_equal(got["enc_x"], ref["enc_x"])
    assert not role.master.profile.stamped and not rig.plant.nodes[0].stamped


def test_the_envelope_stops_a_run_that_leaves_it_and_disables_the_drives():
    """The paper's gains at 1 ms go into a limit cycle (hil study period); with a 50 µm contour
    limit the master quick-stops every axis in the cycle the limit is crossed."""
    limit = 50e-6
    cfg = RunConfig(controller="dcarc", duration=2.0, period=0.001, profile="fd", envelope={"contour_error_m": limit})
    with Rig(cfg, listen=True) as rig:
        with pytest.raises(EnvelopeStop, match="contour error") as exc:
            rig.run_controller()
        time.sleep(0.05)
        frames = rig.frames()
        node = rig.plant.nodes[0]
    rec = rig.role.cyclic.record()
    assert rig.role.outcome == "envelope" and rec.size == exc.value.k < cfg.cycles
    assert np.abs(rec["eps_c"]).max() <= limit  # the cycle that crossed is not recorded: it was stopped
    words = [struct.unpack("<HhHh", bytes(m.data))[::2] for m in frames if m.arbitration_id == 0x201]
    first_stop = words.index((cia.CONTROLWORD_QUICK_STOP,) * 2)
    assert words[first_stop - 1] == (cia.CONTROLWORD_ENABLE_OPERATION,) * 2  # the cycle before ran normally
    # after it only the quick stop again (with zero torque), right after each SYNC until the drive
    # confirms it: a Shutdown here would overwrite it (transition 8, the axis coasts)
    assert set(words[first_stop + 1:]) <= {(cia.CONTROLWORD_QUICK_STOP,) * 2} and words[first_stop + 1:]
    assert all(d.state is not State.OPERATION_ENABLED for d in node.cia402)


def _records(n, period_s=2e-4, skip=(), bursts_every=None):
    k = np.array([i for i in range(n) if i not in skip])
    c = np.zeros(k.size, CONTROLLER_DTYPE)
    p = np.zeros(k.size, PLANT_DTYPE)
    c["k"] = p["k"] = k
    t = k * period_s
    if bursts_every:  # a 2 ms stall, then the 10 missed SYNCs 5 µs apart (a catch-up loop)
        for start in range(bursts_every, n - 20, bursts_every):
            t[start:start + 10] = t[start + 10] - np.arange(10, 0, -1) * 5e-6
    c["sync_ns"] = (t * 1e9).astype(np.int64)
    p["t"] = t
    return c, p


def test_the_verdict_judges_skips_bursts_and_overruns():
    c, p = _records(20_000, skip=range(5000, 5005))
    fig = realtime_figures(c, p, 2e-4)
    assert fig["skipped_ticks"] == 5 and abs(fig["grid_drift_ppm"]) < 1e-6  # a skip is not drift
    assert fig["plant_period_jitter_p99_us"] <= 0.05  # the first bin of the 0.05 µs histogram
    assert fig["plant_lateness_p99_us"] == 0.0  # a skipped tick is not a late one
    assert judge(fig) == (True, [])
    c, p = _records(20_000, skip=range(5000, 5010))  # 2.2 ms without a SYNC
    valid, reasons = judge(realtime_figures(c, p, 2e-4))
    assert not valid and reasons[0].startswith("longest stall 2.20 ms")
    c, p = _records(20_000, bursts_every=500)  # the plant sees the bursts the loop itself hides
    fig = realtime_figures(c, p, 2e-4)
    assert fig["plant_period_jitter_p99_us"] > 150 and fig["skipped_ticks"] == 0
    assert 500 < fig["plant_lateness_p99_us"] < 2000  # the bursts (2 % of the SYNCs) went out 0.2-2 ms late
    c, p = _records(20_000)
    p["t"] *= 1.14  # a loop that never catches up: 14 % slower than its grid (as a catch-up loop
    fig = realtime_figures(c, p, 2e-4)  # did in a slow hour); its lateness leaves the histogram
    assert fig["grid_drift_ppm"] > 100_000 and fig["plant_lateness_p99_us"] >= 100_000
    c, p = _records(20_000)
    c["compute_ns"][::5] = 300_000  # a loop whose own work takes 300 µs in every 5th cycle
    assert realtime_figures(c, p, 2e-4)["compute_p90_us"] >= 300
    c, p = _records(20_000)
    c["overrun"][::5] = 1
    valid, reasons = judge(realtime_figures(c, p, 2e-4))
    assert not valid and any(r.startswith("overruns: 4000 of 20000") for r in reasons)
    valid, reasons = judge(realtime_figures(*_records(20_000), 2e-4), outcome="envelope", lost_samples=3)
    assert not valid and len(reasons) == 2
    # the plant stalled: 10 held cycles in a row (2.2 ms from one fresh sample to the next) make
    # the run invalid though the loop kept its period and held only 0.05 % of its cycles; 9 do not
    for held, ok in ((range(7000, 7010), False), (range(7000, 7009), True)):
        c, p = _records(20_000)
        c["held"][held] = 1
        fig = realtime_figures(c, p, 2e-4)
        assert fig["longest_stall_s"] < 2.1e-4
        valid, reasons = judge(fig)
        assert valid is ok, reasons
        assert ok or reasons == ["longest time without a fresh sample 2.20 ms (11 periods), budget 2.00 ms"]
    # across the chunks the logger adds (a gap that spans two chunks is one gap)
    acc = TimingAccumulator(2e-4)
    c, p = _records(20_000)
    c["held"][9995:10006] = 1
    acc.add(c[:10_000], p[:10_000]).add(c[10_000:], p[10_000:])
    assert acc.figures()["longest_without_sample_s"] == 12 * 2e-4
    assert set(BUDGETS) >= {"overrun_fraction", "skipped_fraction", "held_fraction", "longest_stall_s"}


def test_ticks_skipped_inside_a_stall_beyond_its_budget_are_judged_with_the_stall():
    """A 12.2 ms stall skips 60 ticks, more than the skipped-ticks budget (0.5 % of 10,000): the
    run is invalid by that stall, and its ticks do not fail that budget a second time. The same
    number of ticks skipped one at a time (each gap within the stall budget) do fail it, and so do
    55 single skips beside the stall."""
    n = 10_000
    stall = range(5000, 5060)
    fig = realtime_figures(*_records(n, skip=stall), 2e-4)
    assert fig["skipped_ticks"] == 60 == fig["skipped_in_stalls"]
    valid, reasons = judge(fig)
    assert not valid and reasons == ["longest stall 12.20 ms, budget 2.00 ms",
                                     "longest time without a fresh sample 12.20 ms (61 periods), budget 2.00 ms"]
    spread = [2000 + 3 * i for i in range(60)]  # 0.4 ms gaps: no stall
    fig = realtime_figures(*_records(n, skip=spread), 2e-4)
    assert fig["skipped_in_stalls"] == 0
    assert judge(fig)[1] == ["skipped ticks: 60 of 10000 cycles (0.60 %), budget 0.50 %"]
    fig = realtime_figures(*_records(n, skip=[*stall, *spread[:55]]), 2e-4)
    assert fig["skipped_ticks"] == 115 and fig["skipped_in_stalls"] == 60
    assert judge(fig)[1][0] == ("skipped ticks: 55 of 10000 cycles (0.55 %), budget 0.50 % "
                                "(and 60 inside stalls beyond the stall budget)")


def test_the_figures_split_a_cycle_into_its_parts():
    """Each part's percentiles come from its own field (held cycles excluded on the controller's
    side); a record without the fields (schema 2) still gives the other figures."""
    c, p = _records(10_000)
    p["sync_read_ns"], p["sync_to_tpdo_ns"] = 5_000, 25_000
    c["tpdo_in_ns"], c["tpdo_read_ns"] = 40_000, 90_000
    c["held"][::10] = 1
    c["tpdo_read_ns"][::10] = 0  # what a held cycle records
    fig = realtime_figures(c, p, 2e-4)
    got = {k: round(fig[f"{k}_p50_us"]) for k in ("plant_sync_read", "plant_sync_to_tpdo", "tpdo_in", "tpdo_read")}
    assert got == {"plant_sync_read": 5, "plant_sync_to_tpdo": 25, "tpdo_in": 40, "tpdo_read": 90}
    assert round(fig["tpdo_read_p99_us"]) == 90  # the held cycles' zeros are not in it
    old_c = c[[n for n in c.dtype.names if n not in ("tpdo_in_ns", "tpdo_read_ns")]]
    old_p = p[[n for n in p.dtype.names if n not in ("sync_read_ns", "sync_to_tpdo_ns")]]
    old = realtime_figures(old_c, old_p, 2e-4)
    assert "tpdo_in_p50_us" not in old and old["cycles"] == 10_000


def test_the_stall_budget_is_two_periods_where_that_is_longer_than_2_ms():
    """At 10 ms every SYNC gap is 10 ms: that is the period, not a stall; 25 ms is one."""
    c, p = _records(300, period_s=0.01)
    assert judge(realtime_figures(c, p, 0.01)) == (True, [])
    c, p = _records(300, period_s=0.01, skip=(100, 101))
    valid, reasons = judge(realtime_figures(c, p, 0.01))
    assert not valid and any(r.startswith("longest stall 30.00 ms, budget 20.00 ms") for r in reasons)


def test_a_plant_behind_the_grid_answers_only_the_newest_sync(tmp_path):
    """Realtime over a transport of processes (hostbus): three SYNCs wait in the plant's socket
    when it reads the first. It answers only the third (the master holds on the older two, and
    answering them would keep the plant behind); each SYNC still moves the physics and gets its
    row, and the two overtaken ones are counted, with no TPDO time (-1)."""
    channel = f"overtake-{uuid.uuid4().hex[:8]}"
    cfg = RunConfig(profile="fd", mode="realtime", duration=0.01, out=str(tmp_path), telemetry_hub=None,
                    bus=BusConfig(interface="hostbus", channel=channel).to_dict()).validate()
    master = open_bus(BusConfig(**cfg.bus))
    plant = Plant(cfg, bus=open_bus(BusConfig(**cfg.bus)))
    try:
        plant.open()
        node = plant.nodes[0]
        node.nmt_state = cia.OPERATIONAL
        node.values[(cia.SYNC_COUNTER_OVERFLOW_VALUE, 0)] = cs.SYNC_COUNTER_OVERFLOW
        node.stamped = True
        plant.profile = cs.make_profile("fd", None, stamped=True)
        while master.recv(0.05) is not None:  # the boot-up message
            pass
        for k in range(3):
            master.send(can.Message(arbitration_id=cia.SYNC, data=[cs.sync_counter(k)], is_extended_id=False))
        with pytest.raises(TimeoutError):
            plant.serve(timeout=0.05)
        tpdos = []
        while (msg := master.recv(0.05)) is not None:
            if msg.arbitration_id == 0x181:
                tpdos.append(plant.profile.decode_tpdo(0x181, msg.data))
        rows = plant.record()
    finally:
        plant.close()
        master.shutdown()
    assert [t.counter for t in tpdos] == [cs.sync_counter(2)]
    assert plant.counts["syncs_overtaken"] == 2
    assert rows["k"].tolist() == [0, 1, 2] and rows["sync_to_tpdo_ns"].tolist()[:2] == [-1, -1]
    assert rows["sync_to_tpdo_ns"][2] > 0 and rows["t"][2] > rows["t"][0]


def test_a_stall_longer_than_the_sync_counter_wraps_keeps_the_plant_on_the_grid(tmp_path):
    """The SYNC counter wraps every 240 SYNCs (48 ms at 0.2 ms). After a 51.4 ms stall of the
    master (seen on this VM) the counter alone says 16 SYNCs were missed; the time since the last
    SYNC says 256, and the plant's cycle index follows the grid, so its rows still join the
    controller's on k."""
    cfg = RunConfig(profile="fd", mode="realtime", duration=0.01)
    with Rig(cfg) as rig:
        plant, _node = _plant_ready(rig)
        for k in (0, 1, 258, 259):
            plant.on_sync(1000.0 + k * 2e-4 + 3e-6 * (k % 2), cs.sync_counter(k))
        rows = plant.record()
    assert rows["k"].tolist() == [0, 1, 258, 259] and plant.counts["syncs_missed"] == 256


def test_stepped_ahead_the_plant_still_latches_the_position_at_each_sync_instant():
    """Realtime: after each SYNC the plant steps the FMU ahead to the grid's time of the next one
    (its earliest), so that the physics leaves the SYNC-to-TPDO path. SYNCs come 0-40 µs after
    their grid time, the gantry under full torque for 1 s: the TPDO's counts, carried on
    from the grid's time, are within one count of the FMU's at the latch time, and the recorded
    state is the FMU's at that time, as one step per interval gives it (to 1 nm). After ticks
    the master skipped (two every 700, and 249 at once: a 50 ms stall), the plant steps to the
    SYNC exactly instead of carrying the position on that far."""
    cfg = RunConfig(profile="fd", mode="realtime", duration=0.01)
    late_us = np.array([0, 25, 40, 3, 0, 31, 12, 40, 7, 19] * 500)
    ks = np.array([k for k in range(late_us.size) if k % 700 not in (1, 2) and not 2000 < k < 2250])
    # SYNCs in the future: the plant steps ahead only while the next SYNC is not yet due
    times = time.time() + 60.0 + ks * 2e-4 + late_us[ks] * 1e-6
    torque = 1000  # ‰ of rated, both axes
    with Rig(cfg, listen=True) as rig:
        plant, node = _plant_ready(rig)
        for d in node.cia402:
            d.state, d.mode_of_operation_display = State.OPERATION_ENABLED, MODE_CST
        node.target_torque = [torque, -torque]
        for k, ts in zip(ks, times):
            plant.on_sync(ts, cs.sync_counter(int(k)))
        frames = [m for m in rig.frames() if m.arbitration_id == 0x181]
        rows = plant.record()
    assert rows["k"].tolist() == ks.tolist()
    fd = cs.make_profile("fd", stamped=True)
    sent = np.array([fd.decode_tpdo(0x181, m.data).position for m in frames])
    stamps_us = np.array([round(t * 1e6) for t in times]) - round(times[0] * 1e6)  # as the plant
    with GantryFMU(plant.fmu_path, parameters=cfg.plant_parameter_values()) as fmu:
        exact = [fmu.read()]
        fc = cfg.plant_parameter_values().get("force_constant", FMU_FORCE_CONSTANT)
        volts = [drive_to_fmu_volts(a, fc)(torque) for a in plant.sim_drives.axes]  # the drive's power stage
        for dt in np.diff(stamps_us) * 1e-6:  # the torque in force from SYNC 0 on
            fmu.set_inputs(volts[0], -volts[1], 0.0, 0.0)
            fmu.do_step(dt)
            exact.append(fmu.read())
    exact = np.array(exact)
    assert abs(exact[-1, 4]) > 0.02  # 40 µs late: 0.8 µm further, 1.6 counts
    assert np.abs(sent - exact[:, :2]).max() <= 1
    assert np.mean(sent == exact[:, :2]) > 0.99
    # two steps per interval (ahead, then on to the SYNC) instead of one: the solver's rounding
    np.testing.assert_allclose(rows["x"], exact[:, 2], rtol=0, atol=1e-9)  # 1 nm: 1/500 of a count
    np.testing.assert_allclose(rows["vy"], exact[:, 5], rtol=0, atol=1e-9)

"""Recovery is a property of the cyclic paths, tested: after a stall of either role both are back in
step within a few periods, a plant that wakes behind answers only the newest SYNC at the cost of
one, and the cold start is in step by its tenth SYNC.

What "in step" means here: a fresh TPDO every cycle (no held command). A stalled controller skips
the ticks it slept through and sends the next SYNC on the grid; the plant's physics went on
meanwhile (the drives apply the torque in force), so it answers at once. A stalled plant must
integrate the gap before it can answer (its FMU is the machine's physics, and the torque in force
acted all along): it is back in step within 3 periods of the end of that integration, which its
own record times (the answer's SYNC-to-TPDO less its read lateness).
"""
from __future__ import annotations

import json
import math
import os
import uuid

import numpy as np
import pytest
from busrig import NO_ENVELOPE

from controller_rt.native import first_deadline, tick_after_sync_ns
from hil.can import cia
from hil.can import schedule as cs
from hil.can.bus import open_bus
from hil.config import BusConfig, RunConfig
from hil.errors import RunError
from hil.experiments import run as hilrun
from hil.faults import parse_spec
from hil.record import load_record
from plant_fmu.native import LEAD_NS, lead_after, node_config
from plant_fmu.plant import Plant

PERIOD = 2e-4
IN_STEP_PERIODS = 3  # the bound: back in step within 3 periods of SIGCONT

needs_root = pytest.mark.skipif(os.geteuid() != 0, reason="SCHED_FIFO needs root (make test runs as root in CI)")


def realtime_run(out, duration: float, faults=(), **kw) -> dict:
    cfg = RunConfig(duration=duration, mode="realtime", rt_priority=80, controller_cpu=1, plant_cpu=0,
                    telemetry_hub=None, envelope=NO_ENVELOPE, faults=[parse_spec(f).to_dict() for f in faults], **kw)
    cfg, busload = hilrun.prepare(cfg, BusConfig(), None)
    try:
        return hilrun.run(cfg, out, busload)
    except RunError:  # an invalid run still writes its figures
        return json.loads((out / "indexes.json").read_text())


@needs_root
@pytest.mark.timing
@pytest.mark.parametrize("role,ms", [("controller", 5), ("controller", 50), ("plant", 5), ("plant", 50)])
def test_both_roles_are_back_in_step_within_3_periods_of_a_stall(tmp_path, role, ms):
    idx = realtime_run(tmp_path, 2.0, [f"stall:role={role},at=1.0,for={ms}ms"])
    fault = idx["faults"]["faults"][0]
    print({k: fault.get(k) for k in ("cycle", "resumed_cycle", "plant_woke_cycle", "plant_catch_up_s",
                                     "in_step_after_periods")}, idx["timing"].get("invalid_reasons"))
    assert fault["injected"] and fault["resumed_cycle"] is not None
    # the verdict names the stall: the controller's own SYNC gap, or the plant's silence
    named = "longest stall" if role == "controller" else "longest time without a fresh sample"
    assert any(r.startswith(named) for r in idx["timing"]["invalid_reasons"]), idx["timing"]["invalid_reasons"]
    catch_up = fault.get("plant_catch_up_s") or 0.0
    if role == "plant":
        assert catch_up > 0  # the record shows the integration of the gap
    bound = IN_STEP_PERIODS + math.ceil(catch_up / PERIOD)
    assert fault["in_step_after_periods"] is not None and fault["in_step_after_periods"] <= bound, fault

    # the same from the records, by this test's own reading: from the wake-up on, the held cycles
    # are the recovery's, with no cascade after it
    c = load_record(tmp_path / "controller.rec")
    k, held = c["k"].astype(np.int64), c["held"].astype(bool)
    start = fault.get("plant_woke_cycle", fault["resumed_cycle"])
    assert held[(k >= start) & (k < start + bound + 50)].sum() <= bound + 2
    # no cascade: after the bound, at most one held cycle in ten, the VM's own floor (a host stall
    # of a few hundred µs holds a cycle now and then); a backlog would hold them all
    assert held[(k >= start + bound) & (k < start + bound + 10)].sum() <= 1


def test_a_wake_with_50_syncs_queued_costs_at_most_twice_one_with_1(tmp_path):
    """Whatever is queued, the plant answers the newest SYNC only, and the older ones' rows are
    written after its TPDO: the time from reading the batch to the TPDO out does not grow with
    the queue. The SYNCs of each batch come as a burst, so that every wake-up has the same
    simulated time to step (integrating elapsed time is physics, not the queue's cost)."""
    channel = f"queue-{uuid.uuid4().hex[:8]}"
    cfg = RunConfig(profile="fd", mode="realtime", duration=0.01, out=str(tmp_path), telemetry_hub=None,
                    bus=BusConfig(interface="hostbus", channel=channel).to_dict()).validate()
    master = open_bus(BusConfig(**cfg.bus))  # a receiver for the TPDOs: each answer is a real send
    plant = Plant(cfg, bus=open_bus(BusConfig(**cfg.bus)))
    try:
        plant.open()
        node = plant.nodes[0]
        node.nmt_state = cia.OPERATIONAL
        node.values[(cia.SYNC_COUNTER_OVERFLOW_VALUE, 0)] = cs.SYNC_COUNTER_OVERFLOW
        loop = plant.native_loop
        assert loop is not None, "the plant's cyclic path in C did not build"
        loop.set_nodes([node_config(n, plant.profile) for n in plant.nodes])
        outputs = (0, 0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        ratios = []
        for _ in range(3):  # interleaved rounds: a slow moment of the host hits both sides
            one = np.median(loop.wake_cost(outputs, 1, 300))
            fifty = np.median(loop.wake_cost(outputs, 50, 300))
            ratios.append(fifty / one)
            print(f"one SYNC queued {one / 1e3:.2f} µs, fifty {fifty / 1e3:.2f} µs: {fifty / one:.2f}x")
        counts = loop.counts()
    finally:
        plant.close()
        master.shutdown()
    assert counts["syncs_overtaken"] == 3 * 300 * 49  # every older SYNC was recorded as skipped
    assert min(ratios) <= 2.0, ratios


def test_the_realtime_plant_wakes_as_early_as_its_timers_are_late():
    """The plant wakes before a SYNC is due by its timers' usual lateness (their 75th
    percentile), so that the SYNC finds it polling in most cycles: never by less than the
    configured lead, nor by more than a quarter period, and a stall moves it by one step."""
    rng = np.random.default_rng(1)
    assert lead_after([1e-6] * 2000) == LEAD_NS  # punctual timers: the configured lead
    # late by 0-40 µs, uniformly: the 75th percentile is 30 µs (the mean, 20, would be too early)
    assert 28_000 <= lead_after(rng.uniform(0, 40e-6, 4000)) <= 32_000
    steady = [30e-6] * 2000
    assert abs(lead_after([*steady, 0.02]) - lead_after(steady)) <= 500  # a 20 ms stall: one step
    assert lead_after([1e-3] * 2000) == 50_000  # at 0.2 ms: a quarter period at most
    assert lead_after([1e-3] * 2000, period_s=1e-3) == 250_000


@needs_root
@pytest.mark.timing
def test_the_cold_start_is_in_step_by_the_10th_sync(tmp_path):
    idx = realtime_run(tmp_path, 0.5)
    c = load_record(tmp_path / "controller.rec")
    k, held = c["k"].astype(np.int64), c["held"].astype(bool)
    first = int(k[0])
    print("held in the first 20 cycles:", k[:20][held[:20]].tolist(), idx["timing"].get("invalid_reasons"))
    assert not held[(k >= first + 9) & (k < first + 20)].any()


@pytest.mark.parametrize("period_ns", [200_000, 500_000, 1_000_000])
def test_the_grid_puts_the_kernel_tick_just_after_a_sync(period_ns):
    """The first deadline is one to two periods ahead, on the phase that puts the tick (at
    multiples of its period on CLOCK_MONOTONIC) half a period after a SYNC."""
    rng = np.random.default_rng(1)
    assert tick_after_sync_ns(period_ns) == period_ns // 2
    for now in [0, 1, period_ns - 1, period_ns, *rng.integers(10**12, 10**14, 200).tolist()]:
        t0 = first_deadline(now, period_ns)
        assert period_ns <= t0 - now < 2 * period_ns, (now, t0)
        assert (t0 + period_ns // 2) % period_ns == 0, (now, t0)
        assert first_deadline(now, period_ns, -1) == now + period_ns  # any phase: as before


@pytest.fixture(scope="module")
def second_of_realtime(tmp_path_factory):
    if os.geteuid() != 0:
        pytest.skip("SCHED_FIFO needs root (make test runs as root in CI)")
    out = tmp_path_factory.mktemp("realtime")
    return out, realtime_run(out, 1.0)


@pytest.mark.timing
def test_a_realtime_run_sends_its_syncs_on_that_phase(second_of_realtime):
    out, _idx = second_of_realtime
    c = load_record(out / "controller.rec")
    period = round(PERIOD * 1e9)
    # how long after its grid's deadline each SYNC went out: the wake-up's lateness and the send
    after = (c["sync_ns"].astype(np.int64) + tick_after_sync_ns(period)) % period
    print(f"SYNC after its deadline on the tick's phase: p50 {np.median(after) / 1e3:.1f} µs")
    assert np.median(after) < 15_000


@pytest.mark.timing
def test_the_plant_polls_before_most_syncs_and_says_so(second_of_realtime):
    """The plant's lead follows its timer's lateness (its 75th percentile): most SYNCs find its loop
    polling, and the done report counts those that came while it still slept."""
    _out, idx = second_of_realtime
    loop = idx["loops"]["plant"]
    syncs = idx["cycles"]
    print({k: loop.get(k) for k in ("lead_us", "syncs_at_wake", "poll_share", "cpu_share")}, "of", syncs)
    assert 0 <= loop["syncs_at_wake"] <= 0.5 * syncs
    assert 0 < loop["poll_share"] < loop["cpu_share"]


def test_the_master_keeps_the_rows_its_loop_pushed_after_python_last_looked(tmp_path):
    """The controller's loop in C may end while its Python side is busy with the last rows it
    took (here a publisher that takes 0.5 s the first time, during which a short lockstep run is
    over): what the loop pushed meanwhile still reaches the record, every cycle of it."""
    import threading
    import time

    from controller_rt.controller import ControllerRole
    from controller_rt.native import NativeMaster

    channel = f"drain-{uuid.uuid4().hex[:8]}"
    cfg = RunConfig(profile="fd", mode="lockstep", duration=1.0, out=str(tmp_path), telemetry_hub=None,
                    bus=BusConfig(interface="hostbus", channel=channel).to_dict()).validate()
    plant = Plant(cfg, bus=open_bus(BusConfig(**cfg.bus)))
    plant.exit_on_stop = True
    plant.open()
    serve = threading.Thread(target=plant.serve, kwargs=dict(timeout=60), daemon=True)
    serve.start()
    slow_once = []

    def slow_publisher(rows):
        if not slow_once:
            slow_once.append(rows.size)
            time.sleep(0.5)

    role = ControllerRole(cfg, bus=open_bus(BusConfig(**cfg.bus)), close_bus=True)
    try:
        assert isinstance(role.cyclic, NativeMaster), "the controller's cyclic path in C did not build"

        def enabled():
            role.cyclic.publish_rows = slow_publisher

        role.run(on_enabled=enabled)
    finally:
        serve.join(10)
        plant.close()
    rows = role.cyclic.record()
    assert slow_once and slow_once[0] < cfg.cycles  # the run was still going when it was slow
    assert rows.size == cfg.cycles and np.array_equal(rows["k"], np.arange(cfg.cycles))
    assert load_record(tmp_path / "controller.rec").size == cfg.cycles

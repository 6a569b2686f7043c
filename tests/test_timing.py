"""Timing-jitter tests of the 0.2 ms real-time loop (marker `timing`).

A realtime run of 10,000 cycles at 0.2 ms over the bus `hil run` chooses here (the host transport
where the kernel has no CAN), with the plant and the logger running, the controller at
SCHED_FIFO 80 on CPU 1 and the plant at 79 on CPU 0, in the in-period loop (the command from
SYNC k's sample goes out before SYNC k+1).

What is checked, and by whom:
- the SYNC period as the plant observes it, from its receive timestamps (an observer that does
  not read the loop's clock): the median |period - 0.2 ms| over consecutive cycles, and the p99;
- the grid's drift: the plant's latch times t_k against k Ts (a skipped tick is not drift);
- the SYNC -> RPDO latency's p90, against 1.5 Ts: the quiet VM gives 170-200 µs, and a noisy
  hour of the shared host (overruns, RPDOs after the next SYNC, of 4-20 % of the cycles: the
  verdict's budget is 1 %) still 180-230 µs, while a loop late by 250 µs in every 5th cycle
  gives ~390 µs (overruns themselves do not separate the two: both reach 20 %);
- held commands (no fresh TPDO by the deadline) and skipped ticks, as fractions of the cycles;
- no telemetry sample lost.
The bounds are looser than the realtime verdict's budgets (hil.rt.verdict), which the benchmark
`hil bench --fidelity` holds the loop to, so that a noisy shared 2-core VM does not make them
flaky; they still fail, by far, each of the deliberately broken loops below:
- the naive loop (`--clock naive`: time.sleep(Ts)): its grid drifts by tens of percent;
- a loop with 20 % overruns (every 5th cycle 250 µs slower);
- a loop that catches up after 2 ms stalls by sending the missed SYNCs in a burst
  (`--clock catchup`): the plant sees SYNCs microseconds apart.
Calibrated on 2026-12-16 on this 2-core VM: see the README's timing section for the figures.
"""
import os

import pytest

from hil.config import BusConfig, RunConfig
from hil.errors import RunError
from hil.experiments import run as hilrun

pytestmark = [pytest.mark.timing,
              pytest.mark.skipif(os.geteuid() != 0, reason="SCHED_FIFO (and a namespace, where used) need root")]

CYCLES = 10_000
JITTER_P50_US = 5.0     # the plant's median |period - Ts|
JITTER_P99_US = 100.0   # a catch-up burst puts SYNCs ~190 µs early in 2 % of the periods
DRIFT_PPM = 50.0        # the naive loop drifts by ~800,000 ppm
SYNC_TO_RPDO_P90_US = 300.0  # 1.5 Ts
HELD_FRACTION = 0.05  # measured 1.7-3.4 % on the noisy VM; a plant that cannot keep up: most cycles
SKIPPED_FRACTION = 0.01


def realtime_run(tmp_path, port: int, **kw) -> dict:
    # a 5 ms stall of the shared VM (25 cycles without a TPDO) would end the run in the envelope's
    # fault stop; the statistics below judge the loop over all its cycles instead
    cfg = RunConfig(duration=CYCLES * 2e-4, mode="realtime", rt_priority=80, controller_cpu=1, plant_cpu=0,
                    telemetry_hub=f"tcp/127.0.0.1:{port}", envelope={"stale_cycles": 2500}, **kw)
    cfg, busload = hilrun.prepare(cfg, BusConfig(), None)
    try:
        return hilrun.run(cfg, tmp_path, busload)
    except RunError:  # a broken loop may end in a protective stop; its figures are still written
        import json

        return json.loads((tmp_path / "indexes.json").read_text())


def failed_checks(idx: dict) -> list[str]:
    t = idx["timing"]
    span = t["cycles"] + t["skipped_ticks"]
    out = []
    if t["plant_period_jitter_p50_us"] > JITTER_P50_US:
        out.append(f"plant-observed median |jitter| {t['plant_period_jitter_p50_us']:.1f} µs")
    if t["plant_period_jitter_p99_us"] > JITTER_P99_US:
        out.append(f"plant-observed p99 |jitter| {t['plant_period_jitter_p99_us']:.1f} µs")
    if abs(t["grid_drift_ppm"]) > DRIFT_PPM:
        out.append(f"grid drift {t['grid_drift_ppm']:.0f} ppm")
    p90 = t.get("sync_to_rpdo_p90_us")
    if p90 is None or p90 > SYNC_TO_RPDO_P90_US:
        out.append(f"SYNC->RPDO p90 {p90} µs")
    for key, bound in (("held", HELD_FRACTION), ("skipped_ticks", SKIPPED_FRACTION)):
        if t[key] > bound * span:
            out.append(f"{key} {t[key]} of {span}")
    if idx["lost_samples"]["total"]:
        out.append(f"lost samples {idx['lost_samples']['total']}")
    return out


def test_the_realtime_loop_holds_its_period(tmp_path):
    """The good loop gets a second run when the first fails: the shared host has noisy bursts
    (on 2026-12-16 20:40-21:50 UTC most 0.2 ms runs on this VM held 10-55 % of their cycles),
    while each broken loop below fails the checks on its one run, by far."""
    failed = []
    for attempt in range(2):
        idx = realtime_run(tmp_path / f"run{attempt}", 17661 + 10 * attempt)
        t = idx["timing"]
        print({k: v for k, v in t.items() if not isinstance(v, list)})
        span = t["cycles"] + t["skipped_ticks"]
        failed = failed_checks(idx) + ([] if span >= CYCLES - 1 else [f"the grid ended at {span} of {CYCLES}"])
        if not failed:
            break
    assert failed == []


def test_a_naive_sleep_loop_fails_the_same_checks(tmp_path):
    idx = realtime_run(tmp_path, 17662, clock="naive")
    failed = failed_checks(idx)
    print(failed)
    assert any(f.startswith("grid drift") for f in failed), failed


def test_a_loop_with_20_percent_overruns_fails_them(tmp_path):
    idx = realtime_run(tmp_path, 17664, slow_every=5, slow_us=250)
    failed = failed_checks(idx)
    print(failed)
    assert any(f.startswith("SYNC->RPDO p90") for f in failed), failed


def test_a_loop_that_catches_up_in_bursts_fails_them(tmp_path):
    idx = realtime_run(tmp_path, 17665, clock="catchup", slow_every=500, slow_us=2000)
    failed = failed_checks(idx)
    print(failed)
    assert any(f.startswith("plant-observed p99") for f in failed), failed


def test_ten_seconds_of_realtime_telemetry_lose_no_sample(tmp_path):
    # What the loop does with the gantry is not what this test is about: a stall of the shared VM
    # (25 cycles without a TPDO: the envelope's fault stop) or a loop so late that DCARC's contour
    # error passes the envelope's 1 mm (2026-12-16 21:20 UTC: 2.3 mm at cycle 4281, with 57 % of
    # the cycles held) must not end the run: the envelope here allows 5 cm.
    cfg = RunConfig(duration=10.0, mode="realtime", rt_priority=80, controller_cpu=1, plant_cpu=0,
                    telemetry_hub="tcp/127.0.0.1:17663",
                    envelope={"stale_cycles": 2500, "contour_error_m": 0.05, "following_error_m": 0.05})
    cfg, busload = hilrun.prepare(cfg, BusConfig(), None)
    idx = hilrun.run(cfg, tmp_path, busload)
    samples = idx["recording"]["samples"]
    t = idx["timing"]
    # every sample a role published reached the recording: one per served tick for the controller,
    # one per SYNC the plant received
    assert samples["controller"] == t["cycles"] and t["cycles"] + t["skipped_ticks"] >= 49_999
    assert samples["plant"] >= 0.99 * samples["controller"]
    assert idx["lost_samples"] == {"controller": 0, "plant": 0, "total": 0}

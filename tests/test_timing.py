"""Timing-jitter tests of the 0.2 ms real-time loop (marker `timing`).

A realtime run of 10,000 cycles at 0.2 ms over the bus `hil run` chooses here (the host transport
where the kernel has no CAN), with the plant and the logger running, the controller at
SCHED_FIFO 80 on CPU 1 and the plant at 79 on CPU 0, in the in-period loop (the command from
SYNC k's sample goes out before SYNC k+1).

These tests judge the loop, not the machine it shares. What is checked, and by whom:
- the grid's drift: the plant's latch times t_k (its kernel receive timestamps, an observer that
  does not read the loop's clock) against k Ts (a skipped tick is not drift);
- the SYNC lateness on the grid, as the plant sees it: how much later than the median SYNC the
  latest 1 % came. A loop that skips a tick it missed never sends a SYNC more than a period
  late; one that catches up in a burst sends ten of them up to 2 ms late after each stall;
- overruns of the loop's own making: its work from the sample to the RPDO out (law, envelope,
  codec, send) must fit a period in 90 % of the cycles;
- skipped ticks, as a fraction of the grid, and that the grid ran to its end.
Held commands, overruns as a whole and the period's jitter are printed, not bounded: they
measure the bench on the host of the moment as much as the loop. CI on 2026-12-17 held 50-59 %
of the cycles with a plant-observed median jitter of 44-46 µs, and this VM on 2026-12-18
12:00-12:15 UTC 40-100 % (jitter 35-82 µs, the plant reading its SYNCs 35-170 µs late), while
on quiet hours it holds 1.7-3.4 % (jitter under 5 µs). The realtime verdict (hil.rt.verdict)
holds every run to its budgets for those, and `hil bench --fidelity` quotes them.
The bounds still fail, by far, each of the deliberately broken loops below:
- the naive loop (`--clock naive`: time.sleep(Ts)): its grid drifts by tens of percent;
- a loop with 20 % overruns (every 5th cycle 250 µs slower): its own work p90 over 250 µs;
- a loop that catches up after 2 ms stalls by sending the missed SYNCs in a burst
  (`--clock catchup`): the latest 1 % of its SYNCs 1.4-1.7 ms late.
Calibrated on this 2-core VM: the figures are in the README's "The timing tests".
"""
import os

import pytest
from busrig import NO_ENVELOPE

from hil.config import BusConfig, RunConfig
from hil.errors import RunError
from hil.experiments import run as hilrun
from hil.record import load_record

pytestmark = [pytest.mark.timing,
              pytest.mark.skipif(os.geteuid() != 0, reason="SCHED_FIFO (and a namespace, where used) need root")]

CYCLES = 10_000
# calibration, this VM, 2026-12-18 12:00-12:15 UTC (a noisy host: 40-73 % of the cycles held):
DRIFT_PPM = 50.0           # good runs -17...+6 ppm; the naive loop 434,000-464,000 ppm
LATENESS_P99_US = 300.0    # 1.5 Ts: good runs 78-146 µs; the catch-up loop 1375-1670 µs
COMPUTE_P90_US = 200.0     # Ts: good runs 63-77 µs (28-104 µs in cut-short runs); the slow loop 278-317 µs
SKIPPED_FRACTION = 0.10    # good runs 0.9-1.7 % (5.7 % once); ticks served more than a period late are skipped
PRINTED = ("held", "overruns", "plant_period_jitter_p50_us", "plant_period_jitter_p99_us", "wake_p50_us",
           "plant_sync_read_p50_us", "tpdo_read_p50_us", "sync_to_rpdo_p90_us")


# What the loop does with the gantry is not what these tests are about: a 5 ms stall of the shared
# VM (25 cycles without a TPDO) would end a run in the envelope's fault stop, and a slow phase of
# the host a run that holds most of its commands (2026-12-18 12:00 UTC on this VM: 40-100 % held)
# in the envelope's stop for the runaway that follows (contour error, speed, position limits,
# within 0.1-0.8 s). The statistics judge the loop over all its cycles instead (NO_ENVELOPE).


def realtime_run(tmp_path, port: int, **kw) -> dict:
    cfg = RunConfig(duration=CYCLES * 2e-4, mode="realtime", rt_priority=80, controller_cpu=1, plant_cpu=0,
                    telemetry_hub=f"tcp/127.0.0.1:{port}", envelope=NO_ENVELOPE, **kw)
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
    if abs(t["grid_drift_ppm"]) > DRIFT_PPM:
        out.append(f"grid drift {t['grid_drift_ppm']:.0f} ppm")
    if t["plant_lateness_p99_us"] > LATENESS_P99_US:
        out.append(f"plant-observed SYNC lateness p99 {t['plant_lateness_p99_us']:.1f} µs beyond the median")
    if t["compute_p90_us"] > COMPUTE_P90_US:
        out.append(f"the loop's own work p90 {t['compute_p90_us']:.1f} µs")
    if t["skipped_ticks"] > SKIPPED_FRACTION * span:
        out.append(f"skipped_ticks {t['skipped_ticks']} of {span}")
    if span < CYCLES - 1:
        out.append(f"the grid ended at {span} of {CYCLES}")
    print({k: t.get(k) for k in PRINTED}, "verdict:", "valid" if t.get("valid") else t.get("invalid_reasons"))
    return out


def test_the_realtime_loop_holds_its_period(tmp_path):
    idx = realtime_run(tmp_path, 17661)
    assert failed_checks(idx) == []


def test_a_naive_sleep_loop_fails_the_same_checks(tmp_path):
    idx = realtime_run(tmp_path, 17662, clock="naive")
    failed = failed_checks(idx)
    print(failed)
    assert any(f.startswith("grid drift") for f in failed), failed


def test_a_loop_with_20_percent_overruns_fails_them(tmp_path):
    idx = realtime_run(tmp_path, 17664, slow_every=5, slow_us=250)
    failed = failed_checks(idx)
    print(failed)
    assert any(f.startswith("the loop's own work") for f in failed), failed


def test_a_loop_that_catches_up_in_bursts_fails_them(tmp_path):
    idx = realtime_run(tmp_path, 17665, clock="catchup", slow_every=500, slow_us=2000)
    failed = failed_checks(idx)
    print(failed)
    assert any(f.startswith("plant-observed SYNC lateness") for f in failed), failed


def test_ten_seconds_of_realtime_telemetry_lose_no_sample(tmp_path):
    cfg = RunConfig(duration=10.0, mode="realtime", rt_priority=80, controller_cpu=1, plant_cpu=0,
                    telemetry_hub="tcp/127.0.0.1:17663", envelope=NO_ENVELOPE)
    cfg, busload = hilrun.prepare(cfg, BusConfig(), None)
    idx = hilrun.run(cfg, tmp_path, busload)
    samples = idx["recording"]["samples"]
    c, p = load_record(tmp_path / "controller.rec"), load_record(tmp_path / "plant.rec")
    print(samples, "controller rows", c.size, "plant rows", p.size, "merged", idx["recording"]["merged_cycles"])
    # every sample a role recorded reached the recording: one per served tick for the controller,
    # one per SYNC the plant received (in a slow hour the plant misses some: 251 of 49,214 in a
    # run of .ci/run on this VM, 2026-12-18, so fewer cycles have both roles' samples)
    assert samples["controller"] == c.size and samples["plant"] == p.size
    assert int(c["k"][-1]) - int(c["k"][0]) + 1 >= 49_999  # the grid ran its ten seconds
    assert idx["lost_samples"] == {"controller": 0, "plant": 0, "total": 0}

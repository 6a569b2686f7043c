"""Unit tests of the real-time set-up, the loop clocks and the timing statistics.

Not timing-sensitive: the clocks are driven by a fake clock, except one short real run that only
prints its figures and checks the mean period (which the deadline arithmetic fixes whatever the
machine's load). The statistical jitter tests live elsewhere.
"""
import ctypes
import errno
import gc
import logging
import os

import numpy as np
import pytest

from hil.errors import TimingError
from hil.rt import setup as rt
from hil.rt import timing as timing
from hil.rt.clock import DeadlineClock, NaiveClock
from hil.rt.setup import SetupStep, format_setup

P = 200_000  # 200 µs in ns
STEP_NAMES = ["sched_fifo", "mlockall", "affinity", "timer_slack", "gc", "cpu_latency"]


class FakeClock:
    """A monotonic clock in integer ns: every read advances it by `read_ns`, every sleep(s) by
    s plus `sleep_extra_ns` (the overshoot of a real sleep)."""

    def __init__(self, t=1_000_000_000, read_ns=100, sleep_extra_ns=0):
        self.t = t
        self.read_ns = read_ns
        self.sleep_extra_ns = sleep_extra_ns
        self.sleeps = 0

    def clock(self):
        t = self.t
        self.t += self.read_ns
        return t

    def sleep(self, s):
        self.sleeps += 1
        self.t += round(s * 1e9) + self.sleep_extra_ns


# -- setup_realtime -----------------------------------------------------------------------------

@pytest.fixture
def restore_rt():
    yield
    rt.restore()
    gc.enable()


def test_setup_one_step_per_feature_never_raises(restore_rt):
    steps = rt.setup_realtime(priority=10, cpu=0, lock_memory=True, freeze_gc=True)
    assert [s.name for s in steps] == STEP_NAMES
    assert all(isinstance(s, SetupStep) and isinstance(s.detail, str) for s in steps)
    gc_step = steps[4]
    assert gc_step.ok and not gc.isenabled()
    rt.restore()
    assert gc.isenabled()
    print()
    print(format_setup(steps))


def test_setup_not_requested_steps():
    steps = rt.setup_realtime(priority=None, cpu=None, lock_memory=False, freeze_gc=False, cpu_latency_us=None)
    try:
        assert [s.name for s in steps] == STEP_NAMES
        by = {s.name: s for s in steps}
        for name in ("sched_fifo", "mlockall", "affinity", "gc", "cpu_latency"):
            assert by[name].ok and by[name].detail.startswith("not requested")
        assert gc.isenabled()
    finally:
        rt.restore()


def test_setup_refused_steps_warn(monkeypatch, caplog, restore_rt):
    def refuse(*a, **k):
        raise PermissionError(errno.EPERM, "Operation not permitted")

    class FakeLibc:
        def mlockall(self, flags):
            ctypes.set_errno(errno.ENOMEM)
            return -1

        def prctl(self, option, *args):
            ctypes.set_errno(errno.EINVAL)
            return -1

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    monkeypatch.setattr(os, "sched_setaffinity", refuse)
    monkeypatch.setattr(rt, "_libc", lambda: FakeLibc())
    monkeypatch.setattr(rt, "CPU_DMA_LATENCY", "/nonexistent/cpu_dma_latency")
    with caplog.at_level(logging.WARNING, logger="hil.realtime"):
        steps = rt.setup_realtime(priority=80, cpu=1)
    assert [s.name for s in steps] == STEP_NAMES
    by = {s.name: s for s in steps}
    for name in ("sched_fifo", "mlockall", "affinity", "timer_slack", "cpu_latency"):
        assert not by[name].ok, name
    assert "PermissionError" in by["sched_fifo"].detail
    assert "ENOMEM" in by["mlockall"].detail
    assert "EINVAL" in by["timer_slack"].detail
    assert by["gc"].ok
    assert "FileNotFoundError" in by["cpu_latency"].detail and "halt" in by["cpu_latency"].detail
    warned = [r for r in caplog.records if r.name == "hil.realtime" and r.levelno == logging.WARNING]
    assert len(warned) == 5
    report = format_setup(steps)
    assert "5 of 6 steps REFUSED" in report and report.count("[WARN]") == 5


def fds_open_on(path) -> list[int]:
    """This process's file descriptors open on `path`."""
    fds = []
    for fd in os.listdir("/proc/self/fd"):
        try:
            if os.readlink(f"/proc/self/fd/{fd}") == str(path):
                fds.append(int(fd))
        except OSError:  # the descriptor listdir itself used, closed by now
            pass
    return fds


def test_setup_holds_the_cpu_latency_until_restore(monkeypatch, tmp_path, restore_rt):
    """The PM QoS request is the value written to the file, held while it stays open: 0 as an
    int32, the file open until restore() and closed then."""
    qos = tmp_path / "cpu_dma_latency"
    qos.write_bytes(b"")
    monkeypatch.setattr(rt, "CPU_DMA_LATENCY", str(qos))
    steps = rt.setup_realtime(priority=None, freeze_gc=False)
    by = {s.name: s for s in steps}
    assert by["cpu_latency"].ok and "0 µs held" in by["cpu_latency"].detail
    assert qos.read_bytes() == (0).to_bytes(4, "little")
    assert len(fds_open_on(qos)) == 1
    rt.restore()
    assert fds_open_on(qos) == []


@pytest.mark.parametrize("kernel_has_onfault", [True, False])
def test_memory_is_locked_as_touched_where_the_kernel_can(monkeypatch, restore_rt, kernel_has_onfault):
    """mlockall asks for MCL_ONFAULT (a role's untouched mappings stay out of RAM); a kernel
    that refuses the flag (EINVAL) gets the whole lock instead, and the step says which."""
    calls = []

    class Libc:
        def mlockall(self, flags):
            calls.append(flags)
            if flags & rt.MCL_ONFAULT and not kernel_has_onfault:
                ctypes.set_errno(errno.EINVAL)
                return -1
            return 0

        def munlockall(self):
            return 0

        def prctl(self, option, *args):
            return 0

    monkeypatch.setattr(rt, "_libc", lambda: Libc())
    steps = rt.setup_realtime(priority=None, cpu=None, freeze_gc=False, cpu_latency_us=None)
    step = {s.name: s for s in steps}["mlockall"]
    whole = rt.MCL_CURRENT | rt.MCL_FUTURE
    assert step.ok
    if kernel_has_onfault:
        assert calls == [whole | rt.MCL_ONFAULT] and step.detail == "MCL_CURRENT|MCL_FUTURE|MCL_ONFAULT"
    else:
        assert calls == [whole | rt.MCL_ONFAULT, whole] and step.detail == "MCL_CURRENT|MCL_FUTURE"


def test_setup_libc_missing(monkeypatch, restore_rt):
    def boom():
        raise OSError("no libc")

    monkeypatch.setattr(rt, "_libc", boom)
    steps = rt.setup_realtime(priority=None, freeze_gc=False)
    by = {s.name: s for s in steps}
    assert not by["mlockall"].ok and not by["timer_slack"].ok
    assert "no libc" in by["mlockall"].detail


def test_realtime_context_manager_restores_gc():
    assert gc.isenabled()
    with rt.realtime(priority=None, lock_memory=False) as steps:
        assert len(steps) == 6
        assert not gc.isenabled()
    assert gc.isenabled()


# -- DeadlineClock ------------------------------------------------------------------------------

def test_deadlines_exact_on_grid_10000_ticks():
    fc = FakeClock(read_ns=137, sleep_extra_ns=23_000)
    c = DeadlineClock(200e-6, clock_ns=fc.clock, sleep=fc.sleep)
    t0 = c.start(t0_ns=5_000_000_017)
    deadlines = []
    lat = []
    for _ in range(10_000):
        deadlines.append(c.deadline_ns)
        lat.append(c.wait())
    d = np.array(deadlines, dtype=np.int64)
    assert d.dtype == np.int64 and isinstance(deadlines[0], int)
    assert np.array_equal(d, t0 + np.arange(10_000, dtype=np.int64) * P)
    assert c.k == 10_000 and c.deadline_ns == t0 + 10_000 * P
    assert c.overruns == 0 and c.skipped == 0
    assert min(lat) >= 0 and max(lat) < 1_000  # slept to 30 µs before, then spun in 137 ns reads
    assert fc.sleeps == 10_000


def test_deadline_clock_default_start_is_one_period_ahead():
    fc = FakeClock(t=10_000, read_ns=0)
    c = DeadlineClock(200e-6, clock_ns=fc.clock, sleep=fc.sleep)
    assert c.start() == 10_000 + P
    with pytest.raises(RuntimeError):
        DeadlineClock(1e-3).wait()


def test_overrun_skips_ahead_on_grid_exact_jump():
    fc = FakeClock(read_ns=0)  # a frozen clock: spin_ns=0 so wait() never spins on it
    c = DeadlineClock(200e-6, spin_ns=0, clock_ns=fc.clock, sleep=fc.sleep)
    t0 = c.start(t0_ns=fc.t + P)
    for _ in range(3):
        assert c.wait() == 0  # exact fake clock: wakes right on the deadline
    assert c.served_k == 2 and fc.t == t0 + 2 * P
    fc.t += 5 * P  # the work of tick 2 took exactly 5 periods: now == deadline of tick 7
    lateness = c.wait()
    assert c.overruns == 1 and c.skipped == 4  # ticks 3..6 never served
    assert c.served_k == 7 and lateness == 0
    assert c.k == 8 and c.deadline_ns == t0 + 8 * P
    assert c.wait() == 0 and c.served_k == 8 and c.overruns == 1  # back to normal


def test_overrun_skips_ahead_on_grid_jump_past_deadline():
    fc = FakeClock(read_ns=100)
    c = DeadlineClock(200e-6, clock_ns=fc.clock, sleep=fc.sleep)
    t0 = c.start(t0_ns=fc.t + P)
    c.wait()
    assert c.served_k == 0
    fc.t += 5 * P  # now a little past tick 5's deadline: tick 5 is in the past too
    lateness = c.wait()
    assert c.overruns == 1 and c.skipped == 5  # ticks 1..5
    assert c.served_k == 6 and 0 <= lateness < 1_000
    assert c.deadline_ns == t0 + 7 * P and (c.deadline_ns - t0) % P == 0


def test_late_by_less_than_a_period_is_served_not_skipped():
    fc = FakeClock(read_ns=0)  # a frozen clock: spin_ns=0 so wait() never spins on it
    c = DeadlineClock(200e-6, spin_ns=0, clock_ns=fc.clock, sleep=fc.sleep)
    t0 = c.start(t0_ns=fc.t + P)
    c.wait()
    fc.t += P + 150_000  # tick 1 passed 150 µs ago
    assert c.wait() == 150_000
    assert c.served_k == 1 and c.overruns == 0 and c.skipped == 0
    assert c.deadline_ns == t0 + 2 * P


def test_naive_clock_drifts_deadline_clock_does_not():
    n = 2_000
    fn = FakeClock(read_ns=100, sleep_extra_ns=50_000)  # each sleep(period) takes period + 50 µs
    naive = NaiveClock(200e-6, clock_ns=fn.clock, sleep=fn.sleep)
    naive.start()
    lat_n = np.array([lat for _, lat in naive.ticks(n)], dtype=np.float64)

    fd = FakeClock(read_ns=100, sleep_extra_ns=25_000)
    dc = DeadlineClock(200e-6, clock_ns=fd.clock, sleep=fd.sleep)
    dc.start()
    lat_d = np.array([lat for _, lat in dc.ticks(n)], dtype=np.float64)

    # naive: lateness grows linearly, ~50 µs per tick
    slope, _ = np.polyfit(np.arange(n), lat_n, 1)
    assert 49_000 < slope < 51_000
    assert lat_n[0] < 60_000 and lat_n[-1] > 90_000_000  # ~100 ms behind after 2000 ticks
    assert naive.overruns == 0  # it does not even know
    # deadline clock: bounded (a 25 µs overshoot is inside the 30 µs spin margin)
    assert lat_d.max() < 1_000 and dc.overruns == 0


def test_ticks_generator_indices_and_skips():
    fc = FakeClock(read_ns=0)  # a frozen clock: spin_ns=0 so wait() never spins on it
    c = DeadlineClock(200e-6, spin_ns=0, clock_ns=fc.clock, sleep=fc.sleep)
    c.start(t0_ns=fc.t + P)
    seen = []
    for k, _lat in c.ticks(20):
        seen.append(k)
        if k == 4:
            fc.t += 3 * P  # overrun during tick 4 -> tick 7 next, 5 and 6 skipped
    assert seen == [0, 1, 2, 3, 4, *range(7, 20)]
    assert c.skipped == 2 and c.overruns == 1 and c.k == 20


def test_ticks_starts_clock_and_continues():
    fc = FakeClock(read_ns=10)
    c = NaiveClock(200e-6, clock_ns=fc.clock, sleep=fc.sleep)
    assert [k for k, _ in c.ticks(3)] == [0, 1, 2]
    assert [k for k, _ in c.ticks(2)] == [3, 4]


# -- timing_summary -----------------------------------------------------------------------------

def test_timing_summary_alternating_periods():
    periods = np.tile([190_000, 210_000], 500)
    sync = np.concatenate([[0], np.cumsum(periods)])
    wake = np.arange(1001) * 1000  # 0 .. 1000 µs
    s = timing.timing_summary(sync, wake, 200e-6, compute_ns=np.full(1001, 7_000),
                              deadline_misses=3, overruns=1)
    assert set(s) == {"cycles", "period_mean_us", "period_std_us", "jitter_p50_us",
                      "jitter_p99_us", "jitter_p999_us", "jitter_max_us", "wake_p50_us",
                      "wake_p99_us", "wake_max_us", "deadline_misses", "overruns",
                      "compute_p99_us"}
    assert s["cycles"] == 1001
    assert s["period_mean_us"] == pytest.approx(200.0)
    assert s["period_std_us"] == pytest.approx(10.0)
    for k in ("jitter_p50_us", "jitter_p99_us", "jitter_p999_us", "jitter_max_us"):
        assert s[k] == pytest.approx(10.0)
    assert s["wake_p50_us"] == pytest.approx(500.0)
    assert s["wake_p99_us"] == pytest.approx(990.0)
    assert s["wake_max_us"] == pytest.approx(1000.0)
    assert s["compute_p99_us"] == pytest.approx(7.0)
    assert s["deadline_misses"] == 3 and s["overruns"] == 1


def test_timing_summary_linear_percentiles_and_no_compute():
    # periods 200, 201, ..., 299 µs: jitter 0..99 µs -> linear p50 = 49.5, p99 = 98.01
    periods = 200_000 + np.arange(100) * 1000
    sync = np.concatenate([[0], np.cumsum(periods)])
    s = timing.timing_summary(sync, [0, 1000], 200e-6)
    assert s["jitter_p50_us"] == pytest.approx(49.5)
    assert s["jitter_p99_us"] == pytest.approx(98.01)
    assert s["jitter_max_us"] == pytest.approx(99.0)
    assert s["compute_p99_us"] is None
    assert s["wake_p50_us"] == pytest.approx(0.5)


def test_histogram_helper():
    edges, counts = timing.histogram([1, 2, 2, 3], bins=[0, 1.5, 2.5, 3.5])
    assert list(counts) == [1, 2, 1] and len(edges) == 4


# -- cyclictest ---------------------------------------------------------------------------------

# `cyclictest -m -p 80 -i 200 -l 300 -h 40 -q` captured on the dev VM (zero buckets 0..10 and
# 26/29/31..39 trimmed where the parser must cope with gaps).
CYCLICTEST_SAMPLE = """\
# /dev/cpu_dma_latency set to 0us
# Histogram
000000 000000
000010 000000
000011 000001
000012 000037
000013 000082
000014 000020
000015 000012
000016 000035
000017 000012
000018 000008
000019 000012
000020 000007
000021 000014
000022 000017
000023 000012
000024 000012
000025 000008
000026 000000
000027 000003
000028 000004
000029 000000
000030 000002
000039 000000
# Total: 000000298
# Min Latencies: 00011
# Avg Latencies: 00016
# Max Latencies: 00060
# Histogram Overflows: 00002
# Histogram Overflow at cycle number:
# Thread 0: 00031 00268
"""


def test_parse_cyclictest_histogram():
    r = timing.parse_cyclictest_histogram(CYCLICTEST_SAMPLE)
    assert r["count"] == 300 and r["overflows"] == 2 and r["threads"] == 1
    assert r["histmax_us"] == 40
    assert r["p50_us"] == 15.0  # 150th of 300: cumulative 140 at 14 µs, 152 at 15 µs
    assert r["p99_us"] == 30.0  # 297th: cumulative 296 at 28 µs, 298 at 30 µs
    assert r["p999_us"] == 40.0 and r["censored"] == ["p999_us"]  # 300th is an overflow
    assert r["max_us"] == 60.0 and r["min_us"] == 11.0 and r["avg_us"] == 16.0


def test_parse_cyclictest_two_threads():
    text = "000000 000001 000002\n000001 000003 000000\n" \
           "# Min Latencies: 00000 00000\n# Avg Latencies: 00001 00000\n" \
           "# Max Latencies: 00001 00000\n# Histogram Overflows: 00000 00000\n"
    r = timing.parse_cyclictest_histogram(text)
    assert r["threads"] == 2 and r["count"] == 6 and r["p50_us"] == 0.0 and r["max_us"] == 1.0


def test_parse_cyclictest_counts_the_wake_ups_late_by_a_stall():
    r = timing.parse_cyclictest_histogram(CYCLICTEST_SAMPLE, at_least_us=28)
    assert r["at_least"] == 4 + 2 + 2          # buckets 28 and 30, and the two overflows (45, 60 µs)
    assert timing.parse_cyclictest_histogram(CYCLICTEST_SAMPLE, at_least_us=31)["at_least"] == 2
    assert r["thread_max_us"] == [60.0]
    with pytest.raises(TimingError, match="ends at 40"):    # the overflows may lie below 1000 µs
        timing.parse_cyclictest_histogram(CYCLICTEST_SAMPLE, at_least_us=1000)


def test_parse_cyclictest_rejects_garbage():
    with pytest.raises(TimingError):
        timing.parse_cyclictest_histogram("# nothing here\n")


def test_wake_percentiles_like_for_like_and_ratios():
    # rebuild the sample's histogram as nanosecond latencies and push them through our path
    r = timing.parse_cyclictest_histogram(CYCLICTEST_SAMPLE)
    counts = {11: 1, 12: 37, 13: 82, 14: 20, 15: 12, 16: 35, 17: 12, 18: 8, 19: 12, 20: 7,
              21: 14, 22: 17, 23: 12, 24: 12, 25: 8, 27: 3, 28: 4, 30: 2}
    wake = [us * 1000 + 999 for us, c in counts.items() for _ in range(c)] + [45_000, 60_000]
    ours = timing.wake_percentiles(wake, histmax_us=40)
    for k in ("p50_us", "p99_us", "p999_us", "count", "overflows"):
        assert ours[k] == r[k], k
    assert ours["max_us"] == 60.0
    assert timing.wake_percentiles(wake)["p999_us"] == 60.0  # no histogram limit: not censored
    q = timing.ratios(ours, r)
    assert q["p50_us"] == 1.0 and q["p99_us"] == 1.0 and q["max_us"] == 1.0
    assert timing.ratios({"p50_us": 3.0}, {"p50_us": 0.0})["p50_us"] is None


def test_run_cyclictest_missing(monkeypatch):
    monkeypatch.setattr(timing.shutil, "which", lambda name: None)
    with pytest.raises(timing.CyclictestMissing, match="apt-get install rt-tests"):
        timing.run_cyclictest(loops=10)


# -- one short real run -------------------------------------------------------------------------

def test_real_deadline_clock_2000_ticks():
    """Reports the figures of a real 2,000-tick run at 200 µs and checks only sanity.

    The mean period is the least-squares slope of the wake times over the tick index: with
    absolute deadlines it is the nominal period whatever the load (lateness does not accumulate,
    and one late tick barely moves a fitted slope). Nothing else is asserted: the machine is
    shared and noisy.
    """
    c = DeadlineClock(200e-6)
    c.start()
    ks, wakes, lats = [], [], []
    for k, lat in c.ticks(2_000):
        ks.append(k)
        wakes.append(c.last_wake_ns)
        lats.append(lat)
    ks = np.array(ks)
    wakes = np.array(wakes, dtype=np.int64)
    slope_ns = np.polyfit(ks, (wakes - wakes[0]).astype(np.float64), 1)[0]
    s = timing.timing_summary(wakes, lats, 200e-6, overruns=c.overruns)
    w = timing.wake_percentiles(lats)
    print(f"\nDeadlineClock 2000 ticks @200 µs (no SCHED_FIFO, noisy shared VM): "
          f"fitted period {slope_ns / 1e3:.3f} µs, mean period {s['period_mean_us']:.3f} µs, "
          f"wake p50 {s['wake_p50_us']:.1f} p99 {s['wake_p99_us']:.1f} "
          f"p99.9 {w['p999_us']:.0f} max {s['wake_max_us']:.1f} µs, "
          f"overruns {c.overruns} skipped {c.skipped}")
    # every tick was served once, in order; a tick is missing only where an overrun skipped it
    assert ks.tolist() == sorted(set(ks.tolist())) and ks[-1] < 2_000
    assert ks[-1] + 1 - len(ks) <= c.skipped  # every tick not served was skipped (some past the end)
    assert abs(slope_ns - 200_000) < 0.01 * 200_000


def test_the_timing_histograms_keep_percentiles_within_a_bin_of_1_percent():
    from hil.rt.verdict import Hist

    rng = np.random.default_rng(7)
    x = np.concatenate((rng.gamma(2.0, 30.0, 100_000), rng.uniform(500, 50_000, 1000)))  # µs, with stalls
    h = Hist(0.1, 100_000.0)
    for chunk in np.array_split(x, 7):
        h.add(chunk)
    for q in (50, 90, 99, 99.9, 100):
        exact = float(np.percentile(x, q, method="inverted_cdf"))
        assert exact <= h.percentile(q) <= max(exact * 1.01, exact + 0.1) + 1e-9, (q, exact, h.percentile(q))
    assert h.n == x.size and h.max == x.max()
    signed = Hist(0.5, 1000.0, signed=True)
    signed.add(np.array([-2000.0, -3.2, 0.0, 4.1, 2000.0]))
    assert signed.percentile(1) == -995.0  # below the range: the first bin, 5 µs wide beyond 500 µs
    assert signed.percentile(50) == 0.5 and signed.percentile(100) == signed.top == 1000.0


# Each code of the verdict's reasons with figures, and its message as the verdict wrote it before
# the codes (the text indexes.json, report.md and the fidelity tables keep).
REASON_MESSAGES = [
    ("ENDED", {"outcome": "fault"}, "the run ended with outcome 'fault'"),
    ("NO_CYCLES", {}, "no cycle was recorded"),
    ("OVERRUNS", {"count": 161, "cycles": 15000, "budget": 0.01},
     "overruns: 161 of 15000 cycles (1.07 %), budget 1.00 %"),
    ("SKIPPED_TICKS", {"count": 80, "cycles": 10000, "budget": 0.005},
     "skipped ticks: 80 of 10000 cycles (0.80 %), budget 0.50 %"),
    ("HELD", {"count": 347, "cycles": 10000, "budget": 0.01},
     "held commands (no fresh TPDO by the deadline): 347 of 10000 cycles (3.47 %), budget 1.00 %"),
    ("LATE_RPDO", {"count": 123, "cycles": 10000, "budget": 0.01},
     "late RPDOs at the drives: 123 of 10000 cycles (1.23 %), budget 1.00 %"),
    ("STALL", {"stall_s": 2.4e-3, "budget_s": 2e-3}, "longest stall 2.40 ms, budget 2.00 ms"),
    ("NO_SAMPLE", {"longest_s": 3.6e-3, "periods": 18, "budget_s": 2e-3},
     "longest time without a fresh sample 3.60 ms (18 periods), budget 2.00 ms"),
    ("GRID_DRIFT", {"ppm": -12.34, "budget_ppm": 10.0}, "SYNC grid drift -12.3 ppm, budget 10 ppm"),
    ("LOST_TELEMETRY", {"samples": 3},
     "3 telemetry samples lost: the indexes come from an incomplete recording"),
    ("STOPPED", {"message": "outcome envelope at cycle 177: safety envelope: contour error"},
     "outcome envelope at cycle 177: safety envelope: contour error"),
    ("COMMUNICATION_LOSS", {"message": "outcome fault at cycle 8750: no fresh TPDO for 26 cycles in a row"},
     "outcome fault at cycle 8750: no fresh TPDO for 26 cycles in a row"),
    ("FAILED", {"message": "plant exited with code 1"}, "plant exited with code 1"),
]


@pytest.mark.parametrize("code,figures,message", REASON_MESSAGES, ids=[c for c, _, _ in REASON_MESSAGES])
def test_each_reason_code_makes_the_message_the_verdict_always_wrote(code, figures, message):
    from hil.rt.verdict import InvalidReason, Reason
    assert InvalidReason(Reason[code], figures).message == message


def test_every_reason_code_has_its_message_tested():
    from hil.rt.verdict import Reason
    assert sorted(c for c, _, _ in REASON_MESSAGES) == sorted(r.name for r in Reason)


def test_the_verdict_gives_its_codes_in_the_order_of_its_messages():
    """Crafted records that break every budget: the verdict in indexes.json's `timing` lists the
    codes' names in the order of the messages, with the figures each message is made from."""
    import json

    from hil.record import CONTROLLER_DTYPE, PLANT_DTYPE
    from hil.rt.verdict import InvalidReason, Reason, judge, realtime_figures
    from hil.telemetry.report import timing_verdict

    n, ts = 20_000, 2e-4
    k = np.array([i for i in range(n) if not 5000 <= i < 5010])  # ten SYNCs missing: a stall
    c, p = np.zeros(k.size, CONTROLLER_DTYPE), np.zeros(k.size, PLANT_DTYPE)
    c["k"] = p["k"] = k
    c["sync_ns"] = (k * ts * 1e9).astype(np.int64)
    p["t"] = k * ts * (1 + 20e-6)       # the plant sees the grid drift
    c["overrun"][::80] = 1               # 250 overruns
    c["held"][::50] = 1                  # 400 held commands ...
    c["held"][9001:9013] = 1             # ... and 12 more after one of them: 14 periods without a fresh sample
    p["rpdo_late"][::64] = 1             # 313 late RPDOs
    figures = realtime_figures(c, p, ts)
    t = timing_verdict(figures, "realtime", "envelope", 3)
    assert t["invalid_codes"] == ["ENDED", "OVERRUNS", "HELD", "LATE_RPDO", "STALL", "NO_SAMPLE", "GRID_DRIFT",
                                  "LOST_TELEMETRY"]
    assert t["invalid_reasons"] == [
        "the run ended with outcome 'envelope'",
        "overruns: 250 of 20000 cycles (1.25 %), budget 1.00 %",
        "held commands (no fresh TPDO by the deadline): 412 of 20000 cycles (2.06 %), budget 1.00 %",
        "late RPDOs at the drives: 313 of 20000 cycles (1.57 %), budget 1.00 %",
        "longest stall 2.20 ms, budget 2.00 ms",
        "longest time without a fresh sample 2.80 ms (14 periods), budget 2.00 ms",
        "SYNC grid drift 20.0 ppm, budget 10 ppm",
        "3 telemetry samples lost: the indexes come from an incomplete recording"]
    assert t["invalid_reasons"] == judge(figures, "envelope", 3)[1]
    assert not t["valid"]
    # each message is made from its code and figures, and the whole verdict is JSON-ready
    assert [InvalidReason(Reason[code], f).message for code, f in zip(t["invalid_codes"], t["invalid_figures"])] \
        == t["invalid_reasons"]
    assert json.loads(json.dumps(t))["invalid_codes"] == t["invalid_codes"]
    # a run without a cycle, and one that kept every budget
    empty = timing_verdict({"cycles": 0}, "realtime", "completed", 0)
    assert (empty["valid"], empty["invalid_codes"], empty["invalid_reasons"]) == (False, ["NO_CYCLES"],
                                                                                  ["no cycle was recorded"])
    c["overrun"], c["held"], p["rpdo_late"], p["t"] = 0, 0, 0, k * ts
    clean = timing_verdict(realtime_figures(c[:4000], p[:4000], ts), "realtime", "completed", 0)
    assert (clean["valid"], clean["invalid_codes"], clean["invalid_reasons"]) == (True, [], [])

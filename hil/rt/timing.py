"""Timing statistics of the real-time loop, and the kernel's own baseline (rt-tests cyclictest).

Pure numpy; the only I/O is `run_cyclictest`, which runs the external program.

Two kinds of percentile live here:
- `timing_summary` uses numpy's default "linear" interpolation on the raw nanosecond data.
- `wake_percentiles` / `parse_cyclictest_histogram` compute the *same* discrete statistic on both
  sides for a like-for-like comparison with cyclictest: latencies truncated to whole µs (as
  cyclictest buckets them) and the inverted-CDF percentile (smallest bucket whose cumulative
  count reaches q * total), from a per-µs histogram.
"""
from __future__ import annotations

import math
import re
import shutil
import subprocess

import numpy as np

from hil.errors import TimingError

PERCENTILES = {"p50_us": 50.0, "p99_us": 99.0, "p999_us": 99.9}


def _pct(a: np.ndarray, q: float) -> float:
    return float(np.percentile(a, q, method="linear"))


def timing_summary(sync_times_ns, wake_ns, period_s: float, compute_ns=None,
                   deadline_misses: int = 0, overruns: int = 0) -> dict:
    """Summarise one run of the loop.

    Arguments:
      sync_times_ns  timestamps [ns] of each SYNC, in order (send times on the master, or receive
                     times on a slave); their consecutive differences are the actual periods
      wake_ns        lateness [ns] of each wake-up versus its deadline (``DeadlineClock.wait()``)
      period_s       nominal period [s]
      compute_ns     optional per-cycle compute times [ns]
      deadline_misses, overruns  counters passed through unchanged

    Returned keys (µs values are floats; percentiles use numpy's "linear" method; a statistic
    over an empty array is None):
      cycles           number of SYNC timestamps (``len(sync_times_ns)``)
      period_mean_us   mean of the consecutive SYNC periods
      period_std_us    population standard deviation (ddof=0) of those periods
      jitter_p50_us    median of |period - nominal period|
      jitter_p99_us    99th percentile of the same
      jitter_p999_us   99.9th percentile of the same
      jitter_max_us    largest |period - nominal period|
      wake_p50_us      median wake lateness
      wake_p99_us      99th percentile of the wake lateness
      wake_max_us      largest wake lateness
      deadline_misses  as passed in
      overruns         as passed in
      compute_p99_us   99th percentile of compute_ns, or None if compute_ns is not given
    """
    sync = np.asarray(sync_times_ns, dtype=np.int64)
    wake = np.asarray(wake_ns, dtype=np.float64) / 1e3
    nominal_us = period_s * 1e6
    periods = np.diff(sync).astype(np.float64) / 1e3
    jitter = np.abs(periods - nominal_us)
    have_p = periods.size > 0
    have_w = wake.size > 0
    compute_p99 = None
    if compute_ns is not None:
        c = np.asarray(compute_ns, dtype=np.float64) / 1e3
        compute_p99 = _pct(c, 99) if c.size else None
    return {
        "cycles": int(sync.size),
        "period_mean_us": float(periods.mean()) if have_p else None,
        "period_std_us": float(periods.std()) if have_p else None,
        "jitter_p50_us": _pct(jitter, 50) if have_p else None,
        "jitter_p99_us": _pct(jitter, 99) if have_p else None,
        "jitter_p999_us": _pct(jitter, 99.9) if have_p else None,
        "jitter_max_us": float(jitter.max()) if have_p else None,
        "wake_p50_us": _pct(wake, 50) if have_w else None,
        "wake_p99_us": _pct(wake, 99) if have_w else None,
        "wake_max_us": float(wake.max()) if have_w else None,
        "deadline_misses": int(deadline_misses),
        "overruns": int(overruns),
        "compute_p99_us": compute_p99,
    }


def histogram(values_us, bins=100) -> tuple[np.ndarray, np.ndarray]:
    """``(edges, counts)`` of ``values_us`` (``bins``: a count or the edges), for plotting."""
    v = np.asarray(values_us, dtype=np.float64)
    counts, edges = np.histogram(v, bins=bins)
    return edges, counts


# -- like-for-like with cyclictest ------------------------------------------------------------

def histogram_percentiles(counts, overflows: int = 0, max_us: float | None = None,
                          avg_us: float | None = None, min_us: float | None = None) -> dict:
    """Percentiles from a per-µs latency histogram (``counts[i]`` = samples in [i, i+1) µs).

    ``overflows`` samples lie beyond the last bucket. A percentile whose rank falls among them is
    only known to be >= ``len(counts)`` µs: it is reported as that lower bound and its key is
    listed in ``censored``.

    Returns: p50_us, p99_us, p999_us (inverted-CDF: smallest bucket whose cumulative count reaches
    q * total), max_us, avg_us, min_us (as given, else from the histogram), count, overflows,
    histmax_us, censored.
    """
    c = np.asarray(counts, dtype=np.int64)
    total = int(c.sum()) + int(overflows)
    cum = np.cumsum(c)
    out: dict = {"count": total, "overflows": int(overflows), "histmax_us": int(c.size),
                 "censored": []}
    for key, q in PERCENTILES.items():
        if total == 0:
            out[key] = None
            continue
        rank = max(1, math.ceil(q / 100.0 * total - 1e-9))
        idx = int(np.searchsorted(cum, rank, side="left"))
        if idx >= c.size:
            out["censored"].append(key)
            idx = c.size
        out[key] = float(idx)
    nz = np.nonzero(c)[0]
    if max_us is None:
        max_us = float(c.size) if overflows else (float(nz[-1]) if nz.size else None)
        if overflows:
            out["censored"].append("max_us")
    if min_us is None:
        min_us = float(nz[0]) if nz.size else (float(c.size) if overflows else None)
    if avg_us is None and total and not overflows:
        avg_us = float((np.arange(c.size) * c).sum() / total)
    out["max_us"] = None if max_us is None else float(max_us)
    out["avg_us"] = None if avg_us is None else float(avg_us)
    out["min_us"] = None if min_us is None else float(min_us)
    return out


def wake_percentiles(wake_ns, histmax_us: int | None = None) -> dict:
    """Our wake latencies through the same statistic as cyclictest's histogram.

    Each lateness is truncated to whole µs (cyclictest buckets ``latency_ns / 1000``; negative
    values, impossible with a monotonic clock, are put in bucket 0), then
    `histogram_percentiles` is applied. ``max_us``, ``min_us`` and ``avg_us`` are the exact
    values (as cyclictest reports them), not bucket bounds. ``histmax_us`` (default: no limit)
    mimics cyclictest's ``-h`` overflow.
    """
    w = np.asarray(wake_ns, dtype=np.int64)
    if w.size == 0:
        return histogram_percentiles(np.zeros(0, dtype=np.int64))
    us = np.maximum(w // 1000, 0)
    if histmax_us is None:
        counts = np.bincount(us)
        overflows = 0
    else:
        inside = us < histmax_us
        counts = np.bincount(us[inside], minlength=histmax_us)[:histmax_us]
        overflows = int((~inside).sum())
    out = histogram_percentiles(counts, overflows=overflows, max_us=float(w.max()) / 1e3,
                                avg_us=float(w.mean()) / 1e3, min_us=float(w.min()) / 1e3)
    out["censored"] = [k for k in out["censored"] if k != "max_us"]
    return out


_COMMENT_NUM = re.compile(r"^#\s*([A-Za-z ]+?):\s*(.*)$")


def parse_cyclictest_histogram(text: str, at_least_us: int | None = None) -> dict:
    """Parse ``cyclictest -h HISTMAX -q`` output (stdout or a ``--histfile``).

    Histogram lines are ``BUCKET COUNT [COUNT ...]`` (one count column per thread; with ``-H``
    a trailing summary column that is ignored). Columns of several threads are added together.
    The summary lines ``# Min/Avg/Max Latencies:`` and ``# Histogram Overflows:`` give the exact
    min, mean and max (per thread: max of the maxima, min of the minima, count-weighted mean) and
    the samples beyond HISTMAX. Returns the dict of `histogram_percentiles` plus ``threads`` and
    ``thread_max_us`` (each thread's maximum), and with ``at_least_us`` (at most HISTMAX) also
    ``at_least``: the samples of that lateness or more, the overflows included.
    """
    buckets: dict[int, int] = {}
    meta: dict[str, list[int]] = {}
    nthreads = None
    for line in text.splitlines():
        line = line.strip()
        if not line:
            continue
        if line.startswith("#"):
            m = _COMMENT_NUM.match(line)
            if m:
                key = m.group(1).strip().lower()
                nums = [int(x) for x in re.findall(r"-?\d+", m.group(2))]
                meta[key] = nums
            continue
        parts = line.split()
        if not all(p.isdigit() for p in parts) or len(parts) < 2:
            continue
        if nthreads is None:
            nthreads = max(1, len(parts) - 1)
        cols = [int(p) for p in parts[1:1 + nthreads]]
        buckets[int(parts[0])] = buckets.get(int(parts[0]), 0) + sum(cols)
    if not buckets:
        raise TimingError("no histogram lines in cyclictest output (was it run with -h?)")
    n = max(buckets) + 1
    counts = np.zeros(n, dtype=np.int64)
    for b, c in buckets.items():
        counts[b] = c
    nthreads = nthreads or 1
    overflows = sum(meta.get("histogram overflows", [0])[:nthreads])
    per_thread_total = meta.get("total", [])[:nthreads]
    max_l = meta.get("max latencies", [])[:nthreads]
    min_l = meta.get("min latencies", [])[:nthreads]
    avg_l = meta.get("avg latencies", [])[:nthreads]
    max_us = float(max(max_l)) if max_l else None
    min_us = float(min(min_l)) if min_l else None
    avg_us = None
    if avg_l:
        if per_thread_total and len(per_thread_total) == len(avg_l) and sum(per_thread_total):
            w = per_thread_total
            avg_us = float(sum(a * t for a, t in zip(avg_l, w)) / sum(w))
        else:
            avg_us = float(sum(avg_l) / len(avg_l))
    out = histogram_percentiles(counts, overflows=overflows, max_us=max_us, avg_us=avg_us,
                                min_us=min_us)
    if max_us is not None:
        out["censored"] = [k for k in out["censored"] if k != "max_us"]
    out["threads"] = nthreads
    out["thread_max_us"] = [float(m) for m in max_l]
    if at_least_us is not None:
        if at_least_us > n and overflows:
            raise TimingError(f"cannot count latencies of {at_least_us} µs or more from a histogram "
                              f"that ends at {n} µs (-h {n})")
        out["at_least_us"] = int(at_least_us)
        out["at_least"] = int(counts[int(at_least_us):].sum()) + int(overflows)
    return out


class CyclictestMissing(TimingError):
    pass


def run_cyclictest(period_us: int = 200, loops: int = 25000, priority: int = 80,
                   timeout_s: float | None = None, histmax_us: int = 20000,
                   extra_args: tuple[str, ...] = (), at_least_us: int | None = None) -> dict:
    """Run ``cyclictest -m -p PRIO -i PERIOD -l LOOPS -h HISTMAX -q`` and parse its histogram.

    One measurement thread, CLOCK_MONOTONIC, absolute clock_nanosleep deadlines: the kernel's
    own wake-up latency baseline for a loop at ``period_us``. Needs root (or CAP_SYS_NICE and a
    memlock limit). ``timeout_s`` defaults to three times the nominal run time plus 30 s.
    Returns the dict of `parse_cyclictest_histogram` plus ``command``.
    Raises CyclictestMissing if the program is not installed, RuntimeError if it fails.
    """
    exe = shutil.which("cyclictest")
    if exe is None:
        raise CyclictestMissing(
            "cyclictest not found: install Debian's rt-tests (`apt-get install rt-tests`)")
    if timeout_s is None:
        timeout_s = 3.0 * loops * period_us / 1e6 + 30.0
    cmd = [exe, "-m", "-p", str(priority), "-i", str(period_us), "-l", str(loops),
           "-h", str(histmax_us), "-q", *extra_args]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired as exc:
        raise TimingError(f"cyclictest timed out after {timeout_s:.0f} s: {' '.join(cmd)}") from exc
    if proc.returncode != 0:
        raise TimingError(f"cyclictest failed (exit {proc.returncode}): "
                           f"{(proc.stderr or proc.stdout).strip()[-500:]}")
    out = parse_cyclictest_histogram(proc.stdout, at_least_us=at_least_us)
    out["command"] = " ".join(cmd)
    return out


def ratios(ours: dict, cyclictest: dict) -> dict:
    """``ours[key] / cyclictest[key]`` for p50_us, p99_us, p999_us, max_us, avg_us.

    None where either side is missing or cyclictest's value is 0.
    """
    out = {}
    for key in ("p50_us", "p99_us", "p999_us", "max_us", "avg_us"):
        a, b = ours.get(key), cyclictest.get(key)
        out[key] = None if a is None or b is None or b == 0 else float(a) / float(b)
    return out

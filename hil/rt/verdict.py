"""Is a realtime run a measurement of the controller, or of the bench? The timing figures of a run
and the verdict against documented budgets. Pure numpy over the roles' per-cycle records.

A realtime figure counts only if the loop kept its period: every budget below holds, the run
ended as it should (no envelope stop, no fault), and the recording is complete. Budgets, per run:

  ==================  ========  ==================================================================
  figure              budget    why
  ==================  ========  ==================================================================
  overruns            1 %       an RPDO that leaves after the next SYNC takes effect a period late
  skipped ticks       0.5 %     a skipped SYNC is a sample the law never saw
  held commands       1 %       no fresh TPDO by the deadline: the last command held for a period
  late RPDOs (plant)  1 %       the drive kept the previous torque for a period
  longest stall       2 ms      10 periods at 0.2 ms: the drives ran on one command that long
                                (or 2 periods, where that is longer: at 10 ms every gap is 10 ms)
  longest without     2 ms      the same, from two fresh samples of the law: held cycles in a row
  a fresh sample                (the plant or the bus stalled) leave the law as blind as a stall
                                of its own loop (a 3.6 ms one gave 3.3x lockstep's settled εcM)
  grid drift          10 ppm    SYNC k is due at t0 + k Ts: any drift is a clock fault
  lost telemetry      0         the indexes would come from an incomplete recording
  ==================  ========  ==================================================================

The SYNC grid is observed by the plant, from its receive timestamps (kernel SO_TIMESTAMPNS on
socketcan and hostbus, not the loop's own clock): its latch times t_k against k Ts.
"""
from __future__ import annotations

import dataclasses
import enum

import numpy as np


class Reason(enum.Enum):
    """Why a run is invalid: one code per check of the verdict (`invalid_reasons`), and the run's
    own stop or failure as the supervisor reports it (hil.experiments.fidelity adds those). The
    value says what the code stands for; the four fractions' values begin their messages.
    indexes.json's `timing` lists the codes' names (`invalid_codes`) beside the messages: what
    tells the reasons apart reads the codes, never the messages."""

    ENDED = "the run did not complete: it ended with another outcome"
    NO_CYCLES = "no cycle was recorded"
    OVERRUNS = "overruns"
    SKIPPED_TICKS = "skipped ticks"
    HELD = "held commands (no fresh TPDO by the deadline)"
    LATE_RPDO = "late RPDOs at the drives"
    STALL = "the longest stall of the loop is beyond its budget"
    NO_SAMPLE = "the longest time without a fresh sample is beyond the stall budget"
    GRID_DRIFT = "the SYNC grid drifts"
    LOST_TELEMETRY = "telemetry samples were lost"
    # the run's end as the supervisor reports it (hil.experiments.run), figures {"message": ...}:
    # the controller stopped the drives (envelope, or a fault of another kind than the next) ...
    STOPPED = "the controller stopped the run"
    # ... its communication-loss stop (no fresh TPDO for `stale_cycles` in a row) ...
    COMMUNICATION_LOSS = "the controller's communication-loss stop"
    # ... or a process of the run failed
    FAILED = "a process of the run failed"


# the checks of a fraction of the cycles: (code, figure, budget)
FRACTIONS = ((Reason.OVERRUNS, "overruns", "overrun_fraction"),
             (Reason.SKIPPED_TICKS, "skipped_ticks", "skipped_fraction"),
             (Reason.HELD, "held", "held_fraction"),
             (Reason.LATE_RPDO, "late_rpdo", "late_rpdo_fraction"))


@dataclasses.dataclass(frozen=True)
class InvalidReason:
    """One reason a run is invalid: its code and the figures its message is made from (JSON-ready:
    numbers and strings)."""

    code: Reason
    figures: dict = dataclasses.field(default_factory=dict)

    @property
    def message(self) -> str:
        f, c = self.figures, self.code
        if c is Reason.ENDED:
            return f"the run ended with outcome {f['outcome']!r}"
        if c is Reason.NO_CYCLES:
            return "no cycle was recorded"
        if any(c is code for code, _, _ in FRACTIONS):
            beside = f" (and {f['in_stalls']} inside stalls beyond the stall budget)" if f.get("in_stalls") else ""
            return (f"{c.value}: {f['count']} of {f['cycles']} cycles ({100 * (f['count'] / f['cycles']):.2f} %), "
                    f"budget {100 * f['budget']:.2f} %{beside}")
        if c is Reason.STALL:
            return f"longest stall {f['stall_s'] * 1e3:.2f} ms, budget {f['budget_s'] * 1e3:.2f} ms"
        if c is Reason.NO_SAMPLE:
            return (f"longest time without a fresh sample {f['longest_s'] * 1e3:.2f} ms "
                    f"({f['periods']} periods), budget {f['budget_s'] * 1e3:.2f} ms")
        if c is Reason.GRID_DRIFT:
            return f"SYNC grid drift {f['ppm']:.1f} ppm, budget {f['budget_ppm']:.0f} ppm"
        if c is Reason.LOST_TELEMETRY:
            return f"{f['samples']} telemetry samples lost: the indexes come from an incomplete recording"
        return f["message"]  # STOPPED, COMMUNICATION_LOSS, FAILED: the supervisor's own words


def verdict_reasons(reasons: list[InvalidReason]) -> dict:
    """The reasons as indexes.json's `timing` keeps them: the messages (`invalid_reasons`), their
    codes' names (`invalid_codes`) and their figures (`invalid_figures`), in the same order."""
    return {"invalid_reasons": [r.message for r in reasons], "invalid_codes": [r.code.name for r in reasons],
            "invalid_figures": [dict(r.figures) for r in reasons]}


BUDGETS = {
    "overrun_fraction": 0.01,
    "skipped_fraction": 0.005,
    "held_fraction": 0.01,
    "late_rpdo_fraction": 0.01,
    "longest_stall_s": 2e-3,
    "grid_drift_ppm": 10.0,
}


# the parts of a cycle's time, each from SYNC: figure name -> record field
PARTS = {
    "plant_sync_read": "sync_read_ns",      # the SYNC waited in the plant's socket (its wake-up)
    "plant_sync_to_tpdo": "sync_to_tpdo_ns",  # the SYNC received to its TPDOs sent (plus the FMU step)
    "tpdo_in": "tpdo_in_ns",                # SYNC out to the last TPDO received by the controller
    "tpdo_read": "tpdo_read_ns",            # ... and read (its wake-up)
}


LATENESS_OFFSET_US = 100_000.0


LINEAR_BINS = 1000  # bins of the finest width, from 0; each decade beyond has 900 bins ten times wider


def _edges(width: float, top: float) -> np.ndarray:
    """Lower bin edges from 0 to `top` (the last one, the overflow bin): `width` wide up to
    LINEAR_BINS widths, then ten times wider each decade (a resolution of 0.1 to 1 % of the value
    beyond it), so that a range of six decades takes a few thousand bins, not a million."""
    out = [np.arange(LINEAR_BINS) * width]
    start, w = LINEAR_BINS * width, width * 10
    while start < top:
        out.append(start + np.arange(round(9 * start / w)) * w)
        start, w = start * 10, w * 10
    edges = np.concatenate(out)
    return np.append(edges[edges < top], top)


class Hist:
    """A histogram of log-linear bins (`_edges`; with `signed`, mirrored about 0): values below the
    range are counted in the first bin, above it in the last; percentiles of a stream of any
    length in a few tens of kB."""

    def __init__(self, width: float, top: float, signed: bool = False):
        pos = _edges(width, top)
        self.edges = np.concatenate((-pos[:0:-1], pos)) if signed else pos
        self.counts = np.zeros(self.edges.size, np.int64)
        self.top = float(pos[-1])  # the last bin's value: at or beyond the range
        self.n = 0
        self.max = None

    def add(self, values: np.ndarray) -> None:
        if not values.size:
            return
        idx = np.clip(np.searchsorted(self.edges, values, side="right") - 1, 0, self.counts.size - 1)
        self.counts += np.bincount(idx, minlength=self.counts.size)
        self.n += int(values.size)
        m = float(values.max())
        self.max = m if self.max is None else max(self.max, m)

    def percentile(self, q: float) -> float | None:
        """The upper edge of the bin where the q-th percentile falls (the last bin: the range's top)."""
        if not self.n:
            return None
        rank = max(1, int(np.ceil(q / 100.0 * self.n)))
        i = int(np.searchsorted(np.cumsum(self.counts), rank))
        return float(self.edges[min(i + 1, self.counts.size - 1)])


class TimingAccumulator:
    """The figures the verdict judges, from the two roles' records (CONTROLLER_DTYPE and
    PLANT_DTYPE rows, each in k order), one chunk at a time: any run length in fixed memory."""

    def __init__(self, period_s: float):
        self.period_s = period_s
        self.n = 0
        self.k_first = self.k_last = None
        self.sums = {"overruns": 0, "held": 0, "late_rpdo": 0}
        self.longest_stall_s = 0.0
        self._last_sync = self._last_k = None
        # the ticks skipped inside stalls beyond the stall budget: the STALL reason judges those
        self.skipped_in_stalls = 0
        self.longest_gap_periods = 0  # the most grid periods between two fresh samples
        self._last_fresh_k = None
        self.wake = Hist(0.1, 100_000.0)          # µs
        self.sync_to_rpdo = Hist(0.1, 100_000.0)  # µs
        self.compute = Hist(0.1, 100_000.0)       # µs
        # where a cycle's time goes [µs]: the SYNC in the plant's socket, SYNC to TPDO out at the
        # plant, SYNC out to the TPDO received and read at the controller (recordings of schema 3 on)
        self.parts = {name: Hist(0.1, 100_000.0) for name in PARTS}
        self.jitter = Hist(0.05, 10_000.0)        # |controller SYNC interval - Ts| [µs]
        self.plant_jitter = Hist(0.05, 10_000.0)  # |plant-observed interval - Ts| [µs], consecutive k
        self._periods = [0, 0.0, 0.0]            # n, sum, sum of squares of the SYNC intervals [µs]
        self._grid = [0, 0.0, 0.0, 0.0, 0.0]     # n, Sx, Sy, Sxx, Sxy of the plant's lateness on the grid
        # the plant's lateness on the grid [µs], relative to its first SYNC's: SYNCs earlier than
        # the first are negative, the range is ±LATENESS_OFFSET_US
        self.lateness = Hist(0.5, LATENESS_OFFSET_US, signed=True)
        self._plant0 = self._plant_last = None   # (k, t) of the plant's first and last row

    def add(self, controller: np.ndarray, plant: np.ndarray) -> TimingAccumulator:
        c, p = controller, plant
        if c.size:
            if self.k_first is None:
                self.k_first = int(c["k"][0])
            self.k_last = int(c["k"][-1])
            self.n += int(c.size)
            self.sums["overruns"] += int(c["overrun"].sum())
            held = c["held"].astype(bool)
            self.sums["held"] += int(held.sum())
            fresh_k = c["k"][~held].astype(np.int64)
            if self._last_fresh_k is not None:
                fresh_k = np.concatenate(([self._last_fresh_k], fresh_k))
            if fresh_k.size > 1:
                self.longest_gap_periods = max(self.longest_gap_periods, int(np.diff(fresh_k).max()))
            if fresh_k.size:
                self._last_fresh_k = int(fresh_k[-1])
            sync = c["sync_ns"].astype(np.int64)
            ks = c["k"].astype(np.int64)
            if self._last_sync is not None:
                sync = np.concatenate(([self._last_sync], sync))
                ks = np.concatenate(([self._last_k], ks))
            gaps_us = np.diff(sync) / 1e3
            if gaps_us.size:
                self.longest_stall_s = max(self.longest_stall_s, float(gaps_us.max()) / 1e6)
                stalled = gaps_us > stall_budget_s(self.period_s) * 1e6
                self.skipped_in_stalls += int((np.diff(ks)[stalled] - 1).clip(min=0).sum())
                self.jitter.add(np.abs(gaps_us - self.period_s * 1e6))
                self._periods[0] += int(gaps_us.size)
                self._periods[1] += float(gaps_us.sum())
                self._periods[2] += float(np.square(gaps_us).sum())
            self._last_sync, self._last_k = int(sync[-1]), int(ks[-1])
            self.wake.add(c["wake_ns"].astype(np.float64) / 1e3)
            self.compute.add(c["compute_ns"].astype(np.float64) / 1e3)
            self.sync_to_rpdo.add(c["sync_to_rpdo_ns"][~held].astype(np.float64) / 1e3)
            self._add_parts(c, ~held)
        if p.size:
            self.sums["late_rpdo"] += int(p["rpdo_late"].sum())
            self._add_parts(p, slice(None))
            k, t = p["k"].astype(np.int64), p["t"].astype(np.float64)
            if self._plant0 is None:
                self._plant0 = (int(k[0]), float(t[0]))
            if self._plant_last is not None:
                k = np.concatenate(([self._plant_last[0]], k))
                t = np.concatenate(([self._plant_last[1]], t))
            consecutive = np.diff(k) == 1
            self.plant_jitter.add(np.abs(np.diff(t)[consecutive] - self.period_s) * 1e6)
            k0, t0 = self._plant0
            x = (p["k"].astype(np.int64) - k0) * self.period_s  # where the SYNC is due on the grid [s]
            y = (p["t"] - t0 - x) * 1e6                         # how late the plant saw it [µs]
            self.lateness.add(y)
            g = self._grid
            g[0] += int(x.size)
            g[1] += float(x.sum())
            g[2] += float(y.sum())
            g[3] += float(np.square(x).sum())
            g[4] += float((x * y).sum())
            self._plant_last = (int(p["k"][-1]), float(p["t"][-1]))
        return self

    def _add_parts(self, rows: np.ndarray, keep) -> None:
        for name, field in PARTS.items():
            if field in (rows.dtype.names or ()):
                v = rows[field][keep]
                self.parts[name].add(v[v >= 0].astype(np.float64) / 1e3)  # -1: no TPDO (overtaken)

    def figures(self) -> dict:
        out: dict = {"cycles": self.n, "period_s": self.period_s}
        if not self.n:
            return out
        out["skipped_ticks"] = self.k_last - self.k_first + 1 - self.n
        out["skipped_in_stalls"] = self.skipped_in_stalls
        out.update(self.sums)
        out["longest_stall_s"] = self.longest_stall_s
        out["longest_without_sample_s"] = self.longest_gap_periods * self.period_s
        out["wake_p50_us"], out["wake_p99_us"] = self.wake.percentile(50), self.wake.percentile(99)
        out["wake_p999_us"], out["wake_max_us"] = self.wake.percentile(99.9), self.wake.max
        out["sync_to_rpdo_p50_us"] = self.sync_to_rpdo.percentile(50)
        out["sync_to_rpdo_p90_us"] = self.sync_to_rpdo.percentile(90)
        out["sync_to_rpdo_p99_us"] = self.sync_to_rpdo.percentile(99)
        out["compute_p90_us"], out["compute_p99_us"] = self.compute.percentile(90), self.compute.percentile(99)
        for name, h in self.parts.items():
            if h.n:
                out[f"{name}_p50_us"], out[f"{name}_p99_us"] = h.percentile(50), h.percentile(99)
        n, s, s2 = self._periods
        if n:
            mean = s / n
            out["period_mean_us"] = mean
            out["period_std_us"] = float(np.sqrt(max(0.0, s2 / n - mean * mean)))
            out["jitter_p50_us"], out["jitter_p99_us"] = self.jitter.percentile(50), self.jitter.percentile(99)
            out["jitter_p999_us"], out["jitter_max_us"] = self.jitter.percentile(99.9), self.jitter.max
        if self.plant_jitter.n:
            out["plant_period_jitter_p50_us"] = self.plant_jitter.percentile(50)
            out["plant_period_jitter_p99_us"] = self.plant_jitter.percentile(99)
            out["plant_period_jitter_max_us"] = self.plant_jitter.max
        if self.lateness.n:
            # how much later than the median SYNC the latest 1 % came: a loop that skips a missed
            # tick never sends a SYNC more than a period late; one that catches up in a burst does
            p99, p50 = self.lateness.percentile(99), self.lateness.percentile(50)
            # beyond the histogram's range (100 ms off the first SYNC's lateness, a loop drifting
            # off its grid) both may sit in the last bin: the figure is then at least the range
            censored = p99 >= self.lateness.top
            out["plant_lateness_p99_us"] = max(p99 - p50, LATENESS_OFFSET_US) if censored else p99 - p50
        n, sx, sy, sxx, sxy = self._grid
        den = n * sxx - sx * sx
        if n > 2 and den > 0:
            out["grid_drift_ppm"] = (n * sxy - sx * sy) / den  # µs of lateness per s of grid
        out["deadline_misses"] = self.sums["late_rpdo"]
        return out


def realtime_figures(controller: np.ndarray, plant: np.ndarray, period_s: float) -> dict:
    """The timing figures of whole records at once (see TimingAccumulator)."""
    return TimingAccumulator(period_s).add(controller, plant).figures()


def stall_budget_s(period_s: float, budgets: dict | None = None) -> float:
    """The longest stall a run may have: 2 ms, or 2 periods where that is longer."""
    return max((budgets or BUDGETS)["longest_stall_s"], 2 * period_s)


def judge_reasons(figures: dict, outcome: str = "completed", lost_samples: int = 0,
                  budgets: dict | None = None) -> list[InvalidReason]:
    """What the run failed on, each reason a code with the figure, its value and its budget."""
    b = dict(BUDGETS, **(budgets or {}))
    reasons = []
    if outcome != "completed":
        reasons.append(InvalidReason(Reason.ENDED, {"outcome": outcome}))
    n = figures.get("cycles", 0)
    if not n:
        return [*reasons, InvalidReason(Reason.NO_CYCLES)]
    span = n + figures.get("skipped_ticks", 0)
    for code, key, budget_key in FRACTIONS:
        count, extra = figures.get(key, 0), {}
        if code is Reason.SKIPPED_TICKS and figures.get("skipped_in_stalls"):
            # the ticks a stall beyond its budget skipped are judged with it (STALL), not twice
            extra = {"in_stalls": figures["skipped_in_stalls"]}
            count -= extra["in_stalls"]
        if count / span > b[budget_key]:
            reasons.append(InvalidReason(code, {"count": count, "cycles": span, "budget": b[budget_key], **extra}))
    stall = figures.get("longest_stall_s", 0.0)
    stall_budget = stall_budget_s(figures.get("period_s", 0.0), b)
    if stall > stall_budget:
        reasons.append(InvalidReason(Reason.STALL, {"stall_s": stall, "budget_s": stall_budget}))
    blind = figures.get("longest_without_sample_s", 0.0)
    if blind > stall_budget + 1e-12:
        reasons.append(InvalidReason(Reason.NO_SAMPLE, {"longest_s": blind, "periods": round(blind / figures["period_s"]),
                                                        "budget_s": stall_budget}))
    drift = figures.get("grid_drift_ppm")
    # over less than half a second the µs stamps cannot resolve 10 ppm
    if drift is not None and span * figures.get("period_s", 2e-4) >= 0.5 and abs(drift) > b["grid_drift_ppm"]:
        reasons.append(InvalidReason(Reason.GRID_DRIFT, {"ppm": drift, "budget_ppm": b["grid_drift_ppm"]}))
    if lost_samples:
        reasons.append(InvalidReason(Reason.LOST_TELEMETRY, {"samples": lost_samples}))
    return reasons


def judge(figures: dict, outcome: str = "completed", lost_samples: int = 0,
          budgets: dict | None = None) -> tuple[bool, list[str]]:
    """(valid, reasons): each reason's message (`judge_reasons` gives their codes and figures)."""
    reasons = judge_reasons(figures, outcome, lost_samples, budgets)
    return not reasons, [r.message for r in reasons]


def verdict_line(valid: bool, reasons: list[str]) -> str:
    return "VALID" if valid else "INVALID: " + "; ".join(reasons)

"""Min/max decimation per time bin, so that a browser draws about 1 kHz per role and no peak is lost.

The rule (the views and their tests hold to it): the time axis is cut into bins of width
``bin_s = 2 / rate_hz`` aligned on multiples of ``bin_s`` (bin ``b`` holds ``b * bin_s <= t <
(b + 1) * bin_s``). For each bin and each signal, the sample with the smallest value and the sample
with the largest value are kept, in the order they occurred; so a bin gives at most two output
points per signal, and at most ``rate_hz`` points per second per signal, whatever the input rate. A
bin with a single sample gives that sample once. A single-sample spike is the maximum (or minimum)
of its bin, so it survives; taking every Nth sample would drop it with probability (N-1)/N.

Two shapes of output:

* `decimate_series(t, v, bin_s)`: one signal, its kept samples with their own times (what Rerun
  plots: each point is a real sample, at the time it was taken).
* `decimate_rows(rows, bin_s)`: structured rows (numpy) in, rows of the same dtype out, two per bin
  (one for a bin with a single sample). In the first row of a bin every field holds whichever of
  its bin minimum and maximum came first, in the second row the other one. Monotonic fields (``k``,
  ``t``, ``seq``) therefore hold the bin's first and last sample, and on a stretch where every
  signal is monotonic the two rows are exactly the bin's first and last samples. What Foxglove gets
  (one JSON message per row), with the bin's extent in `BinInfo`.

NaN is ignored when a bin has other values (a bin of NaN only gives NaN). `BinStream` cuts a live
stream into complete bins: it holds back the rows of the last, still open, bin. Pure numpy, no I/O.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DEFAULT_RATE_HZ = 1000.0   # output points per second per signal (per role), at most
MIN_RATE_HZ, MAX_RATE_HZ = 20.0, 20000.0


def bin_width(rate_hz: float = DEFAULT_RATE_HZ) -> float:
    """The bin width [s] that gives at most `rate_hz` points per second (two per bin)."""
    rate_hz = float(rate_hz)
    if not (MIN_RATE_HZ <= rate_hz <= MAX_RATE_HZ):
        raise ValueError(f"rate {rate_hz:g} Hz is outside [{MIN_RATE_HZ:g}, {MAX_RATE_HZ:g}] Hz")
    return 2.0 / rate_hz


def bin_ids(t: np.ndarray, bin_s: float) -> np.ndarray:
    """The bin index of each time (floor(t / bin_s), int64). A few ns of slack absorb rounding,
    so that t = k * Ts lands in the bin it belongs to."""
    t = np.asarray(t, dtype=np.float64)
    return np.floor(t / bin_s + 1e-9).astype(np.int64)


def bin_starts(t: np.ndarray, bin_s: float) -> np.ndarray:
    """Indices where a new bin begins in `t` (non-decreasing); the first is 0. Empty for empty t."""
    b = bin_ids(t, bin_s)
    if b.size == 0:
        return np.zeros(0, np.int64)
    return np.flatnonzero(np.concatenate(([True], b[1:] != b[:-1])))


def _segments(starts: np.ndarray, n: int) -> np.ndarray:
    seg = np.zeros(n, np.int64)
    if starts.size > 1:
        seg[starts[1:]] = 1
    return np.cumsum(seg)


def minmax_indices(v: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """(n_bins, 2) indices into `v` (1-D): per bin, the samples of its minimum and its maximum,
    ordered in time (column 0 the earlier). Ties keep the earliest sample; NaN is ignored unless
    the bin has nothing else (then its first sample is taken). O(n)."""
    v = np.asarray(v)
    n = v.shape[0]
    if n == 0 or starts.size == 0:
        return np.zeros((0, 2), np.int64)
    seg = _segments(starts, n)
    pos = np.arange(n)
    picks = []
    for reduce in (np.fmin, np.fmax):  # fmin/fmax ignore NaN
        ext = reduce.reduceat(v, starts)
        hit = v == ext[seg]
        i = np.minimum.reduceat(np.where(hit, pos, n), starts)
        picks.append(np.where(i < n, i, starts))  # a bin of NaN only: its first sample
    i_min, i_max = picks
    return np.stack([np.minimum(i_min, i_max), np.maximum(i_min, i_max)], axis=1)


def _keep_mask(pick: np.ndarray) -> np.ndarray:
    """Flattened (bin, 2) picks -> which to keep: drop the second of a bin whose two picks are the
    same sample."""
    keep = np.ones(pick.shape, bool)
    keep[:, 1] = pick[:, 1] != pick[:, 0]
    return keep.ravel()


def decimate_series(t: np.ndarray, v: np.ndarray, bin_s: float) -> tuple[np.ndarray, np.ndarray]:
    """One signal (t non-decreasing) -> (t_out, v_out): its bin minima and maxima in time order."""
    t = np.asarray(t, dtype=np.float64)
    v = np.asarray(v)
    starts = bin_starts(t, bin_s)
    pick = minmax_indices(v, starts)
    idx = pick.ravel()[_keep_mask(pick)]
    return t[idx], v[idx]


@dataclass
class BinInfo:
    """Per output row of `decimate_rows`: the extent of the bin it came from."""
    first: np.ndarray   # index (into the input) of the bin's first sample
    last: np.ndarray    # index of its last sample
    count: np.ndarray   # samples in the bin


def _columns(rows: np.ndarray):
    """(field name, column index or None, 1-D view) for every scalar of a row, sub-arrays flattened."""
    for name in rows.dtype.names:
        col = rows[name]
        if col.ndim == 1:
            yield name, None, col
        else:
            flat = col.reshape(col.shape[0], -1)
            for j in range(flat.shape[1]):
                yield name, j, flat[:, j]


def decimate_rows(rows: np.ndarray, bin_s: float, time_field: str = "t") -> tuple[np.ndarray, BinInfo]:
    """Structured rows (sorted by `time_field`) -> (rows of the same dtype, BinInfo): two rows per
    bin (one if the bin has one sample); per field, the bin's minimum and maximum in time order."""
    n = rows.shape[0]
    starts = bin_starts(rows[time_field], bin_s)
    nb = starts.size
    ends = np.append(starts[1:], n) - 1 if nb else np.zeros(0, np.int64)
    counts = ends - starts + 1
    out = np.empty(2 * nb, rows.dtype)
    for name, j, col in _columns(rows):
        pick = minmax_indices(col, starts).ravel()
        if j is None:
            out[name] = col[pick]
        else:
            out[name].reshape(2 * nb, -1)[:, j] = col[pick]
    keep = np.ones((nb, 2), bool)
    keep[:, 1] = counts > 1
    keep = keep.ravel()
    info = BinInfo(first=np.repeat(starts, 2)[keep], last=np.repeat(ends, 2)[keep],
                   count=np.repeat(counts, 2)[keep])
    return out[keep], info


class BinStream:
    """Cuts a stream of rows into complete bins: `push` returns the rows of every bin that has
    closed (a row of another bin arrived after it), holding back the open one; `flush` returns
    what is held. Bounded: it holds at most one bin of rows."""

    def __init__(self, bin_s: float, time_field: str = "t"):
        self.bin_s = float(bin_s)
        self.time_field = time_field
        self._held: np.ndarray | None = None

    def push(self, rows: np.ndarray) -> np.ndarray:
        if rows.size == 0:
            return rows[:0]
        if self._held is not None and self._held.size:
            rows = np.concatenate([self._held, rows])
        starts = bin_starts(rows[self.time_field], self.bin_s)
        open_from = int(starts[-1])
        self._held = rows[open_from:].copy()
        return rows[:open_from]

    def flush(self) -> np.ndarray | None:
        """The rows of the open bin (None if there are none); the stream starts afresh."""
        held, self._held = self._held, None
        return held if held is not None and held.size else None

    @property
    def held(self) -> int:
        return 0 if self._held is None else int(self._held.size)

"""PNG figures in the style of the paper's Figs. 3-10."""
from __future__ import annotations

import math
import os
import sys
import traceback
from collections.abc import Callable
from pathlib import Path

import numpy as np

from hil.config import SETTLED_FROM_S
from hil.contours import get_contour


def pyplot():
    """matplotlib.pyplot on the Agg backend, imported by the first figure: importing this module
    (hil report's parser, PeakTrace) does not load matplotlib. MissingExtra without the `plots`
    extra."""
    from hil.extras import require

    require("plots", "drawing a figure")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def draw_figures(jobs: list[tuple[str, Callable[[], object]]]) -> list[str]:
    """Draw each figure (its file name, and a function that draws it and returns False when there
    is nothing to draw); the last one in a child process forked for it while this one draws the
    others, when the process may use a second CPU. Returns the names drawn, in order; a figure
    that fails is not among them, and its traceback is on stderr.

    matplotlib draws in Python (the GIL), so a thread would not help; a forked child starts with
    everything loaded. The child only draws and writes its file, then leaves with os._exit."""
    if len(jobs) < 2 or len(os.sched_getaffinity(0)) < 2 or not hasattr(os, "fork"):
        return [name for name, draw in jobs if _drawn(draw)]
    pyplot()  # loaded before the fork, never half-imported by another thread
    *here, (last_name, last_draw) = jobs
    pid = os.fork()
    if pid == 0:  # the child: whatever happens (a signal's exception too), it never returns
        code = 1
        try:
            code = 0 if _drawn(last_draw) else 1
            sys.stderr.flush()
        finally:
            os._exit(code)
    try:
        drawn = [name for name, draw in here if _drawn(draw)]
    finally:
        _, status = os.waitpid(pid, 0)
    if os.waitstatus_to_exitcode(status) == 0:
        drawn.append(last_name)
    return drawn


def _drawn(draw: Callable[[], object]) -> bool:
    try:
        return draw() is not False
    except Exception:
        traceback.print_exc()
        return False


COLORS = {"pid": "tab:red", "arc": "tab:blue", "dcarc": "tab:green"}
LABELS = {"pid": "C1 PID", "arc": "C2 ARC", "dcarc": "C3 DCARC"}


def _margins(fig, left_in: float = 0.75, bottom_in: float = 0.5, top_in: float = 0.35, right_in: float = 0.15,
             **spacing: float) -> dict:
    """subplots_adjust's fractions for margins given in inches, on a figure of any size: fixed
    margins rather than tight_layout, which measures every tick label of every panel (half of a
    run's figure time), for labels of known length."""
    w, h = fig.get_size_inches()
    return {"left": left_in / w, "right": 1 - right_in / w, "bottom": bottom_in / h, "top": 1 - top_in / h,
            "hspace": 0.15, **spacing}


def contour_xy(path: Path, contour: str, traces: dict[str, dict], magnify: float = 1000.0,
               title: str | None = None) -> None:
    """X-Y plot: desired contour and each trace's actual one (t, eps_c), normal error magnified."""
    c = get_contour(contour)
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 6))
    ph = np.linspace(0, 2 * math.pi, 800)
    ax.plot(c.a * np.sin(ph), -c.b * np.cos(ph) + c.b, "k--", lw=1, label="desired")
    for name, tr in traces.items():
        step = max(1, tr["t"].size // 20000)
        t, ec = tr["t"][::step], tr["eps_c"][::step]
        al = np.array([c.sample(float(s)).alpha for s in t])
        xd = c.a * np.sin(c.w * t)
        yd = -c.b * np.cos(c.w * t) + c.b
        ax.plot(xd - np.sin(al) * ec * magnify, yd + np.cos(al) * ec * magnify,
                color=COLORS.get(name), lw=0.8, label=LABELS.get(name, name))
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title or f"{contour}: X-Y contour, set 1 (contour error magnified {magnify:g}x)")
    ax.legend(loc="upper right", fontsize=8)
    fig.subplots_adjust(**_margins(fig, left_in=0.84, bottom_in=0.54, top_in=0.36, right_in=0.18))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def contour_error(path: Path, title: str, traces: dict[str, dict]) -> None:
    """Contour error eps_c against time, one panel per controller, as in the paper's figures."""
    plt = pyplot()
    fig, axes = plt.subplots(len(traces), 1, figsize=(8, 2.2 * len(traces)), sharex=True, squeeze=False)
    for ax, (name, tr) in zip(axes[:, 0], traces.items()):
        ax.plot(tr["t"], tr["eps_c"] * 1e6, color=COLORS.get(name), lw=0.6)
        ax.set_ylabel(f"{LABELS.get(name, name)}\nεc [µm]")
        ax.grid(alpha=0.3)
        settled = tr["t"] >= SETTLED_FROM_S
        lim = max(5.0, float(np.percentile(np.abs(tr["eps_c"][settled] * 1e6), 99.9)) * 1.3) \
            if np.any(settled) else None
        if lim:
            ax.set_ylim(-lim, lim)
    axes[-1, 0].set_xlabel("t [s]")
    axes[0, 0].set_title(title + f" (y range set by t ≥ {SETTLED_FROM_S:g} s)")
    fig.subplots_adjust(**_margins(fig, left_in=0.9))
    fig.savefig(path, dpi=110)
    plt.close(fig)


# -- one run's figures, from its per-cycle record (hil report) ---------------------------------

def plot_xy(path: Path, contour: str, cycles: np.ndarray, label: str, magnify: float = 1000.0) -> None:
    """Desired contour and the actual one with the normal error magnified."""
    contour_xy(path, contour, {label: {"t": cycles["t"], "eps_c": cycles["eps_c"]}}, magnify,
               title=f"{contour}: X-Y contour (contour error magnified {magnify:g}x)")


def plot_error(path: Path, cycles: np.ndarray, title: str) -> None:
    contour_error(path, title, {"run": {"t": cycles["t"], "eps_c": cycles["eps_c"]}})


def plot_commands(path: Path, cycles: np.ndarray, title: str) -> None:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8, 3))
    ax.plot(cycles["t"], cycles["u_x"], lw=0.6, label="u_x")
    ax.plot(cycles["t"], cycles["u_y"], lw=0.6, label="u_y")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("u [V]")
    ax.set_title(title)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.subplots_adjust(**_margins(fig))
    fig.savefig(path, dpi=110)
    plt.close(fig)


THETA_LABELS = ["θ1 Mx", "θ2 My", "θ3 Bx", "θ4 By", "θ5 Ax", "θ6 Ay", "θ7 dnx", "θ8 dny"]


def plot_theta(path: Path, cycles: np.ndarray, title: str) -> bool:
    th = cycles["theta_hat"]
    if th.size == 0 or np.all(np.isnan(th)):
        return False  # PID: no estimates
    plt = pyplot()
    fig, axes = plt.subplots(4, 2, figsize=(9, 7), sharex=True)
    for i, ax in enumerate(axes.T.flat):
        ax.plot(cycles["t"], th[:, i], lw=0.7)
        ax.set_ylabel(THETA_LABELS[i], fontsize=8)
        ax.ticklabel_format(axis="y", useOffset=False)
        ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    fig.suptitle(title)
    fig.subplots_adjust(**_margins(fig, left_in=1.08, bottom_in=0.56, top_in=0.49, right_in=0.18, wspace=0.42,
                                   hspace=0.12))
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return True


class PeakTrace:
    """A run decimated for its figures in fixed memory: per bin of samples, the rows where eps_c
    is smallest and largest, so peaks survive (never every Nth sample). When there are more than
    `max_bins` bins, neighbouring bins merge and the bins double in size."""

    def __init__(self, dtype: np.dtype, max_bins: int = 10_000):
        self.max_bins = max_bins
        self.size = 1  # samples per bin
        self.bins = np.zeros((0, 2), dtype)  # (row of the minimum, row of the maximum)
        self._tail = np.zeros(0, dtype)      # samples not yet a whole bin

    def add(self, rows: np.ndarray) -> None:
        rows = np.concatenate((self._tail, rows))
        whole = rows.size // self.size * self.size
        self._tail = rows[whole:]
        if whole:
            self.bins = np.concatenate((self.bins, self._pairs(rows[:whole].reshape(-1, self.size))))
        while self.bins.shape[0] > self.max_bins:
            n = self.bins.shape[0] // 2 * 2
            merged = self._pairs(self.bins[:n].reshape(-1, 4))
            self._tail = np.concatenate((self.bins[n:].reshape(-1), self._tail))
            self.bins, self.size = merged, self.size * 2

    @staticmethod
    def _pairs(groups: np.ndarray) -> np.ndarray:
        ec = groups["eps_c"]
        i = np.arange(groups.shape[0])
        lo = groups[i, np.nanargmin(np.where(np.isnan(ec), np.inf, ec), axis=1)]
        hi = groups[i, np.nanargmax(np.where(np.isnan(ec), -np.inf, ec), axis=1)]
        return np.stack((lo, hi), axis=1)

    def rows(self) -> np.ndarray:
        """The kept rows, in time order."""
        out = np.concatenate((self.bins.reshape(-1), self._tail))
        return out[np.argsort(out["t"], kind="stable")]

"""PNG figures in the style of the paper's Figs. 3-10."""
from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .contours import get_contour  # noqa: E402

COLORS = {"pid": "tab:red", "arc": "tab:blue", "dcarc": "tab:green"}
LABELS = {"pid": "C1 PID", "arc": "C2 ARC", "dcarc": "C3 DCARC"}


def contour_xy(path: Path, contour: str, traces: dict[str, dict], magnify: float = 1000.0,
               title: str | None = None) -> None:
    """X-Y plot: desired contour and each trace's actual one (t, eps_c), normal error magnified."""
    c = get_contour(contour)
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
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def contour_error(path: Path, title: str, traces: dict[str, dict]) -> None:
    """Contour error eps_c against time, one panel per controller, as in the paper's figures."""
    fig, axes = plt.subplots(len(traces), 1, figsize=(8, 2.2 * len(traces)), sharex=True, squeeze=False)
    for ax, (name, tr) in zip(axes[:, 0], traces.items()):
        ax.plot(tr["t"], tr["eps_c"] * 1e6, color=COLORS.get(name), lw=0.6)
        ax.set_ylabel(f"{LABELS.get(name, name)}\nεc [µm]")
        ax.grid(alpha=0.3)
        lim = max(5.0, float(np.percentile(np.abs(tr["eps_c"][tr["t"] >= 0.5] * 1e6), 99.9)) * 1.3) \
            if np.any(tr["t"] >= 0.5) else None
        if lim:
            ax.set_ylim(-lim, lim)
    axes[-1, 0].set_xlabel("t [s]")
    axes[0, 0].set_title(title + " (y range set by t ≥ 0.5 s)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)

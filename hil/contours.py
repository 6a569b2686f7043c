"""Desired contours of the paper's experiments, with analytic derivatives.

Circle, eq. (39): x_d = 0.2 sin(2t), y_d = -0.2 cos(2t) + 0.2 (0.4 m/s on the contour).
Ellipse, eq. (40): x_d = 0.2 sin(3t), y_d = -0.1 cos(3t) + 0.1 (3 rad/s).

Both are the family x_d = a sin(w t), y_d = -b cos(w t) + b. The tangent angle is
alpha = atan2(y_d', x_d'); the task-frame transformation T(alpha) is eq. (4).
Plain floats throughout: `sample` runs once per 0.2 ms control period.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from hil.errors import ConfigError
from hil.jit import jitable


class ContourPoint(NamedTuple):
    """q_d and its first three time derivatives [m, m/s, m/s^2, m/s^3], and alpha with two derivatives."""

    xd: float
    yd: float
    xd_dot: float
    yd_dot: float
    xd_ddot: float
    yd_ddot: float
    xd_dddot: float
    yd_dddot: float
    alpha: float
    alpha_dot: float
    alpha_ddot: float


@jitable
def tangent_angle(xd_dot, yd_dot, xd_ddot, yd_ddot, xd_dddot, yd_dddot):
    """alpha, alpha_dot, alpha_ddot of the tangent of a planar path from its derivatives.

    alpha_dot = (x' y'' - y' x'') / v^2 and its derivative, with v^2 = x'^2 + y'^2.
    """
    v2 = xd_dot * xd_dot + yd_dot * yd_dot
    num = xd_dot * yd_ddot - yd_dot * xd_ddot
    num_dot = xd_dot * yd_dddot - yd_dot * xd_dddot
    v2_dot = 2.0 * (xd_dot * xd_ddot + yd_dot * yd_ddot)
    alpha = math.atan2(yd_dot, xd_dot)
    alpha_dot = num / v2
    alpha_ddot = (num_dot * v2 - num * v2_dot) / (v2 * v2)
    return alpha, alpha_dot, alpha_ddot


@jitable
def task_matrices(alpha: float, alpha_dot: float, alpha_ddot: float):
    """T, T_dot, T_ddot of eq. (4) as row-major 2x2 tuples ((a, b), (c, d)).

    T = [[-sin a, cos a], [cos a, sin a]];  T_dot = a' * R;  T_ddot = a'' * R + a'^2 * S
    with R = [[-cos a, -sin a], [-sin a, cos a]] and S = -T.
    """
    s, c = math.sin(alpha), math.cos(alpha)
    T = ((-s, c), (c, s))
    # R = ((-c, -s), (-s, c)), written out: this runs every 0.2 ms cycle
    Td = ((alpha_dot * -c, alpha_dot * -s), (alpha_dot * -s, alpha_dot * c))
    a2 = alpha_dot * alpha_dot
    Tdd = ((alpha_ddot * -c - a2 * -s, alpha_ddot * -s - a2 * c),
           (alpha_ddot * -s - a2 * c, alpha_ddot * c - a2 * s))
    return T, Td, Tdd


@dataclass(frozen=True)
class Ellipse:
    """x_d = a sin(w t), y_d = -b cos(w t) + b; a circle when a == b."""

    name: str
    a: float
    b: float
    w: float

    @property
    def period(self) -> float:
        return 2.0 * math.pi / self.w

    def sample(self, t: float) -> ContourPoint:
        return ellipse_point(self.a, self.b, self.w, t)

    def distance(self, px: np.ndarray, py: np.ndarray, t_hint: np.ndarray) -> np.ndarray:
        """Exact geometric distance from points to the whole contour [m].

        Minimises |p - c(phi)| over the curve parameter phi by Newton's method, started from
        the desired parameter w*t_hint. The error is microns on a contour of decimetres, so
        the nearest point is close to the desired one and Newton converges in a few steps.
        """
        a, b = self.a, self.b
        px = np.asarray(px, float)
        py = np.asarray(py, float) - b  # centre at the origin
        if a == b:
            return np.abs(np.hypot(px, py) - a)
        phi = self.w * np.asarray(t_hint, float)
        before = None  # phi two iterations back
        for i in range(NEWTON_ITERATIONS):
            s, c = np.sin(phi), np.cos(phi)
            dx, dy = a * s - px, -b * c - py
            tx, ty = a * c, b * s
            f = dx * tx + dy * ty  # half the derivative of the squared distance
            fp = tx * tx + ty * ty + dx * (-a * s) + dy * (b * c)
            step = f / fp
            nxt = phi - step
            if np.max(np.abs(step)) < 1e-15:
                phi = nxt
                break
            if before is not None and np.array_equal(nxt, before):
                # converged to within an ulp that some points step back and forth across: each point
                # iterates on its own, so from here every iterate repeats the one two before, and
                # the last is known by its parity (the same bits as iterating to the end)
                phi = nxt if (NEWTON_ITERATIONS - 1 - i) % 2 == 0 else phi
                break
            before, phi = phi, nxt
        return np.hypot(a * np.sin(phi) - px, -b * np.cos(phi) - py)


NEWTON_ITERATIONS = 30  # Ellipse.distance: at most


@jitable
def ellipse_point(a: float, b: float, w: float, t: float) -> ContourPoint:
    """The point of x_d = a sin(w t), y_d = -b cos(w t) + b at time t, with its derivatives."""
    s, c = math.sin(w * t), math.cos(w * t)
    w2, w3 = w * w, w * w * w
    xd, yd = a * s, -b * c + b
    x1, y1 = a * w * c, b * w * s
    x2, y2 = -a * w2 * s, b * w2 * c
    x3, y3 = -a * w3 * c, -b * w3 * s
    al, al1, al2 = tangent_angle(x1, y1, x2, y2, x3, y3)
    return ContourPoint(xd, yd, x1, y1, x2, y2, x3, y3, al, al1, al2)


CIRCLE = Ellipse("circle", 0.2, 0.2, 2.0)  # eq. (39)
ELLIPSE = Ellipse("ellipse", 0.2, 0.1, 3.0)  # eq. (40)
CONTOURS = {c.name: c for c in (CIRCLE, ELLIPSE)}


def get_contour(name: str) -> Ellipse:
    try:
        return CONTOURS[name]
    except KeyError:
        raise ConfigError(f"unknown contour {name!r}; choose one of {sorted(CONTOURS)}") from None

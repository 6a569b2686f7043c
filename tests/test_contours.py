import math

import numpy as np
import pytest

from hil.contours import CIRCLE, ELLIPSE, NEWTON_ITERATIONS, get_contour, task_matrices

H = 1e-5  # finite-difference step [s]; central differences err by O(H^2) ~ 1e-10 relative


def central(f, t):
    return (np.asarray(f(t + H)) - np.asarray(f(t - H))) / (2 * H)


@pytest.mark.parametrize("contour", [CIRCLE, ELLIPSE], ids=lambda c: c.name)
@pytest.mark.parametrize("t", [0.0, 0.37, 1.1, 2.9, 5.3])
def test_derivatives_match_finite_differences(contour, t):
    p = contour.sample(t)
    pos = lambda s: (contour.sample(s).xd, contour.sample(s).yd)
    vel = lambda s: (contour.sample(s).xd_dot, contour.sample(s).yd_dot)
    acc = lambda s: (contour.sample(s).xd_ddot, contour.sample(s).yd_ddot)
    np.testing.assert_allclose(central(pos, t), (p.xd_dot, p.yd_dot), rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(central(vel, t), (p.xd_ddot, p.yd_ddot), rtol=1e-7, atol=1e-8)
    np.testing.assert_allclose(central(acc, t), (p.xd_dddot, p.yd_dddot), rtol=1e-7, atol=1e-7)
    # alpha is unwrapped through sin/cos, so differentiate exp(i alpha)
    z = lambda s: np.exp(1j * contour.sample(s).alpha)
    alpha_dot_fd = (central(z, t) / z(t)).imag
    assert alpha_dot_fd == pytest.approx(p.alpha_dot, rel=1e-7, abs=1e-9)
    adot = lambda s: contour.sample(s).alpha_dot
    assert central(adot, t) == pytest.approx(p.alpha_ddot, rel=1e-6, abs=1e-6)
    # alpha is the tangent direction
    assert math.atan2(p.yd_dot, p.xd_dot) == pytest.approx(p.alpha)


@pytest.mark.parametrize("contour", [CIRCLE, ELLIPSE], ids=lambda c: c.name)
@pytest.mark.parametrize("t", [0.2, 1.7, 4.4])
def test_T_derivatives_match_finite_differences(contour, t):
    def T(s):
        p = contour.sample(s)
        return np.array(task_matrices(p.alpha, p.alpha_dot, p.alpha_ddot)[0])

    def Td(s):
        p = contour.sample(s)
        return np.array(task_matrices(p.alpha, p.alpha_dot, p.alpha_ddot)[1])

    p = contour.sample(t)
    T0, Td0, Tdd0 = (np.array(m) for m in task_matrices(p.alpha, p.alpha_dot, p.alpha_ddot))
    np.testing.assert_allclose(T0 @ T0, np.eye(2), atol=1e-15)  # T is unitary and symmetric
    np.testing.assert_allclose(T0, T0.T)
    np.testing.assert_allclose(central(T, t), Td0, rtol=1e-7, atol=1e-8)
    np.testing.assert_allclose(central(Td, t), Tdd0, rtol=1e-6, atol=1e-6)


def test_circle_and_ellipse_are_the_papers():
    assert CIRCLE.sample(0.0)[:2] == (0.0, 0.0)
    p = CIRCLE.sample(0.3)
    assert math.hypot(p.xd_dot, p.yd_dot) == pytest.approx(0.4)  # 0.4 m/s on the contour
    assert p.alpha_dot == pytest.approx(2.0)
    e = ELLIPSE.sample(0.5)
    assert e.xd == pytest.approx(0.2 * math.sin(1.5))
    assert e.yd == pytest.approx(-0.1 * math.cos(1.5) + 0.1)


@pytest.mark.parametrize("contour", [CIRCLE, ELLIPSE], ids=lambda c: c.name)
def test_exact_distance(contour):
    rng = np.random.default_rng(1)
    t = rng.uniform(0, 6, 200)
    pts = [contour.sample(s) for s in t]
    # push each desired point off the contour along its normal by a known distance
    d = rng.uniform(-50e-6, 50e-6, t.size)
    nx = np.array([-math.sin(p.alpha) for p in pts])
    ny = np.array([math.cos(p.alpha) for p in pts])
    px = np.array([p.xd for p in pts]) + d * nx
    py = np.array([p.yd for p in pts]) + d * ny
    # and slide the hint along the contour: the nearest point must still be found
    got = contour.distance(px, py, t + rng.uniform(-0.01, 0.01, t.size))
    np.testing.assert_allclose(got, np.abs(d), atol=1e-12)


def _distance_to_the_end(e, px, py, t_hint):
    """Ellipse.distance's Newton iteration run to its last iterate: what the early end must equal."""
    a, b = e.a, e.b
    px, py, phi = np.asarray(px, float), np.asarray(py, float) - b, e.w * np.asarray(t_hint, float)
    for _ in range(NEWTON_ITERATIONS):
        s, c = np.sin(phi), np.cos(phi)
        dx, dy = a * s - px, -b * c - py
        tx, ty = a * c, b * s
        step = (dx * tx + dy * ty) / (tx * tx + ty * ty + dx * (-a * s) + dy * (b * c))
        phi = phi - step
        if np.max(np.abs(step)) < 1e-15:
            break
    return np.hypot(a * np.sin(phi) - px, -b * np.cos(phi) - py)


@pytest.mark.parametrize("noise_m", [1e-6, 1e-4, 1e-2])
def test_the_ellipse_distance_ends_early_with_the_bits_of_the_whole_iteration(noise_m):
    """Points a few µm off the ellipse step back and forth across an ulp of phi for ever; the
    distance stops once every iterate repeats the one two before and takes the last by its parity:
    the same bits as all 30 iterations, where some points do oscillate."""
    e = get_contour("ellipse")
    rng = np.random.default_rng(7)
    t = rng.uniform(0.0, 50.0, 50_000)
    x = e.a * np.sin(e.w * t) + rng.normal(0.0, noise_m, t.size)
    y = -e.b * np.cos(e.w * t) + e.b + rng.normal(0.0, noise_m, t.size)
    assert np.array_equal(e.distance(x, y, t), _distance_to_the_end(e, x, y, t))

"""Graph, shapes, potential (5.3), formation error and the exact manifold distance."""

import numpy as np
import pytest

from pbc_formation.core.errors import ConfigError
from pbc_formation.core.formation import (Formation, ManifoldDistance, edges_for, laplacian,
                                          shape_offsets, wrap_angle)


def test_presets_and_laplacian():
    assert edges_for('ring', 4) == [(0, 1), (0, 3), (1, 2), (2, 3)]
    assert len(edges_for('complete', 6)) == 15
    assert edges_for('path', 3) == [(0, 1), (1, 2)]
    lap = laplacian(4, edges_for('ring', 4))
    np.testing.assert_allclose(lap.sum(axis=1), 0)
    np.testing.assert_allclose(np.sort(np.linalg.eigvalsh(lap)), [0, 2, 2, 4], atol=1e-12)
    assert edges_for('explicit', 3, [0, 1, 2, 1]) == [(0, 1), (1, 2)]


def test_disconnected_graph_rejected():
    with pytest.raises(ConfigError, match='connected'):
        laplacian(4, [(0, 1), (2, 3)])


@pytest.mark.parametrize('n', [3, 4, 6])
def test_polygon_sides(n):
    ox, oy = shape_offsets('polygon', n, 1.0)
    sides = np.hypot(np.roll(ox, -1) - ox, np.roll(oy, -1) - oy)
    np.testing.assert_allclose(sides, 1.0)
    assert abs(ox.mean()) < 1e-12 and abs(oy.mean()) < 1e-12


def test_potential_gradient_and_error():
    rng = np.random.default_rng(0)
    lap = laplacian(4, edges_for('ring', 4))
    ox, oy = shape_offsets('polygon', 4, 1.0)
    form = Formation(lap, ox, oy)
    x, y = rng.normal(size=4), rng.normal(size=4)
    k_s = 500.0
    ex, ey = form.errors(x, y)
    h = 1e-6
    for i in range(4):
        dx = np.zeros(4)
        dx[i] = h
        num = (form.potential(x + dx, y, k_s) - form.potential(x - dx, y, k_s)) / (2 * h)
        assert num == pytest.approx(k_s * ex[i], rel=1e-6)
        num = (form.potential(x, y + dx, k_s) - form.potential(x, y - dx, k_s)) / (2 * h)
        assert num == pytest.approx(k_s * ey[i], rel=1e-6)
    # E(2) translation symmetry: phi and error unchanged by a common shift
    assert form.potential(x + 3, y - 2, k_s) == pytest.approx(form.potential(x, y, k_s))
    assert form.error(x + 3, y - 2) == pytest.approx(form.error(x, y))
    assert form.error(ox + 5, oy - 1) == pytest.approx(0, abs=1e-12)
    assert form.potential(ox + 5, oy - 1, k_s) == pytest.approx(0, abs=1e-12)
    # batch axis
    xb, yb = rng.normal(size=(7, 4)), rng.normal(size=(7, 4))
    np.testing.assert_allclose(form.potential(xb, yb, k_s),
                               [form.potential(a, b, k_s) for a, b in zip(xb, yb)])


@pytest.mark.parametrize('heading', [0.0, np.pi / 2, 0.7])
def test_manifold_distance_is_exact(heading):
    """Compare with a brute-force least-squares projection onto G_sigma."""
    rng = np.random.default_rng(5)
    lap = laplacian(4, edges_for('ring', 4))
    ox, oy = shape_offsets('polygon', 4, 1.0)
    form = Formation(lap, ox, oy)
    dist = ManifoldDistance(lap, [heading, heading + 1.0])
    k = np.hstack([np.cos(heading) * lap, np.sin(heading) * lap])   # K (s - o) = 0 on G
    for _ in range(10):
        x, y = rng.normal(size=4), rng.normal(size=4)
        s = np.concatenate([x - ox, y - oy])
        # projection onto the null space of K
        null = np.linalg.svd(k)[2][np.linalg.matrix_rank(k):].T
        proj = null @ (null.T @ s)
        brute = np.linalg.norm(s - proj)
        ex, ey = form.errors(x, y)
        assert dist(ex, ey, 0) == pytest.approx(brute, rel=1e-9)
        # the projected point is on the manifold and at zero distance
        px, py = proj[:4] + ox, proj[4:] + oy
        ex2, ey2 = form.errors(px, py)
        assert dist(ex2, ey2, 0) == pytest.approx(0, abs=1e-9)


def test_wrap_angle():
    np.testing.assert_allclose(wrap_angle([0, np.pi + 0.1, -np.pi - 0.1, 4 * np.pi + 0.2]),
                               [0, -np.pi + 0.1, np.pi - 0.1, 0.2], atol=1e-12)


def test_wrap_angle_equals_numpy_remainder():
    """The fast path of wrap_angle is numpy's (a + pi) % (2 pi) - pi bit for bit."""
    from pbc_formation.core.formation import wrap_angle
    rng = np.random.default_rng(4)
    two_pi = 2.0 * np.pi
    a = np.concatenate([rng.uniform(-4, 4, 20000), rng.uniform(-100, 100, 20000),
                        np.array([0.0, -0.0, np.pi, -np.pi, -np.pi - 1e-16, np.pi + 1e-16,
                                  two_pi - np.pi, -two_pi - np.pi, 3 * np.pi, np.inf, -np.inf,
                                  np.nan, 1e300, -5e-324, np.nextafter(-np.pi, 0.0),
                                  np.nextafter(np.pi, 0.0)])])
    with np.errstate(invalid='ignore'):
        ref = (a + np.pi) % two_pi - np.pi
        out = wrap_angle(a)
        np.testing.assert_array_equal(out, ref)
        assert np.array_equal(np.signbit(out), np.signbit(ref))
        np.testing.assert_array_equal(wrap_angle(a.reshape(4, -1)), ref.reshape(4, -1))
        for q in a[-16:]:
            np.testing.assert_array_equal(wrap_angle(q), (q + np.pi) % two_pi - np.pi)

"""Formation graph, shapes and the navigation potential (5.3).

    phi(s) = 1/2 k_s (s - o_d)^T (L kron I_2) (s - o_d)

Arrays: positions ``x``, ``y`` and offsets ``ox``, ``oy`` are shaped (..., N) [m];
the Laplacian ``L`` is (N, N). All functions accept leading batch axes.
"""

from __future__ import annotations

import functools

import numpy as np

from pbc_formation.core.arrays import sum_robots
from pbc_formation.core.dynamics import cos_sin
from pbc_formation.core.errors import ConfigError

__all__ = ['GRAPH_PRESETS', 'SHAPE_PRESETS', 'edges_for', 'laplacian', 'shape_offsets',
           'potential', 'errors_and_potential_floats', 'laplacian_columns', 'gradient',
           'projected_gradient', 'formation_error', 'ManifoldDistance', 'Formation',
           'wrap_angle']

GRAPH_PRESETS = ('ring', 'complete', 'path')
SHAPE_PRESETS = ('polygon', 'line', 'isosceles', 'explicit')


def edges_for(graph: str, n: int, edges=None) -> list:
    """Edge list (i, j), i < j, for a preset graph or an explicit flat/paired list."""
    if graph == 'ring':
        if n < 3:
            return [(0, 1)] if n == 2 else []
        return sorted({tuple(sorted((i, (i + 1) % n))) for i in range(n)})
    if graph == 'complete':
        return [(i, j) for i in range(n) for j in range(i + 1, n)]
    if graph == 'path':
        return [(i, i + 1) for i in range(n - 1)]
    if graph == 'explicit':
        if edges is None:
            raise ConfigError('edges', edges, 'a flat list [i0, j0, i1, j1, ...] of robot '
                              'indices when graph = explicit')
        flat = np.asarray(edges).ravel()
        if flat.size == 0 or flat.size % 2 or not np.all(np.equal(np.mod(flat, 1), 0)):
            raise ConfigError('edges', edges, 'an even-length list of integer robot indices')
        pairs = flat.astype(int).reshape(-1, 2)
        out = set()
        for i, j in pairs:
            if not (0 <= i < n and 0 <= j < n) or i == j:
                raise ConfigError('edges', [int(i), int(j)],
                                  f'pairs of distinct indices in 0..{n - 1}')
            out.add((min(i, j), max(i, j)))
        return sorted(out)
    raise ConfigError('graph', graph, ', '.join(GRAPH_PRESETS + ('explicit',)))


def laplacian(n: int, edges) -> np.ndarray:
    """Graph Laplacian (N, N) of an undirected graph; rejects a disconnected graph."""
    lap = np.zeros((n, n))
    for i, j in edges:
        lap[i, j] -= 1.0
        lap[j, i] -= 1.0
        lap[i, i] += 1.0
        lap[j, j] += 1.0
    # connectivity: breadth-first search from robot 0
    seen = {0}
    frontier = [0]
    while frontier:
        k = frontier.pop()
        for m in np.nonzero(lap[k] < 0)[0]:
            if int(m) not in seen:
                seen.add(int(m))
                frontier.append(int(m))
    if len(seen) != n:
        missing = sorted(set(range(n)) - seen)
        raise ConfigError('edges', [[int(k) for k in e] for e in edges],
                          f'a connected graph (robots {missing} are not reached from robot 0)')
    return lap


def shape_offsets(shape: str, n: int, size: float, height: float | None = None,
                  offsets_x=None, offsets_y=None):
    """Desired offsets o_d as (ox, oy), each (N,) [m], centred on the origin.

    ``polygon``: regular N-gon with side ``size``; ``line``: spacing ``size`` along x;
    ``isosceles`` (N = 3): base ``size`` along x, apex ``height`` above its midpoint;
    ``explicit``: ``offsets_x``, ``offsets_y``.
    """
    if shape == 'explicit':
        from pbc_formation.core.params import as_robot_array
        ox = as_robot_array('offsets_x', offsets_x, n)
        oy = as_robot_array('offsets_y', offsets_y, n)
    else:
        if not (np.isfinite(size) and size > 0):
            raise ConfigError('shape_size', size, 'a length > 0 [m]')
        if shape == 'polygon':
            radius = size / (2.0 * np.sin(np.pi / n))
            ang = np.pi / 2 + 2 * np.pi * np.arange(n) / n
            if n == 4:   # square with sides parallel to the axes
                ang = ang + np.pi / 4
            ox, oy = radius * np.cos(ang), radius * np.sin(ang)
        elif shape == 'line':
            ox, oy = size * np.arange(n, dtype=float), np.zeros(n)
        elif shape == 'isosceles':
            if n != 3:
                raise ConfigError('shape', shape, 'isosceles only for 3 robots')
            if height is None or not (np.isfinite(height) and height > 0):
                raise ConfigError('shape_height', height, 'a height > 0 [m] for isosceles')
            ox = np.array([0.0, -size / 2, size / 2])
            oy = np.array([height, 0.0, 0.0])
        else:
            raise ConfigError('shape', shape, ', '.join(SHAPE_PRESETS))
    return ox - ox.mean(), oy - oy.mean()


def _err(x, y, ox, oy):
    return np.asarray(x) - ox, np.asarray(y) - oy


def potential(x, y, ox, oy, lap, k_s):
    """phi = 1/2 k_s [ex^T L ex + ey^T L ey] [J], shape (...)."""
    ex, ey = _err(x, y, ox, oy)
    return 0.5 * k_s * (sum_robots(ex * (ex @ lap)) + sum_robots(ey * (ey @ lap)))


def gradient(x, y, ox, oy, lap):
    """Per-robot Laplacian errors e_x = L (x - o_x), e_y = L (y - o_y) [m], each (..., N).

    The gradient of phi is k_s (e_x, e_y) (L is symmetric).
    """
    ex, ey = _err(x, y, ox, oy)
    return ex @ lap, ey @ lap


def projected_gradient(ex, ey, th, k_s):
    """g_i = k_s (cos th_i e_x,i + sin th_i e_y,i) [N], D_s^T (dphi/ds)^T of (3.1).

    cos and sin by :func:`~pbc_formation.core.dynamics.cos_sin` (the plant kernel's)."""
    c, s = cos_sin(th)
    return k_s * (c * ex + s * ey)


def formation_error(x, y, ox, oy):
    """|| (s - o_d) - 1_N kron c* || [m] with c* the mean of s - o_d; shape (...)."""
    ex, ey = _err(x, y, ox, oy)
    n = ex.shape[-1]      # the mean as numpy's: its sum (sum_robots, the same bits) / N
    ex = ex - (sum_robots(ex) / n)[..., None]
    ey = ey - (sum_robots(ey) / n)[..., None]
    return np.sqrt(sum_robots(ex * ex + ey * ey))


def laplacian_columns(lap) -> list:
    """Column j of L as the pairs (i, L_ij) with L_ij != 0 in increasing i (the order of the
    sums in ``ex @ L``), for the float paths of small fleets."""
    lap = np.asarray(lap, dtype=float).tolist()
    n = len(lap)
    return [[(i, lap[i][j]) for i in range(n) if lap[i][j] != 0.0] for j in range(n)]


def errors_and_potential_floats(x, y, ox, oy, cols, k_s):
    """:meth:`Formation.errors_and_potential` of one scenario on Python floats (lists of N),
    ``cols`` from :func:`laplacian_columns`: the same products and sums in the same order;
    (e_x, e_y) lists and phi."""
    erx = [a - c for a, c in zip(x, ox)]
    ery = [a - c for a, c in zip(y, oy)]
    ex = []
    ey = []
    qx = 0.0
    qy = 0.0
    for j, col in enumerate(cols):
        sx = 0.0
        sy = 0.0
        for i, lij in col:
            sx += erx[i] * lij
            sy += ery[i] * lij
        ex.append(sx)
        ey.append(sy)
        qx += erx[j] * sx
        qy += ery[j] * sy
    return ex, ey, 0.5 * k_s * (qx + qy)


class ManifoldDistance:
    """Exact Euclidean distance from s to the switching manifold G_sigma (4.2).

    G_sigma = {s : cos th_i e_x,i + sin th_i e_y,i = 0 for all i} with th = th_sigma 1_N,
    an affine subspace {s : K (s - o_d) = 0}, K = [diag(c) L, diag(sn) L] (N x 2N). The
    distance is the norm of the least-squares projection onto the row space of K:
    dist^2 = h^T (K K^T)^+ h with h = K (s - o_d). ``(K K^T)^+`` is precomputed per heading.
    """

    def __init__(self, lap: np.ndarray, headings):
        self.headings = np.asarray(headings, dtype=float).ravel()
        n = lap.shape[0]
        mats = []
        for hdg in self.headings:
            c = np.cos(hdg) * np.eye(n)
            s = np.sin(hdg) * np.eye(n)
            k = np.hstack([c @ lap, s @ lap])
            mats.append(np.linalg.pinv(k @ k.T, rcond=1e-10, hermitian=True))
        self._pinv = np.stack(mats)  # (P, N, N)

    @functools.cached_property
    def lists(self) -> tuple:
        """(headings, their cos, their sin, (K K^T)^+ per heading) as lists of floats (the
        scalar supervisor's), built on first use."""
        hdg = self.headings
        return hdg.tolist(), np.cos(hdg).tolist(), np.sin(hdg).tolist(), self._pinv.tolist()

    def __call__(self, ex, ey, sigma) -> np.ndarray:
        """Distance [m] for Laplacian errors ``ex, ey`` (..., N) and index ``sigma`` (...)."""
        sigma = np.asarray(sigma, dtype=int)
        hdg = self.headings[sigma][..., None]
        h = np.cos(hdg) * ex + np.sin(hdg) * ey
        p = self._pinv[sigma]                       # (..., N, N)
        d2 = np.einsum('...i,...ij,...j->...', h, p, h)
        return np.sqrt(np.maximum(d2, 0.0))


class Formation:
    """A formation task: graph Laplacian ``lap`` (N, N) and offsets ``ox``, ``oy`` (N,) [m]."""

    def __init__(self, lap: np.ndarray, ox: np.ndarray, oy: np.ndarray, edges=()):
        self.lap = np.asarray(lap, dtype=float)
        self.ox = np.asarray(ox, dtype=float)
        self.oy = np.asarray(oy, dtype=float)
        self.edges = tuple(tuple(int(k) for k in e) for e in edges)
        n = self.lap.shape[0]
        if self.lap.shape != (n, n) or self.ox.shape != (n,) or self.oy.shape != (n,):
            raise ConfigError('offsets', (self.ox.tolist(), self.oy.tolist()),
                              f'{n} x-offsets and {n} y-offsets')

    @property
    def n(self) -> int:
        """Number of robots."""
        return self.lap.shape[0]

    def errors(self, x, y):
        """Laplacian errors (e_x, e_y), each (..., N) [m]."""
        return gradient(x, y, self.ox, self.oy, self.lap)

    def potential(self, x, y, k_s):
        """phi(s) [J], shape (...)."""
        return potential(x, y, self.ox, self.oy, self.lap, k_s)

    def errors_and_potential(self, x, y, k_s):
        """(e_x, e_y, phi): :meth:`errors` and :meth:`potential` sharing s - o_d and the
        products with L (the same operations, so the same bits as the two calls)."""
        rx, ry = _err(x, y, self.ox, self.oy)
        ex, ey = rx @ self.lap, ry @ self.lap
        return ex, ey, 0.5 * k_s * (sum_robots(rx * ex) + sum_robots(ry * ey))

    def error(self, x, y):
        """Formation error [m], translation removed, shape (...)."""
        return formation_error(x, y, self.ox, self.oy)


_TWO_PI = 2.0 * np.pi


def wrap_angle(a):
    """Wrap angles [rad] to [-pi, pi): (a + pi) mod 2 pi - pi, numpy's ``%``, bit for bit.

    numpy's float ``%`` is fmod plus a sign fix, and fmod(r, 2 pi) = r exactly for
    |r| < 2 pi; so there the result is r, or r + 2 pi for r < 0 (a -0.0 that numpy turns
    into +0.0 gives the same -pi after the shift). Only the other entries (|r| >= 2 pi,
    NaN, inf) take numpy's ``%``, which costs ~20 ns an entry.
    """
    r = np.asarray(a) + np.pi
    if r.ndim == 0:
        return r % _TWO_PI - np.pi
    out = np.where(r < 0.0, r + _TWO_PI, r)
    far = ~(np.abs(r) < _TWO_PI)
    if np.count_nonzero(far):
        out[far] = r[far] % _TWO_PI
    return out - np.pi

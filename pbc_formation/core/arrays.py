"""Reductions over the robot axis for the batched loop, bit for bit numpy's.

A reduction over a short last axis (N = 4 robots of (B, N) = (500, 4)) costs numpy's
reduction machinery, 3-4x the arithmetic; for N <= 7 numpy adds the N values left to
right from +0.0 (its pairwise summation only starts at 8), so a chain of column additions
is the same sum, rounding for rounding (asserted by test_core_arrays for N = 1..10). Larger N
fall back to ``np.add.reduce``, and so do small arrays (at most :data:`SMALL` entries: one
scenario, a few), where the N column slices and additions cost more than one reduction
(~5 us against ~1.5 us at (1, 4)). Inputs: arrays (..., N); outputs (...).
"""

from __future__ import annotations

import numpy as np

__all__ = ['sum_robots', 'max_robots']

#: the largest N for which numpy's sum over a contiguous last axis is sequential
SEQUENTIAL_MAX = 7
#: arrays of at most this many entries are reduced by numpy (its reduction is cheaper there)
SMALL = 256


def sum_robots(a: np.ndarray) -> np.ndarray:
    """``np.sum(a, axis=-1)``, the same bits."""
    n = a.shape[-1]
    if n < 2 or n > SEQUENTIAL_MAX or a.size <= SMALL:
        return np.add.reduce(a, axis=-1)
    s = a[..., 0] + a[..., 1]
    for j in range(2, n):
        s = s + a[..., j]
    # numpy's sum starts from +0.0: only an all -0.0 row differs (numpy: +0.0), and
    # adding +0.0 changes exactly that
    return s + 0.0


def max_robots(a: np.ndarray) -> np.ndarray:
    """``np.max(a, axis=-1)`` (NaN propagates; the maximum does not depend on the order)."""
    n = a.shape[-1]
    if n < 2 or n > SEQUENTIAL_MAX or a.size <= SMALL:
        return np.maximum.reduce(a, axis=-1)
    s = np.maximum(a[..., 0], a[..., 1])
    for j in range(2, n):
        s = np.maximum(s, a[..., j])
    return s

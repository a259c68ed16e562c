"""core.arrays: the robot-axis reductions equal numpy's bit for bit."""

import numpy as np
import pytest

from pbc_formation.core.arrays import max_robots, sum_robots


@pytest.mark.parametrize('n', range(1, 11))
@pytest.mark.parametrize('batch', [(), (3,), (257,), (2, 5)])
def test_sum_and_max_equal_numpy(n, batch):
    rng = np.random.default_rng(n)
    a = rng.normal(size=batch + (n,)) * 10.0 ** rng.integers(-9, 9, size=batch + (n,))
    np.testing.assert_array_equal(sum_robots(a), np.sum(a, axis=-1))
    np.testing.assert_array_equal(max_robots(a), np.max(a, axis=-1))
    # a view with strides (a row of a state (B, 6, N)) as well
    st = rng.normal(size=(7, 6, n))
    np.testing.assert_array_equal(sum_robots(st[:, 3]), np.sum(st[:, 3], axis=-1))
    if n > 1:
        a[..., n // 2] = np.nan
        assert np.all(np.isnan(max_robots(a))) and np.all(np.isnan(sum_robots(a)))
    # signed zeros and infinities follow numpy
    z = np.array([[-0.0] * n, [np.inf] + [1.0] * (n - 1), [-np.inf] * n])
    np.testing.assert_array_equal(np.signbit(sum_robots(z)), np.signbit(np.sum(z, axis=-1)))
    np.testing.assert_array_equal(sum_robots(z), np.sum(z, axis=-1))

"""The C plant kernel (core/_plant.c) against the numpy integrator, and the fallback.

The kernel does the RK4 operations of ``integrate_hold_numpy`` (repeated ``rk4_step``, the
reference) in the same order with no fused multiply-add, with its own sin/cos: within 1 ulp
of libm's for |x| <= 1e5 (asserted on random arguments and next to the multiples of pi/2),
libm's beyond. Over one hold period the state agrees with the reference to 1e-12 relative
with an absolute floor of 1e-12 (state units; the differences seen are ~1e-16 relative).
"""

import math
import os
from pathlib import Path
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pbc_formation.core import dynamics as dyn

REPO = Path(__file__).resolve().parents[1]
REL = 1e-12
ABS = 1e-12

needs_c = pytest.mark.skipif(dyn._plant is None, reason='C plant kernel not built')


def _numpy_trig_is_libm() -> bool:
    a = np.random.default_rng(5).uniform(-200.0, 200.0, 4000)
    c, s = np.cos(a), np.sin(a)
    return all(c[i] == math.cos(q) and s[i] == math.sin(q) for i, q in enumerate(a.tolist()))


BIT_EXACT = _numpy_trig_is_libm()


def _check(c_out, np_out):
    np.testing.assert_allclose(c_out, np_out, rtol=REL, atol=ABS)


finite = dict(allow_nan=False, allow_infinity=False)


@needs_c
@settings(max_examples=200, deadline=None)
@given(b=st.integers(1, 6), n=st.integers(1, 7), substeps=st.integers(1, 12),
       period=st.floats(1e-4, 0.05), seed=st.integers(0, 2**32 - 1),
       scale_th=st.sampled_from([1.0, 10.0, 1e3]), per_scenario=st.booleans())
def test_c_kernel_equals_numpy(b, n, substeps, period, seed, scale_th, per_scenario):
    rng = np.random.default_rng(seed)
    shape = (b, n)
    state = dyn.make_state(rng.normal(size=shape) * 3, rng.normal(size=shape) * 3,
                           rng.normal(size=shape) * scale_th, rng.normal(size=shape),
                           rng.normal(size=shape) * 3)
    state[:, dyn.Z] = rng.uniform(0, 10, size=shape)
    u_s, u_r = rng.normal(size=shape) * 20, rng.normal(size=shape) * 2
    pshape = shape if per_scenario else (n,)
    mass = rng.uniform(0.1, 10.0, pshape)
    inertia = rng.uniform(0.01, 1.0, pshape)
    theta = mass * rng.uniform(0.0, 0.3, pshape)
    with np.errstate(all='ignore'):     # a fast spin may overflow; NaN equals NaN here
        ref = dyn.integrate_hold_numpy(state, u_s, u_r, period, substeps, mass, inertia,
                                       theta)
    out = dyn.integrate_hold_c(state, u_s, u_r, period, substeps, mass, inertia, theta)
    assert out.shape == ref.shape
    _check(out, ref)
    # in place gives the same
    work = state.copy()
    dyn.integrate_hold_c(work, u_s, u_r, period, substeps, mass, inertia, theta, out=work)
    np.testing.assert_array_equal(work, out)


@needs_c
@given(th=st.floats(-1e4, 1e4, **finite), v=st.floats(-5, 5, **finite),
       w=st.floats(-20, 20, **finite), u_s=st.floats(-100, 100, **finite),
       u_r=st.floats(-10, 10, **finite), m=st.floats(0.05, 20, **finite),
       inertia=st.floats(0.005, 2, **finite), d=st.floats(0, 0.5, **finite))
@settings(max_examples=300, deadline=None)
def test_c_kernel_equals_numpy_one_robot(th, v, w, u_s, u_r, m, inertia, d):
    """Unbatched (6, N) state, scalar parameters broadcast."""
    state = dyn.make_state([0.5], [-1.0], [th], [v], [w])
    args = (np.array([u_s]), np.array([u_r]), 1 / 240, 5, m, inertia, m * d)
    with np.errstate(all='ignore'):
        ref = dyn.integrate_hold_numpy(state, *args)
    _check(dyn.integrate_hold_c(state, *args), ref)


def _ulps(a, ref):
    """|a - ref| in units of the last place of ref (elementwise)."""
    return np.abs(a - ref) / np.spacing(np.abs(ref))


def _sincos(x):
    s, c = np.empty_like(x), np.empty_like(x)
    dyn._plant.sincos(x, s, c)
    return s, c


def _libm(x):
    """libm's (sin, cos) of each value (math.sin, math.cos; NaN for inf and NaN)."""
    vals = [q if math.isfinite(q) else math.nan for q in x.tolist()]
    return np.array([math.sin(q) for q in vals]), np.array([math.cos(q) for q in vals])


@needs_c
def _near_multiples_of_half_pi(limit):
    """The doubles next to k pi/2 (k pi/2 rounded and its 3 neighbours each side), where a
    reduction short of precision loses everything."""
    k = np.arange(-int(limit / (np.pi / 2)), int(limit / (np.pi / 2)) + 1)
    base = k * (np.pi / 2)
    out = [base]
    up = down = base
    for _ in range(3):
        up = np.nextafter(up, np.inf)
        down = np.nextafter(down, -np.inf)
        out += [up, down]
    x = np.concatenate(out)
    return x[np.abs(x) <= limit]


@pytest.mark.parametrize('limit', [1.0, 1e3, 1e5])
@pytest.mark.parametrize('where', ['random', 'near k pi/2'])
def test_fast_trig_within_one_ulp_of_libm(limit, where):
    if where == 'random':
        x = np.random.default_rng(9).uniform(-limit, limit, 200001)
    else:
        x = _near_multiples_of_half_pi(limit)
    ulp = 1.0
    s, c = _sincos(x)
    ls, lc = _libm(x)
    for fast, ref in ((s, ls), (c, lc)):
        err = np.abs(fast - ref) / np.spacing(np.abs(ref))
        assert err.max() <= ulp
        if where == 'random':
            assert np.mean(err > 0) < 0.1      # mostly the same bits


@needs_c
def test_fast_trig_outside_its_range_uses_libm():
    x = np.array([2e5, -3e7, 1e300, np.inf, -np.inf, np.nan, -1e5 - 1.0, 0.25, 7.0, -0.0])
    s, c = _sincos(x)
    ls, lc = _libm(x)
    big = ~(np.abs(x) <= 1e5)
    np.testing.assert_array_equal(s[big], ls[big])
    np.testing.assert_array_equal(c[big], lc[big])
    np.testing.assert_allclose(s[~big], ls[~big], rtol=2.3e-16, atol=0)
    np.testing.assert_allclose(c[~big], lc[~big], rtol=2.3e-16, atol=0)
    # the plant kernel takes the same path: a lane out of range next to lanes in range
    n = x.size
    state = dyn.make_state(np.zeros(n), np.zeros(n), x, np.ones(n), np.zeros(n))
    zero, one = np.zeros(n), np.ones(n)
    fast = dyn.integrate_hold_c(state, zero, zero, 0.01, 1, one, one, zero)
    with np.errstate(all='ignore'):
        ref = dyn.integrate_hold_numpy(state, zero, zero, 0.01, 1, one, one, zero)
    if BIT_EXACT:       # numpy's cos/sin are libm's here: the same bits
        np.testing.assert_array_equal(fast[:, big], ref[:, big])
    np.testing.assert_allclose(fast[:, ~big], ref[:, ~big], rtol=REL, atol=ABS)


@needs_c
def test_c_kernel_rejects_bad_buffers():
    state = np.zeros((2, 6, 4))
    u = np.zeros((2, 4))
    p = np.ones(4)
    out = np.empty_like(state)
    with pytest.raises(ValueError):
        dyn._plant.integrate_hold(state, out, u, u, np.ones(3), p, p, 4, 0.1, 0.05, 0.1 / 6, 1)
    with pytest.raises(TypeError):
        dyn._plant.integrate_hold(state, out.astype(np.float32), u, u, p, p, p, 4, 0.1, 0.05,
                                  0.1 / 6, 1)
    with pytest.raises(ValueError):
        dyn.integrate_hold_c(np.zeros((2, 5, 4)), u, u, 0.1, 1, p, p, p)


def test_dispatch_follows_kernel(monkeypatch):
    """integrate_hold is the C kernel when built, the numpy form when the module is gone."""
    rng = np.random.default_rng(2)
    state = dyn.make_state(*(rng.normal(size=(3, 4)) for _ in range(5)))
    args = (rng.normal(size=(3, 4)), rng.normal(size=(3, 4)), 1 / 240, 5,
            np.array([6.7, 3.4, 3.4, 4.2]), np.array([.1, .4, .075, .2]),
            np.array([.67, .85, .408, .315]))
    ref = dyn.integrate_hold_numpy(state, *args)
    _check(dyn.integrate_hold(state, *args), ref)
    if dyn._plant is not None:
        np.testing.assert_array_equal(dyn.integrate_hold(state, *args),
                                      dyn.integrate_hold_c(state, *args))
    monkeypatch.setattr(dyn, '_plant', None)
    np.testing.assert_array_equal(dyn.integrate_hold(state, *args), ref)
    with pytest.raises(RuntimeError):
        dyn.integrate_hold_c(state, *args)


FALLBACK = '''
import sys
sys.modules['pbc_formation.core._plant'] = None     # the extension cannot be imported
from pbc_formation.core import dynamics as dyn
from pbc_formation.core.config import load_config
from pbc_formation.core.scenario import simulate_batch
assert dyn.PLANT_KERNEL == 'numpy', dyn.PLANT_KERNEL
assert sys.argv[2] == 'env' or dyn._plant is None
cfg = load_config(sys.argv[1])
res = simulate_batch(cfg, 'apbvc', [0.8, 0.2], [0, 1], 0.5, record=False)
print(dyn.PLANT_KERNEL, res.meta['plant'], res.summaries[0]['phi_final'])
'''


@pytest.mark.parametrize('how', ['missing', 'env'])
def test_fallback_without_extension(how, tmp_path):
    """No module (or PBC_FORMATION_PLANT=numpy): the numpy plant, no error, same results."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO)] + [
        p for p in os.environ.get('PYTHONPATH', '').split(os.pathsep) if p]))
    code = FALLBACK
    if how == 'env':
        env['PBC_FORMATION_PLANT'] = 'numpy'
        code = code.replace("sys.modules['pbc_formation.core._plant'] = None", 'pass')
    config = str(REPO / 'config' / 'thesis_sim.yaml')
    proc = subprocess.run([sys.executable, '-c', code, config, how], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    kernel, meta, phi = proc.stdout.split()
    assert kernel == meta == 'numpy'
    from pbc_formation.core.config import load_config
    from pbc_formation.core.scenario import simulate_batch
    here = simulate_batch(load_config(REPO / 'config' / 'thesis_sim.yaml'), 'apbvc',
                          [0.8, 0.2], [0, 1], 0.5, record=False)
    assert here.meta['plant'] == dyn.PLANT_KERNEL
    if dyn.PLANT_KERNEL == 'numpy':
        assert float(phi) == here.summaries[0]['phi_final']
    else:
        assert float(phi) == pytest.approx(here.summaries[0]['phi_final'], rel=1e-9)

"""The thesis table reproduced headless (issue 2, acceptance 2-6).

Each case runs a batch of seeds through the core's batch axis. Figures are printed
(``pytest -s``) so that the run itself documents what was measured.
"""

from pathlib import Path

import numpy as np
import pytest

from pbc_formation.core.config import load_config
from pbc_formation.core.scenario import simulate_batch

CONFIG = Path(__file__).resolve().parents[1] / 'config'
SEEDS = list(range(10))


@pytest.fixture(scope='module')
def thesis():
    return load_config(CONFIG / 'thesis_sim.yaml')


class _Slice:
    """One uncertainty's share of a batched run (same fields as SimResult)."""

    def __init__(self, res, sl):
        self.t = res.t
        self.series = {k: v[:, sl] for k, v in res.series.items()}
        self.summaries = res.summaries[sl]


@pytest.fixture(scope='module')
def runs(thesis):
    """APBVC and RPBSC, seeds 0-9 x U in {0.2, 0.8, -0.8}, 30 s: one batch of 30 per scheme."""
    out = {}
    us = (0.2, 0.8, -0.8)
    n = len(SEEDS)
    for scheme in ('apbvc', 'rpbsc'):
        res = simulate_batch(thesis, scheme, np.repeat(us, n), SEEDS * len(us), 30.0)
        for k, u in enumerate(us):
            out[scheme, u] = _Slice(res, slice(k * n, (k + 1) * n))
    return out


@pytest.mark.parametrize('scheme', ['apbvc', 'rpbsc'])
@pytest.mark.parametrize('u', [0.2, 0.8, -0.8])
def test_adaptive_and_robust_converge(runs, scheme, u):
    res = runs[scheme, u]
    conv = [s for s in res.summaries if s['converged'] and s['t_conv'] <= 30.0]
    t_conv = [s['t_conv'] for s in conv]
    errors = [s['formation_error_m'] for s in conv]
    print(f'\n{scheme} U={u:+.1f}: {len(conv)}/10 converged, t_conv median '
          f'{np.median(t_conv):.1f} s max {max(t_conv):.1f} s, final error max '
          f'{max(errors) * 1e3:.3f} mm')
    assert len(conv) >= 9
    assert max(errors) < 1e-3


@pytest.mark.parametrize('scheme', ['pbvc', 'pbsc'])
def test_nominal_schemes_keep_steady_state_error(thesis, scheme):
    res = simulate_batch(thesis, scheme, [0.8] * len(SEEDS), SEEDS, 60.0)
    phi = res.series['phi']
    phi_stop = res.summaries[0]['phi_stop']
    err = np.median([s['formation_error_m'] for s in res.summaries])
    print(f'\n{scheme} U=+0.8: min phi over 60 s {np.min(phi):.3e} (phi_stop {phi_stop:g}), '
          f'final error median {err * 1e3:.2f} mm')
    assert not any(s['converged'] for s in res.summaries)
    assert np.min(phi) > 10 * phi_stop


def test_apbvc_energy_balance(runs):
    for u in (0.2, 0.8, -0.8):
        res = runs['apbvc', u]
        v0 = np.array([s['energy']['V0'] for s in res.summaries])
        worst = np.max(np.abs(res.series['residual']) / v0)
        print(f'\napbvc U={u:+.1f}: max |V - V(0) + D| / V(0) = {100 * worst:.3f} %')
        assert worst <= 0.01


def test_rpbsc_energy_leak(runs):
    for u in (0.2, 0.8, -0.8):
        res = runs['rpbsc', u]
        worst = max(s['energy']['max_leak'] / s['energy']['V0'] for s in res.summaries)
        print(f'\nrpbsc U={u:+.1f}: max leak / V(0) = {100 * worst:.3f} %')
        assert worst <= 0.01


def test_apbvc_estimates_theta(runs, thesis):
    theta = thesis.fleet.theta
    for u in (0.2, 0.8, -0.8):
        res = runs['apbvc', u]
        rel = np.abs(res.series['theta_hat'] / theta - 1.0)        # (K, B, N)
        worst_final = np.max(rel[-1])
        bad = np.any(rel > 0.05, axis=-1)                          # (K, B)
        last_bad = np.array([np.max(np.nonzero(bad[:, b])[0], initial=-1)
                             for b in range(bad.shape[1])])
        t_within = res.t[np.minimum(last_bad + 1, len(res.t) - 1)]
        print(f'\napbvc U={u:+.1f}: final max |Theta_hat/Theta - 1| = {100 * worst_final:.2f} %, '
              f'within 5 % from t = {np.median(t_within):.1f} s (median), '
              f'{np.max(t_within):.1f} s (max)')
        assert worst_final <= 0.05


@pytest.mark.parametrize('name', ['hexagon_complete', 'hexagon_path'])
@pytest.mark.parametrize('scheme', ['apbvc', 'rpbsc'])
def test_six_robots(name, scheme):
    cfg = load_config(CONFIG / f'{name}.yaml')
    assert cfg.fleet.n == 6
    res = simulate_batch(cfg, scheme, [0.8] * 3, [0, 1, 2], 60.0)
    t_conv = [s['t_conv'] for s in res.summaries]
    print(f'\n{name} {scheme}: t_conv {t_conv}')
    assert all(s['converged'] for s in res.summaries)
    assert max(s['formation_error_m'] for s in res.summaries) < 1e-3


@pytest.mark.parametrize('scheme', ['apbvc', 'rpbsc'])
def test_experiment_with_noise(scheme):
    cfg = load_config(CONFIG / 'thesis_experiment.yaml')
    assert cfg.values['mocap.position_noise'] > 0 and cfg.values['velocity.source'] == \
        'differentiate'
    res = simulate_batch(cfg, scheme, [0.8] * 6, list(range(6)), 40.0)
    err = [s['formation_error_m'] for s in res.summaries]
    print(f'\nexperiment {scheme} U=+0.8: terminal error [cm] '
          f'{[round(e * 100, 2) for e in err]}, t_conv {[s["t_conv"] for s in res.summaries]}')
    assert all(s['converged'] for s in res.summaries)
    assert max(err) < 0.01


def test_batch_equals_single(thesis):
    """A scenario in a batch gives the same result as run alone."""
    batch = simulate_batch(thesis, 'rpbsc', [0.8, -0.8, 0.2], [3, 4, 5], 5.0)
    for i, (u, s) in enumerate([(0.8, 3), (-0.8, 4), (0.2, 5)]):
        one = simulate_batch(thesis, 'rpbsc', [u], [s], 5.0)
        np.testing.assert_allclose(batch.series['phi'][:, i], one.series['phi'][:, 0],
                                   rtol=1e-9, atol=1e-12)


def test_divergence_is_flagged_and_isolated(thesis):
    """A blown-up scenario is reported as diverged and does not disturb the others."""
    cfg = thesis.with_overrides(**{'time_varying.b_s': 1e5})   # ZOH-unstable damping
    res = simulate_batch(cfg, 'pbvc', [0.8, 0.8], [0, 1], 3.0)
    assert all(s['diverged'] for s in res.summaries)
    ok = simulate_batch(thesis, 'pbvc', [0.8], [0], 3.0)
    assert not ok.summaries[0]['diverged']

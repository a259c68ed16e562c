"""The thesis experiment's qualitative claims on the lab model (config/thesis_experiment_lab.yaml;
docs/results.md has the full table over 10 seeds, ``make results``).

On seeds of their own (not those of the table), 20 s runs at low and high uncertainty
(U = 0.3 / 0.7 on m, I and d): the nominal time-varying scheme floats (never converges) with
an average formation error of the thesis' order (3.58 / 4.60 cm within a factor 1.5), the
adaptive one converges with a terminal error below 1 cm; RPBSC converges below 1 cm.
"""

from pathlib import Path

import pytest

from pbc_formation.core.config import load_config
from pbc_formation.core.scenario import simulate_batch

LAB = Path(__file__).resolve().parents[1] / 'config' / 'thesis_experiment_lab.yaml'
US = [0.3, 0.7]
SEEDS = [101, 102]
THESIS_MEAN_CM = {'pbvc': (3.58, 4.60)}


@pytest.fixture(scope='module')
def lab():
    return load_config(LAB)


def _runs(cfg, scheme, duration=20.0):
    res = simulate_batch(cfg, scheme, US * len(SEEDS), [s for s in SEEDS for _ in US],
                         duration, record=False)
    print(f'\nlab {scheme}: ' + ', '.join(
        f"U={s['uncertainty']:g} seed {s['seed']}: conv {s['converged']} t_conv {s['t_conv']} "
        f"mean {100 * s['mean_error_m']:.2f} cm terminal {100 * s['formation_error_m']:.2f} cm"
        for s in res.summaries))
    return res.summaries


def test_lab_model_is_the_thesis_experiment(lab):
    v = lab.values
    assert v['time_varying.k_s'] == 65.0 and v['switching.k_s'] == 75.0
    assert v['time_varying.phi_stop'] == 0.01 == v['switching.phi_stop']
    assert v['mocap.position_noise'] > 0 and v['velocity.source'] == 'differentiate'
    assert v['control_rate'] == 240.0 and v['uncertainty_scope'] == 'parameters'


def test_nominal_time_varying_floats(lab):
    for s in _runs(lab, 'pbvc'):
        low, high = THESIS_MEAN_CM['pbvc']
        thesis = low if s['uncertainty'] == US[0] else high
        assert not s['converged'] and not s['reached'], s
        assert thesis / 1.5 <= 100 * s['mean_error_m'] <= 1.5 * thesis, s


def test_adaptive_converges(lab):
    for s in _runs(lab, 'apbvc'):
        assert s['converged'] and s['formation_error_m'] < 0.01, s
        assert s['t_conv'] <= 8.0 * 1.5, s     # the thesis: about 8 s


def test_nominal_switching_floats_and_robust_converges(lab):
    """30 s: RPBSC converges below 1 cm; PBSC never converges and its average error is at
    least of the thesis' order (3.44 cm / 1.5; at 30 s some runs are still far off, and
    over 10 seeds at 40 s its error ranges 1.4-7.7 cm, docs/results.md)."""
    for s in _runs(lab, 'rpbsc', 30.0):
        assert s['converged'] and s['formation_error_m'] < 0.01, s
    for s in _runs(lab, 'pbsc', 30.0):
        assert not s['converged'], s
        assert 100 * s['mean_error_m'] >= 3.44 / 1.5, s

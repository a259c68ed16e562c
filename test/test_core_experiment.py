"""The thesis experiment's qualitative claims on the lab model (config/thesis_experiment_lab.yaml;
docs/results.md has the full table over 10 seeds, ``make results``), and its start model.

On seeds of their own (not those of the table), runs at low and high uncertainty (U = 0.3 /
0.7 on m, I and d) from the lab's start (the robots placed by hand on marked poses, a
placement error per seed): the nominal schemes float (never reach phi_stop) with an average
formation error within a factor 1.5 of the thesis' (PBVC 3.58 / 4.60 cm, PBSC 3.44 / 4.75
cm); the adaptive and robust ones converge with a terminal error below 1 cm and t_conv within
a factor 1.5 of the thesis' (about 8 s and 17 s).
"""

from pathlib import Path

import numpy as np
import pytest

from pbc_formation.core.config import Config, load_config
from pbc_formation.core.errors import ConfigError
from pbc_formation.core.scenario import simulate_batch

ROOT = Path(__file__).resolve().parents[1]
LAB = ROOT / 'config' / 'thesis_experiment_lab.yaml'
US = [0.3, 0.7]
SEEDS = [101, 102]
# thesis Sec. 5.2: the nominal schemes' average error [cm] (low, high), the others' t_conv [s]
THESIS_MEAN_CM = {'pbvc': (3.58, 4.60), 'pbsc': (3.44, 4.75)}
THESIS_T_CONV = {'apbvc': 8.0, 'rpbsc': 17.0}


@pytest.fixture(scope='module')
def lab():
    return load_config(LAB)


def _runs(cfg, scheme, duration):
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
    assert 'initial_x' in v and min(v['initial_jitter']) > 0   # the lab's start, per seed


def test_start_is_the_marked_poses_with_a_placement_error_per_seed(lab):
    """initial_jitter [s_p, s_th]: each seed moves the given poses by normal errors of those
    standard deviations (x, y: s_p; yaw: s_th); the same seed, the same start; without it,
    the poses as given whatever the seed."""
    v = lab.values
    given = np.array([v['initial_x'], v['initial_y'], v['initial_yaw']])
    s_p, s_th = v['initial_jitter']
    starts = np.array([lab.initial_poses(s) for s in range(400)])     # (400, 3, N)
    dev = starts - given
    for row, std in ((0, s_p), (1, s_p), (2, s_th)):
        assert abs(dev[:, row].mean()) < 0.2 * std, (row, dev[:, row].mean())
        assert 0.9 * std < dev[:, row].std() < 1.1 * std, (row, dev[:, row].std())
    assert abs(np.corrcoef(dev[:, 0].ravel(), dev[:, 1].ravel())[0, 1]) < 0.1
    np.testing.assert_array_equal(np.array(lab.initial_poses(7)), starts[7])
    assert not np.allclose(starts[7], starts[8])
    exact = {k: val for k, val in v.items() if k != 'initial_jitter'}
    exact_cfg = Config(exact)
    for s in (0, 7):
        np.testing.assert_array_equal(np.array(exact_cfg.initial_poses(s)), given)
    # the loop starts from these poses (the first recorded state: one control period later)
    res = simulate_batch(lab, 'pbvc', [0.3, 0.3], [7, 8], 0.02)
    for b, s in enumerate((7, 8)):
        x0, y0, _ = lab.initial_poses(s)
        np.testing.assert_allclose(res.series['x'][0, b], x0, atol=2e-3)
        np.testing.assert_allclose(res.series['y'][0, b], y0, atol=2e-3)


@pytest.mark.parametrize('change', [
    {'initial_jitter': [0.02, 0.035, 0.0]},             # not two values
    {'initial_jitter': [-0.02, 0.035]},                 # a negative deviation
    {'initial_jitter': [0.02, float('nan')]},
])
def test_bad_placement_error_refused(change):
    with pytest.raises(ConfigError, match='^initial_jitter'):
        load_config(LAB, **change)


def test_placement_error_needs_given_poses():
    with pytest.raises(ConfigError, match='^initial_jitter'):
        load_config(ROOT / 'config' / 'thesis_sim.yaml', initial_jitter=[0.02, 0.035])


def test_nominal_time_varying_floats(lab):
    for s in _runs(lab, 'pbvc', 20.0):
        low, high = THESIS_MEAN_CM['pbvc']
        thesis = low if s['uncertainty'] == US[0] else high
        assert not s['converged'] and not s['reached'], s
        assert thesis / 1.5 <= 100 * s['mean_error_m'] <= 1.5 * thesis, s


def test_adaptive_converges(lab):
    for s in _runs(lab, 'apbvc', 20.0):
        assert s['converged'] and s['formation_error_m'] < 0.01, s
        t = THESIS_T_CONV['apbvc']
        assert t / 1.5 <= s['t_conv'] <= t * 1.5, s


def test_nominal_switching_floats_and_robust_converges(lab):
    """RPBSC over 25 s (it converges at 13-18 s); PBSC over 40 s, the table's duration (its
    average error is that of the last 10 s, and it still falls: docs/results.md)."""
    for s in _runs(lab, 'rpbsc', 25.0):
        assert s['converged'] and s['formation_error_m'] < 0.01, s
        t = THESIS_T_CONV['rpbsc']
        assert t / 1.5 <= s['t_conv'] <= t * 1.5, s
    for s in _runs(lab, 'pbsc', 40.0):
        low, high = THESIS_MEAN_CM['pbsc']
        thesis = low if s['uncertainty'] == US[0] else high
        assert not s['converged'] and not s['reached'], s
        assert thesis / 1.5 <= 100 * s['mean_error_m'] <= 1.5 * thesis, s

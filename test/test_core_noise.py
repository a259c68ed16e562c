"""The supervisor under declared mocap noise (core/noise.py), issue 6.

The allowances are checked by Monte Carlo against their formulas (sample sizes and the
tolerances they allow are stated at each check); whole runs of the thesis configuration
with 0.5 mm / 0.1 deg pose noise stop and converge with the thesis tolerances.
"""

from pathlib import Path

import numpy as np
import pytest

from pbc_formation.core.config import load_config
from pbc_formation.core.formation import (Formation, ManifoldDistance, edges_for, laplacian,
                                          potential, shape_offsets)
from pbc_formation.core.noise import NOISE_FILTER_S, noise_allowance, widen_for_noise
from pbc_formation.core.scenario import simulate

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / 'config' / 'thesis_sim.yaml'
SIGMA_P, SIGMA_Y = 0.0005, float(np.radians(0.1))
NOISE = {'mocap.position_noise': SIGMA_P, 'mocap.yaw_noise': SIGMA_Y}
DT = 1.0 / 240.0


def _formation(n, graph):
    return Formation(laplacian(n, edges_for(graph, n)), *shape_offsets('polygon', n, 1.0))


def _averaged_noise(rng, a, shape, frames):
    """Exponential averages (gain a) of white unit noise, sampled once they are stationary:
    returns (frames, *shape)."""
    f = rng.normal(size=shape)
    out = np.empty((frames,) + shape)
    for _ in range(int(10 / a)):               # burn-in: 10 time constants
        f += a * (rng.normal(size=shape) - f)
    for k in range(frames):
        f += a * (rng.normal(size=shape) - f)
        out[k] = f
    return out


def test_zero_noise_changes_nothing():
    cfg = load_config(SIM, scheme='rpbsc')
    g = cfg.gains()
    assert widen_for_noise(g, cfg.formation.lap, 0.0, 0.0, DT) is g
    assert (g.phi_stop, g.delta_m, g.heading_tol, g.pose_filter, g.phi_bias) == \
        (2e-5, 1e-4, 1e-3, 1.0, 0.0)


@pytest.mark.parametrize('n,graph', [(4, 'ring'), (6, 'complete'), (5, 'path')])
def test_allowances_match_monte_carlo(n, graph):
    rng = np.random.default_rng(7)
    form = _formation(n, graph)
    k_s, phi_stop = 200.0, 2e-5
    al = noise_allowance(form.lap, k_s, phi_stop, SIGMA_P, SIGMA_Y, DT)
    assert al.pose_filter == pytest.approx(1.0 - np.exp(-DT / NOISE_FILTER_S))
    a = al.pose_filter
    shrink = np.sqrt(a / (2.0 - a))
    # 4000 correlated samples of 64 independent streams: the average's std is
    # sigma sqrt(a / (2 - a)) to 2 %
    batch = 64
    f = _averaged_noise(rng, a, (batch, 2, n), 4000)
    assert np.std(f) == pytest.approx(shrink, rel=0.02)
    # the potential of the averaged noise alone: mean k_s s^2 tr L (phi_bias + m less m)
    # and std k_s s^2 sqrt(tr L^2), to 5 % / 10 % over 256000 correlated samples
    s_p = SIGMA_P * shrink
    nx, ny = f[:, :, 0, :] * SIGMA_P, f[:, :, 1, :] * SIGMA_P
    phi = potential(nx + form.ox, ny + form.oy, form.ox, form.oy, form.lap, k_s)
    tr1, tr2 = np.trace(form.lap), np.trace(form.lap @ form.lap)
    assert np.mean(phi) == pytest.approx(al.phi_bias, rel=0.05)
    assert al.phi_bias == pytest.approx(k_s * s_p ** 2 * tr1)
    assert np.std(phi) == pytest.approx(k_s * s_p ** 2 * np.sqrt(tr2), rel=0.10)
    # the manifold distance of the noise alone: under the allowance in >= 99 % of frames
    # (z = 3 on a chi with rank L = N - 1 degrees of freedom: 99.7 % nominal)
    dist = ManifoldDistance(form.lap, (0.0, np.pi / 2))
    d = dist(nx @ form.lap, ny @ form.lap, np.zeros(nx.shape[:-1], dtype=int))
    assert np.mean(d <= al.dist) >= 0.99
    assert al.heading == pytest.approx(3.0 * SIGMA_Y * shrink)
    # a formation at rest at phi = phi_stop: the de-biased average is within m of it in
    # >= 99 % of frames
    ex = rng.normal(size=n)
    ex -= ex.mean()
    scale = np.sqrt(2 * phi_stop / (k_s * ex @ form.lap @ ex))
    x_true = form.ox + scale * ex
    phi_true = potential(x_true, form.oy, form.ox, form.oy, form.lap, k_s)
    assert phi_true == pytest.approx(phi_stop)
    meas = potential(x_true + nx, form.oy + ny, form.ox, form.oy, form.lap, k_s)
    assert np.mean(np.abs(meas - al.phi_bias - phi_true) <= al.phi_margin) >= 0.99


def test_noise_allowance_false_keeps_the_raw_tests():
    g = load_config(SIM, scheme='rpbsc', noise_allowance=False, **NOISE).gains()
    assert (g.phi_stop, g.delta_m, g.heading_tol, g.pose_filter, g.phi_bias) == \
        (2e-5, 1e-4, 1e-3, 1.0, 0.0)


def test_config_widens_the_thesis_tolerances_for_its_noise():
    cfg = load_config(SIM, scheme='rpbsc', **NOISE)
    g = cfg.gains()
    al = noise_allowance(cfg.formation.lap, 200.0, 2e-5, SIGMA_P, SIGMA_Y, DT)
    assert g.pose_filter == al.pose_filter < 1.0
    assert g.phi_stop == pytest.approx(2e-5 + al.phi_margin)
    assert g.phi_bias == pytest.approx(al.phi_bias - al.phi_margin)
    assert g.delta_m == pytest.approx(1e-4 + al.dist)
    assert g.heading_tol == pytest.approx(1e-3 + al.heading)
    # the widened thresholds stay of the order of the thesis ones (the average is what
    # makes the thesis tolerances usable: per frame the noise alone gives phi ~ 4e-4 J)
    assert g.phi_stop < 5 * 2e-5
    assert g.delta_m < 5e-4 and g.heading_tol < 2e-3


@pytest.mark.parametrize('scheme', ['apbvc', 'rpbsc'])
def test_noisy_thesis_runs_stop_and_converge(scheme):
    """Before the noise allowance RPBSC never stopped here (measured phi >= 4e-4 J > phi_stop
    on every frame; headings never within 1e-3 rad): it kept switching."""
    quiet = simulate(load_config(SIM, scheme=scheme, duration=30.0)).summaries[0]
    noisy = simulate(load_config(SIM, scheme=scheme, duration=30.0, **NOISE)).summaries[0]
    print(f'\n{scheme}: quiet t_conv {quiet["t_conv"]} s, {quiet["switches"]} switches; '
          f'noisy t_conv {noisy["t_conv"]} s, t_stop {noisy["t_stop"]} s, '
          f'{noisy["switches"]} switches, phi_final {noisy["phi_final"]:.2e} J '
          f'(phi_stop {noisy["phi_stop"]:.2e}), error {noisy["formation_error_m"] * 1e3:.2f} mm')
    assert noisy['converged'] and noisy['stopped']
    assert noisy['phi_final'] <= noisy['phi_stop']
    assert noisy['formation_error_m'] < 1e-3
    assert noisy['t_conv'] < quiet['t_conv'] + 5.0
    assert noisy['switches'] <= quiet['switches'] + 3

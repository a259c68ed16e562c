"""The thesis-style figures read as they should: legends where there are several robots, a
Theta_hat axis that shows the convergence, the energy legend off the curves, one colour per
run in ``compare.png`` (its phi_stop line too) and the formation error on a log scale."""

import numpy as np
import pytest

from pbc_formation.bag import plots


def _trace(n=3, k=600, transient=30.0, scheme='APBVC'):
    t = np.linspace(0.0, 30.0, k)
    true = np.linspace(0.3, 0.85, n)
    # estimates swing by +-transient in the first seconds, then settle on the true values
    theta = true + transient * np.exp(-t / 2.0)[:, None] * np.sin(3 * t)[:, None]
    phi = 1e3 * np.exp(-t)
    x = np.cos(t)[:, None] + np.arange(n)
    return {'t': t, 'x': x, 'y': np.sin(t)[:, None] + 0 * x, 'th': np.tile(t[:, None], (1, n)),
            'theta_hat': theta, 'theta_true': true,
            'phi': phi, 'V': phi, 'D': 1e3 - phi,
            'phi_stop': 1e-5 if scheme == 'APBVC' else 2e-5,
            'edges': [(0, 1), (1, 2)], 'robots': [f'r{i}' for i in range(n)],
            'error': 1e-2 * np.exp(-t / 3), 'title': scheme}


@pytest.fixture
def figures(monkeypatch):
    saved = []

    def keep(fig, path):
        saved.append(fig)
        return path
    monkeypatch.setattr(plots, '_save', keep)
    yield saved
    import matplotlib.pyplot as plt
    for fig in saved:
        plt.close(fig)


def test_settled_limits_clip_the_transient_only():
    tr = _trace()
    lo, hi = plots.settled_limits(tr['t'], tr['theta_hat'], tr['theta_true'])
    assert lo < 0.3 and hi > 0.85           # the true values and the settled estimates show
    assert hi - lo < 1.5                    # the +-30 kg m transient does not set the range
    calm = _trace(transient=0.01)
    assert plots.settled_limits(calm['t'], calm['theta_hat'], calm['theta_true']) is None
    assert plots.settled_limits([0.0, 1.0], np.zeros((2, 1))) is None


def test_run_figure_legends_and_theta_axis(figures):
    plots.plot_run(_trace(), 'unused.png')
    (fig,) = figures
    axes = np.array(fig.axes).reshape(3, 2)
    for ax in (axes[0, 1], axes[1, 0], axes[2, 0]):          # x-positions, headings, Theta_hat
        labels = [t.get_text() for t in ax.get_legend().get_texts()]
        assert labels == ['r0', 'r1', 'r2'], labels
    lo, hi = axes[2, 0].get_ylim()
    assert lo > -1 and hi < 2 and 'clipped' in axes[2, 0].get_title()
    assert 'formation potential' in axes[1, 1].get_title()
    energy = axes[2, 1]
    box = energy.get_legend().get_bbox_to_anchor().transformed(energy.transAxes.inverted())
    assert box.y1 <= 0, 'the energy legend is below the axes, off the curves'


def test_compare_figure_colours_and_log_error(figures):
    plots.plot_compare([_trace(scheme='APBVC'), _trace(scheme='RPBSC')], 'unused.png')
    (fig,) = figures
    phi_ax, err_ax = fig.axes
    assert err_ax.get_yscale() == 'log' and phi_ax.get_yscale() == 'log'
    runs = [line for line in phi_ax.get_lines() if line.get_label() in ('APBVC', 'RPBSC')]
    stops = [line for line in phi_ax.get_lines() if line.get_linestyle() == '--']
    assert len(runs) == 2 and len(stops) == 2
    assert runs[0].get_color() != runs[1].get_color()
    assert [s.get_color() for s in stops] == [r.get_color() for r in runs]
    assert 'formation potential' in phi_ax.get_title()
    assert err_ax.get_ylabel() == 'formation error [mm]'
    ys = err_ax.get_lines()[0].get_ydata()
    assert ys[0] == pytest.approx(10.0)                       # 1 cm shown as 10 mm

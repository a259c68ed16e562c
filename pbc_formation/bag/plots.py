"""Thesis-style plots (Figs. 5.2-5.17) from a run trace.

A trace is a dict of arrays for one scenario: ``t`` (K,) [s]; ``x``, ``y``, ``th``,
``theta_hat`` (K, N); ``phi``, ``V``, ``D`` (K,); scalars ``theta_true`` (N,),
``ox``, ``oy`` (N,) desired offsets, ``edges`` list of (i, j), ``phi_stop``, ``title``.
Optional ``residual`` (K,) is the audited balance V - V(0) + D (default: computed from V and
D). Series recorded at another rate may carry their own time axes: ``phi_t``, ``theta_t`` and
``energy_t`` (default ``t``). A panel whose series is missing (``theta_hat`` or ``V``/``D``
None) says so on the panel, and :func:`plot_run` returns normally but lists it in
``missing_panels(trace)``, so a caller can say the figure is incomplete.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ['plot_run', 'plot_compare', 'missing_panels', 'settled_limits']


def _polygon(ax, x, y, edges, style, label=None):
    for k, (i, j) in enumerate(edges):
        ax.plot([x[i], x[j]], [y[i], y[j]], style, lw=1.2, label=label if k == 0 else None)


def missing_panels(trace: dict) -> list[str]:
    """Names of the panels :func:`plot_run` cannot draw from ``trace``."""
    out = []
    if trace.get('theta_hat') is None:
        out.append('Theta_hat')
    if trace.get('V') is None or trace.get('D') is None:
        out.append('energy audit')
    return out


def settled_limits(t, values, true=None):
    """y-limits (lo, hi) that show where the series ``values`` (K, N) settle: the 2nd and
    98th percentiles of the second half of the run (t >= t_end / 2), with the ``true``
    values, widened by a quarter of their span on each side. None when the whole series
    already fits (nothing to clip) or there is nothing to go by."""
    t = np.asarray(t, dtype=float)
    values = np.asarray(values, dtype=float)
    if values.ndim != 2 or len(t) < 4 or len(t) != len(values):
        return None
    late = values[t >= t[0] + (t[-1] - t[0]) / 2]
    late = late[np.isfinite(late)]
    if late.size == 0:
        return None
    points = [np.percentile(late, 2), np.percentile(late, 98)]
    if true is not None:
        points += [float(v) for v in true]
    lo, hi = min(points), max(points)
    pad = max(0.25 * (hi - lo), 0.05 * max(abs(lo), abs(hi)), 1e-6)
    lo, hi = lo - pad, hi + pad
    finite = values[np.isfinite(values)]
    if finite.size and finite.min() >= lo and finite.max() <= hi:
        return None
    return lo, hi


def _no_data(ax, what):
    ax.text(0.5, 0.5, f'no data: {what}', transform=ax.transAxes, ha='center', va='center',
            color='r')


def _per_robot(ax, t, series, names, ylabel, title):
    """One line per robot of ``series`` (T, N) against ``t``."""
    for i in range(series.shape[1]):
        ax.plot(t, series[:, i], lw=1.0, label=names[i])
    ax.set(xlabel='t [s]', ylabel=ylabel, title=title)
    ax.legend(fontsize=7, loc='best')


def plot_run(trace: dict, path) -> Path:
    """Write a 3x2 figure: trajectories with formation at start and end, x(t), th(t),
    phi(t) on a log scale with phi_stop, Theta_hat(t) against Theta (the y-axis clipped to
    where the estimates settle, :func:`settled_limits`), V(t) and D(t)."""
    t = np.asarray(trace['t'])
    x, y, th = (np.asarray(trace[k]) for k in ('x', 'y', 'th'))
    n = x.shape[1]
    names = trace.get('robots') or [f'robot #{i + 1}' for i in range(n)]
    fig, axes = _pyplot().subplots(3, 2, figsize=(12, 12))
    ax = axes[0, 0]
    for i in range(n):
        ax.plot(x[:, i], y[:, i], lw=1.0, label=names[i])
        ax.plot(x[0, i], y[0, i], 'ko', ms=4)
        ax.plot(x[-1, i], y[-1, i], 'k^', ms=5)
    edges = trace.get('edges') or []
    _polygon(ax, x[0], y[0], edges, 'k:', 'start')
    _polygon(ax, x[-1], y[-1], edges, 'k-', 'end')
    ax.set_aspect('equal', adjustable='datalim')
    ax.set(xlabel='x [m]', ylabel='y [m]', title='trajectories')
    ax.legend(fontsize=7)
    _per_robot(axes[0, 1], t, x, names, 'x [m]', 'x-positions')
    _per_robot(axes[1, 0], t, np.unwrap(th, axis=0), names, 'heading [rad]', 'headings')
    ax = axes[1, 1]
    phi = np.asarray(trace['phi'])
    ax.semilogy(np.asarray(trace.get('phi_t', t)), np.maximum(phi, 1e-300), 'b-', lw=1.0,
                label='phi')
    if trace.get('phi_stop'):
        ax.axhline(trace['phi_stop'], color='r', ls='--', lw=1.0, label='phi_stop')
    ax.set(xlabel='t [s]', ylabel='phi [J]', title='formation potential')
    ax.legend(fontsize=7)
    ax = axes[2, 0]
    title = 'Theta_hat (solid) and true Theta (dashed)'
    if trace.get('theta_hat') is not None:
        th_hat = np.asarray(trace['theta_hat'])
        t_th = np.asarray(trace.get('theta_t', t))
        true = trace.get('theta_true')
        for i in range(n):
            line, = ax.plot(t_th, th_hat[:, i], lw=1.0, label=names[i])
            if true is not None:
                ax.axhline(true[i], color=line.get_color(), ls='--', lw=0.8)
        limits = settled_limits(t_th, th_hat, true)
        if limits is not None:
            ax.set_ylim(*limits)
            title += '\ny-range: second half of the run, transient clipped'
        ax.legend(fontsize=7, loc='best')
    else:
        _no_data(ax, 'Theta_hat')
    ax.set(xlabel='t [s]', ylabel='Theta = m d [kg m]', title=title)
    ax = axes[2, 1]
    if trace.get('V') is not None and trace.get('D') is not None:
        t_e = np.asarray(trace.get('energy_t', t))
        ax.plot(t_e, trace['V'], 'b-', lw=1.0, label='V')
        ax.plot(t_e, trace['D'], 'g-', lw=1.0, label='dissipated D')
        residual = trace.get('residual')
        if residual is None:
            residual = np.asarray(trace['V']) - trace['V'][0] + np.asarray(trace['D'])
        ax.plot(t_e, residual, 'r-', lw=1.0, label='residual V - V(0) + D')
        ax.set_yscale('symlog', linthresh=1e-3)
        # below the axes, so that it never hides a curve
        ax.legend(fontsize=7, loc='upper center', bbox_to_anchor=(0.5, -0.14), ncol=3)
    else:
        _no_data(ax, 'V and dissipation')
    ax.set(xlabel='t [s]', ylabel='energy [J]', title='energy audit')
    missing = missing_panels(trace)
    title = trace.get('title', '')
    if missing:
        title += f"  [INCOMPLETE: no {', '.join(missing)}]"
    fig.suptitle(title)
    return _save(fig, path)


def _pyplot():
    """matplotlib.pyplot on the Agg backend (files only, no display)."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    return plt


def _save(fig, path) -> Path:
    plt = _pyplot()
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def plot_compare(traces: list[dict], path) -> Path:
    """Side-by-side comparison of several runs: phi(t) with each run's phi_stop in the
    run's colour, and the formation error(t) [mm], both on log scales."""
    fig, axes = _pyplot().subplots(1, 2, figsize=(12, 4.5))
    for trace in traces:
        label = trace.get('title', '')
        line, = axes[0].semilogy(np.asarray(trace.get('phi_t', trace['t'])),
                                 np.maximum(np.asarray(trace['phi']), 1e-300), lw=1.0,
                                 label=label)
        if trace.get('phi_stop'):      # each run's phi_stop in the colour of its run
            axes[0].axhline(trace['phi_stop'], color=line.get_color(), ls='--', lw=1.0)
        if trace.get('error') is not None:
            axes[1].semilogy(trace['t'], np.maximum(np.asarray(trace['error']) * 1000, 1e-6),
                             lw=1.0, color=line.get_color(), label=label)
    axes[0].set(xlabel='t [s]', ylabel='phi [J]',
                title='formation potential (phi_stop dashed, colour of its run)')
    axes[1].set(xlabel='t [s]', ylabel='formation error [mm]',
                title='formation error (translation removed, log scale)')
    for ax in axes:
        ax.legend(fontsize=7)
    return _save(fig, path)

"""Thesis-style plots (Figs. 5.2-5.17) from a run trace.

A trace is a dict of arrays for one scenario: ``t`` (K,) [s]; ``x``, ``y``, ``th``,
``theta_hat`` (K, N); ``phi``, ``V``, ``D`` (K,); scalars ``theta_true`` (N,),
``ox``, ``oy`` (N,) desired offsets, ``edges`` list of (i, j), ``phi_stop``, ``title``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ['plot_run']


def _polygon(ax, x, y, edges, style, label=None):
    for k, (i, j) in enumerate(edges):
        ax.plot([x[i], x[j]], [y[i], y[j]], style, lw=1.2, label=label if k == 0 else None)


def plot_run(trace: dict, path) -> Path:
    """Write a 3x2 figure: trajectories with formation at start and end, x(t), th(t),
    phi(t) on a log scale with phi_stop, Theta_hat(t) against Theta, V(t) and D(t)."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    t = np.asarray(trace['t'])
    x, y, th = (np.asarray(trace[k]) for k in ('x', 'y', 'th'))
    n = x.shape[1]
    names = trace.get('robots') or [f'robot {i + 1}' for i in range(n)]
    fig, axes = plt.subplots(3, 2, figsize=(12, 12))
    ax = axes[0, 0]
    for i in range(n):
        ax.plot(x[:, i], y[:, i], lw=1.0, label=names[i])
        ax.plot(x[0, i], y[0, i], 'ko', ms=4)
        ax.plot(x[-1, i], y[-1, i], 'k^', ms=5)
    edges = trace.get('edges') or []
    _polygon(ax, x[0], y[0], edges, 'k:', 'start')
    _polygon(ax, x[-1], y[-1], edges, 'k-', 'end')
    ax.set_aspect('equal', adjustable='datalim')
    ax.set_xlabel('x [m]')
    ax.set_ylabel('y [m]')
    ax.set_title('trajectories')
    ax.legend(fontsize=7)
    ax = axes[0, 1]
    for i in range(n):
        ax.plot(t, x[:, i], lw=1.0, label=names[i])
    ax.set_xlabel('t [s]')
    ax.set_ylabel('x [m]')
    ax.set_title('x-positions')
    ax = axes[1, 0]
    for i in range(n):
        ax.plot(t, np.unwrap(th[:, i]), lw=1.0, label=names[i])
    ax.set_xlabel('t [s]')
    ax.set_ylabel('heading [rad]')
    ax.set_title('headings')
    ax = axes[1, 1]
    phi = np.asarray(trace['phi'])
    ax.semilogy(t, np.maximum(phi, 1e-300), 'b-', lw=1.0, label='phi')
    if trace.get('phi_stop'):
        ax.axhline(trace['phi_stop'], color='r', ls='--', lw=1.0, label='phi_stop')
    ax.set_xlabel('t [s]')
    ax.set_ylabel('phi [J]')
    ax.set_title('navigation potential')
    ax.legend(fontsize=7)
    ax = axes[2, 0]
    if trace.get('theta_hat') is not None:
        th_hat = np.asarray(trace['theta_hat'])
        for i in range(n):
            line, = ax.plot(t, th_hat[:, i], lw=1.0, label=f'{names[i]} estimate')
            if trace.get('theta_true') is not None:
                ax.axhline(trace['theta_true'][i], color=line.get_color(), ls='--', lw=0.8)
    ax.set_xlabel('t [s]')
    ax.set_ylabel('Theta = m d [kg m]')
    ax.set_title('Theta_hat (solid) and true Theta (dashed)')
    ax = axes[2, 1]
    if trace.get('V') is not None:
        ax.plot(t, trace['V'], 'b-', lw=1.0, label='V')
        ax.plot(t, trace['D'], 'g-', lw=1.0, label='dissipated D')
        ax.plot(t, np.asarray(trace['V']) - trace['V'][0] + np.asarray(trace['D']), 'r-',
                lw=1.0, label='residual V - V(0) + D')
        ax.set_yscale('symlog', linthresh=1e-3)
    ax.set_xlabel('t [s]')
    ax.set_ylabel('energy [J]')
    ax.set_title('energy audit')
    ax.legend(fontsize=7)
    fig.suptitle(trace.get('title', ''))
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path

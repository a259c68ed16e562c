"""Core benchmarks (issue 5, items 1-2): one thesis run against scipy's solve_ivp, and a
1000-run sweep on this machine.

1. The thesis scenario (4 robots, APBVC, U = 0.8, seed 0, 30 s, 240 Hz control with
   zero-order hold) with the core, and with a straightforward ``scipy.integrate.solve_ivp``
   (RK45, rtol 1e-6, atol 1e-9) implementation of the same closed loop written here: the
   same control law (the core's controller object) held over each period, the plant
   integrated by solve_ivp from sample to sample. Reports both wall times, their ratio and
   the final phi of each. A single run takes the scalar controller and the loop's float
   audit; the same run with the vector controller and the array audit (``impl='vector'``,
   the path batches take) is timed too, for the ratio in one process.
2. A sweep of 1000 runs (4 robots, 30 s each: 10 seeds x 2 schemes x 50 uncertainties from
   -0.8 to 0.8) over the machine's cores: wall time, runs per second, aggregate real-time
   factor, the workers' CPU time (user + system; less sensitive to other load than the
   wall time) and peak memory (max RSS of the workers and of this process).

Each row names the plant integrator that ran (``plant``):
``pbc_formation.core.dynamics.PLANT_KERNEL`` (``c`` the C kernel, ``numpy`` the reference;
``PBC_FORMATION_PLANT`` chooses).

``PBC_BENCH_SMOKE=1``: 2 s runs and a 16-run sweep (for the test suite; numbers, no targets).
"""

from __future__ import annotations

import os
import resource
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / 'config' / 'thesis_sim.yaml'


def solve_ivp_closed_loop(cfg, scheme, uncertainty, seed, duration):
    """The reference implementation: same controller, plant by solve_ivp (RK45)."""
    from scipy.integrate import solve_ivp

    from pbc_formation.core.controllers import make_controller
    fleet = cfg.fleet
    n = fleet.n
    m, inertia, theta = fleet.mass, fleet.inertia, fleet.theta
    est = cfg.estimates(uncertainty)
    gains = cfg.gains(scheme)
    ctrl = make_controller(scheme, gains, cfg.formation, est.theta, mass_hat=est.mass)
    x, y, th = cfg.initial_poses(seed)
    q = np.concatenate([x, y, th, np.zeros(n), np.zeros(n)])
    dt = cfg.control_period
    steps = int(round(duration / dt))

    def rhs(_t, s, u_s, u_r):
        th_, v_, w_ = s[2 * n:3 * n], s[3 * n:4 * n], s[4 * n:]
        return np.concatenate([v_ * np.cos(th_), v_ * np.sin(th_), w_,
                               (u_s + theta * w_ * w_) / m, (u_r - theta * w_ * v_) / inertia])

    for k in range(steps):
        t = k * dt
        out = ctrl.step(t, q[:n], q[n:2 * n], q[2 * n:3 * n], q[3 * n:4 * n], q[4 * n:], dt)
        sol = solve_ivp(rhs, (t, t + dt), q, method='RK45', rtol=1e-6, atol=1e-9,
                        args=(out.u_s, out.u_r))
        q = sol.y[:, -1]
    return float(cfg.formation.potential(q[:n], q[n:2 * n], gains.k_s))


def bench_single(smoke: bool) -> dict:
    from pbc_formation.core.config import load_config
    from pbc_formation.core.scenario import simulate, simulate_batch
    cfg = load_config(CONFIG)
    duration = 2.0 if smoke else 30.0
    t0 = time.perf_counter()
    res = simulate(cfg, 'apbvc', 0.8, 0, duration)
    ours = time.perf_counter() - t0
    t0 = time.perf_counter()
    phi_ref = solve_ivp_closed_loop(cfg, 'apbvc', 0.8, 0, duration)
    ref = time.perf_counter() - t0
    # the same run with the vector controller and the array audit (batch of one)
    t0 = time.perf_counter()
    arr = simulate_batch(cfg, 'apbvc', [0.8], [0], duration, impl='vector')
    array_loop = time.perf_counter() - t0
    phi = res.summaries[0]['phi_final']
    return {'benchmark': f'single thesis run ({duration:g} s, APBVC, U=0.8)',
            'plant': res.meta['plant'],
            'core_wall_s': ours, 'solve_ivp_wall_s': ref, 'speed-up': ref / ours,
            'phi_final_core': phi, 'phi_final_solve_ivp': phi_ref,
            'array_loop_wall_s': array_loop,
            'phi_final_array_loop': arr.summaries[0]['phi_final'],
            'target': '>= 2x, same phi'}


def bench_sweep(smoke: bool) -> dict:
    from pbc_formation.core.dynamics import PLANT_KERNEL
    from pbc_formation.sweep import run_sweep
    jobs = os.cpu_count() or 1
    if smoke:
        schemes, us, seeds, duration = ['apbvc', 'rpbsc'], [0.8, -0.8], [0, 1, 2, 3], 2.0
    else:
        schemes, us, seeds, duration = ['apbvc', 'rpbsc'], list(np.linspace(-0.8, 0.8, 50)), \
            list(range(10)), 30.0
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    rows, wall = run_sweep(CONFIG, schemes, us, seeds, duration, jobs=jobs)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
    peak = max(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss,
               resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) / 1024.0
    n = len(rows)
    return {'benchmark': f'sweep of {n} runs x {duration:g} s ({jobs} processes)',
            'plant': PLANT_KERNEL,
            'wall_s': wall, 'runs_per_s': n / wall, 'real_time_factor': n * duration / wall,
            'workers_cpu_s': cpu, 'peak_rss_mb': peak,
            'converged': sum(r['converged'] for r in rows),
            'target': '<= 10 s for 1000 runs (>= 3000x real time)'}


def main() -> list:
    smoke = os.environ.get('PBC_BENCH_SMOKE') == '1'
    return [bench_single(smoke), bench_sweep(smoke)]


if __name__ == '__main__':
    from benchmarks.__main__ import format_table
    print(format_table(main()))

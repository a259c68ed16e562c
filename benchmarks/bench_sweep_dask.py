"""A sweep on local processes vs the same sweep on a local Dask cluster (issue 17).

1000 runs (thesis simulation, 4 robots, 30 s each: 10 seeds x 2 schemes x 50 uncertainties
from -0.8 to 0.8), first over ``--jobs 2`` local processes, then over a ``LocalCluster`` of 2
worker processes with one thread each on 127.0.0.1 (the sweep's ``--scheduler`` path: the
same batches, submitted through a ``distributed.Client``). Per mode: the sweep's wall time,
runs per second, the ratio to the local speed, the CPU time of the workers (user + system:
less sensitive to other load on the machine than the wall time), the CPU time of this
process (the client; with a LocalCluster the scheduler runs in it too), and the cluster's
start-up (scheduler, workers, client; not part of the sweep's wall time). ``rows equal``:
the cluster's rows are the local ones, to the last digit.

Where the cluster's overhead goes: start-up (once per cluster, seconds), the tasks' pickling
and the scheduler's round trips (milliseconds per batch; with the default batch, one batch
per worker thread and scheme), and the rows' return (kilobytes).

``PBC_BENCH_SMOKE=1``: a 16-run sweep of 2 s runs (numbers, no targets).
"""

from __future__ import annotations

import os
import resource
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / 'config' / 'thesis_sim.yaml'


def main():
    from distributed import Client, LocalCluster
    from pbc_formation.sweep import _csv_text, run_sweep
    smoke = os.environ.get('PBC_BENCH_SMOKE') == '1'
    us = list(np.linspace(-0.8, 0.8, 4 if smoke else 50))
    seeds = list(range(2 if smoke else 10))
    duration = 2.0 if smoke else 30.0
    args = (CONFIG, ['apbvc', 'rpbsc'], us, seeds, duration)
    me0, kids0 = _cpu(resource.RUSAGE_SELF), _cpu(resource.RUSAGE_CHILDREN)
    local, wall_local = run_sweep(*args, jobs=2)
    cpu_local = _cpu(resource.RUSAGE_CHILDREN) - kids0     # the pool's workers, reaped
    me1 = _cpu(resource.RUSAGE_SELF)
    t0 = time.perf_counter()
    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                           host='127.0.0.1', dashboard_address='127.0.0.1:0',
                           worker_dashboard_address='127.0.0.1:0')
    client = Client(cluster)
    startup = time.perf_counter() - t0
    try:
        before = client.run(_cpu, resource.RUSAGE_SELF)
        me2 = _cpu(resource.RUSAGE_SELF)
        remote, wall_dask = run_sweep(*args, client=client)
        me3 = _cpu(resource.RUSAGE_SELF)
        after = client.run(_cpu, resource.RUSAGE_SELF)
        cpu_dask = sum(after[w] - before[w] for w in after)
    finally:
        client.close()
        cluster.close()
    equal = _csv_text(local, True) == _csv_text(remote, True)
    n = len(local)
    return [
        {'mode': 'local processes (--jobs 2)', 'runs': n, 'wall_s': wall_local,
         'runs_per_s': n / wall_local, 'vs_local': 1.0, 'workers_cpu_s': cpu_local,
         'client_cpu_s': me1 - me0, 'startup_s': 0.0, 'rows_equal': True},
        {'mode': 'Dask LocalCluster (2 workers x 1 thread)', 'runs': n, 'wall_s': wall_dask,
         'runs_per_s': n / wall_dask, 'vs_local': wall_local / wall_dask,
         'workers_cpu_s': cpu_dask, 'client_cpu_s': me3 - me2, 'startup_s': startup,
         'rows_equal': equal},
    ]


def _cpu(who) -> float:
    # user + system CPU seconds of this process (RUSAGE_SELF) or its reaped children
    import resource
    r = resource.getrusage(who)
    return r.ru_utime + r.ru_stime


if __name__ == '__main__':
    from benchmarks.__main__ import format_table
    print(format_table(main()))

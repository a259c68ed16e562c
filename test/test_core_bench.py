"""The core benchmark runs in smoke mode and produces numbers (no targets asserted)."""

import math

from benchmarks import bench_core


def test_bench_core_smoke(monkeypatch):
    monkeypatch.setenv('PBC_BENCH_SMOKE', '1')
    single, sweep = bench_core.main()
    assert single['core_wall_s'] > 0 and single['solve_ivp_wall_s'] > 0
    # the two implementations integrate the same closed loop
    assert math.isclose(single['phi_final_core'], single['phi_final_solve_ivp'], rel_tol=1e-3)
    # scalar controller and float audit against vector and array: the same run to rounding
    assert math.isclose(single['phi_final_core'], single['phi_final_array_loop'], rel_tol=1e-9)
    assert sweep['wall_s'] > 0 and sweep['peak_rss_mb'] > 0
    # the rows name the plant integrator that ran
    from pbc_formation.core.dynamics import PLANT_KERNEL
    assert sweep['plant'] == PLANT_KERNEL
    assert single['plant'] == PLANT_KERNEL

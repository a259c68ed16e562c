"""The recorder benchmark runs (smoke mode: one short low rate) and reports a table."""

import os

from benchmarks import bench_recorder


def test_bench_recorder_smoke(monkeypatch):
    monkeypatch.setenv('PBC_BENCH_SMOKE', '1')
    rows = bench_recorder.main()
    assert len(rows) == 1
    row = rows[0]
    assert row['published'] == 500 and row['loss-free'], row
    assert os.environ['PBC_BENCH_SMOKE'] == '1'

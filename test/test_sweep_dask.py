"""Sweeps on a Dask cluster (a real `dask scheduler` and `dask worker` processes on
127.0.0.1): rows equal the local sweep's, a worker killed mid-sweep loses none; a sweep
interrupted with SIGINT and rerun with --resume ends with the uninterrupted sweep's CSV."""

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from pbc_formation.cli import main
from pbc_formation.sweep import (_csv_text, connect, read_csv_rows, run_sweep, write_csv)

ROOT = Path(__file__).resolve().parents[1]
EXP = ROOT / 'config' / 'thesis_experiment.yaml'     # mocap noise and a torque limit
DASK = Path(sys.executable).parent / 'dask'


def _spawn(args, log):
    return subprocess.Popen([str(DASK), *args], stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True)


def _stop(proc):
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)


@pytest.fixture(scope='module')
def cluster(tmp_path_factory):
    """(address, start_worker): a scheduler and two single-thread workers, all on
    127.0.0.1, each a separate process; start_worker() adds one more."""
    d = tmp_path_factory.mktemp('dask')
    log = (d / 'cluster.log').open('w')
    info = d / 'scheduler.json'
    # --dashboard-address too: the HTTP servers bind 0.0.0.0 by default (--no-dashboard too)
    procs = [_spawn(['scheduler', '--host', '127.0.0.1', '--port', '0', '--dashboard-address',
                     '127.0.0.1:0', '--scheduler-file', str(info)], log)]

    def start_worker():
        procs.append(_spawn(['worker', '--scheduler-file', str(info), '--nthreads', '1',
                             '--host', '127.0.0.1', '--no-nanny', '--dashboard-address',
                             '127.0.0.1:0', '--death-timeout', '60'], log))
        return procs[-1]
    try:
        deadline = time.monotonic() + 60
        while not info.exists() or not info.read_text().strip():
            assert time.monotonic() < deadline and procs[0].poll() is None, 'no scheduler'
            time.sleep(0.1)
        address = json.loads(info.read_text())['address']
        assert address.startswith('tcp://127.0.0.1:')
        start_worker()
        start_worker()
        yield address, start_worker, procs
    finally:
        for p in reversed(procs):
            _stop(p)
        log.close()


def _wait_workers(client, n, timeout=60):
    client.wait_for_workers(n, timeout=timeout)


def test_dask_rows_equal_local(cluster):
    """Same batches on the cluster's two worker processes as on local processes: the same
    rows, to the last digit (CSV text equal); the default batch for 2 worker threads is
    the local default for --jobs 2."""
    address, _, procs = cluster
    client = connect(address, timeout=20)
    try:
        _wait_workers(client, 2)
        for p in procs:     # every server of the cluster listens on loopback only
            listening = [c.laddr.ip for c in psutil.Process(p.pid).net_connections('tcp')
                         if c.status == psutil.CONN_LISTEN]
            assert listening and set(listening) == {'127.0.0.1'}, listening
        args = (EXP, ['apbvc', 'rpbsc'], [0.8, -0.8], [0, 1, 2], 2.0)
        remote, _ = run_sweep(*args, client=client)
        local, _ = run_sweep(*args, jobs=2)
        assert len(remote) == 12
        assert _csv_text(remote, True) == _csv_text(local, True)
        assert all(r['peak_wheel_torque_nm'] is not None for r in remote)
    finally:
        client.close()


def test_killed_worker_loses_no_rows(cluster):
    """A third worker is killed (SIGKILL) while it runs a batch: the scheduler reruns its
    batches on the others; every row arrives once and equals the local sweep's."""
    address, start_worker, _ = cluster
    victim = start_worker()
    client = connect(address, timeout=20)
    killed = []
    try:
        _wait_workers(client, 3)
        pid_of = client.run(os.getpid)     # worker address -> process id

        def sink(rows):
            if killed:
                return
            busy = [a for a, keys in client.processing().items() if keys]
            if victim.pid in [pid_of.get(a) for a in busy]:
                os.kill(victim.pid, signal.SIGKILL)
                killed.append(victim.pid)

        args = (EXP, ['rpbsc'], [0.8, -0.8], list(range(6)), 1.0)
        rows, _ = run_sweep(*args, batch=2, client=client, sink=sink)
        assert killed, 'the victim never ran a batch'
        assert victim.wait(10) == -signal.SIGKILL
        local, _ = run_sweep(*args, batch=2, jobs=1)
        assert _csv_text(rows, True) == _csv_text(local, True)
    finally:
        client.close()


# 2 x 20 runs of 1 s in batches of 2: about 2 s, so that the SIGINT after the first rows
# lands mid-sweep (with 10 runs a fast machine had finished before the signal came)
SIGINT_SEEDS = 20


def _sweep_cmd(out, *extra):
    return [sys.executable, '-m', 'pbc_formation.cli', 'sweep', '--config', str(EXP),
            '--schemes', 'apbvc', '--uncertainties', '0.8,-0.8',
            '--seeds', f'0-{SIGINT_SEEDS - 1}',
            '--duration', '1', '--jobs', '1', '--batch', '2', '--out', str(out), *extra]


def test_sigint_then_resume_equals_uninterrupted(tmp_path):
    """SIGINT after the first batch's rows reached the CSV: exit 130, the rows so far kept;
    --resume runs the rest, and the CSV equals an uninterrupted sweep's byte for byte."""
    out = tmp_path / 'r.csv'
    proc = subprocess.Popen(_sweep_cmd(out), cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while not (out.exists() and len(out.read_text().splitlines()) >= 3):
        assert proc.poll() is None and time.monotonic() < deadline
        time.sleep(0.02)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert '--resume' in err and 'Traceback' not in err
    partial = read_csv_rows(out)
    assert 2 <= len(partial) < 2 * SIGINT_SEEDS
    done = subprocess.run(_sweep_cmd(out, '--resume'), cwd=ROOT, capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert f'{len(partial) // 2 * 2} from the file' in done.stdout
    ref = tmp_path / 'ref.csv'
    rows, _ = run_sweep(EXP, ['apbvc'], [0.8, -0.8], list(range(SIGINT_SEEDS)), 1.0, batch=2)
    write_csv(rows, ref)
    assert out.read_bytes() == ref.read_bytes()


def test_resume_drops_a_cut_line_and_reruns_its_batch(tmp_path, capsys):
    """A CSV cut in the middle of a line (an interrupt during a write): the cut row is not
    taken, its batch runs again, the result equals the uninterrupted sweep's."""
    out = tmp_path / 'r.csv'

    def sweep(duration='1', *extra):
        return main(['sweep', '--config', str(EXP), '--schemes', 'rpbsc', '--uncertainties',
                     '0.8', '--seeds', '0-3', '--duration', duration, '--jobs', '1',
                     '--batch', '2', '--out', str(out), *extra])
    assert sweep() == 0
    full = out.read_bytes()
    out.write_bytes(full[:len(full) - 40])    # the last row cut
    assert len(read_csv_rows(out)) == 3
    capsys.readouterr()
    assert sweep('1', '--resume') == 0
    assert '2 from the file' in capsys.readouterr().out
    assert out.read_bytes() == full
    # another sweep's file is not resumed
    assert sweep('2', '--resume') == 2
    assert 'duration differs' in capsys.readouterr().err


def _free_port():
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


@pytest.mark.parametrize('address,why', [('tcp://127.0.0.1:{port}', 'answering within 1 s'),
                                         ('localhost:8786', 'tcp://HOST:PORT'),
                                         ('tcp://127.0.0.1:99999', 'tcp://HOST:PORT')])
def test_bad_scheduler_one_line_exit_2(address, why, capsys):
    t0 = time.monotonic()
    rc = main(['sweep', '--config', str(EXP), '--seeds', '0', '--duration', '1',
               '--scheduler', address.format(port=_free_port()), '--connect-timeout', '1'])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1 and why in err, err
    assert time.monotonic() - t0 < 15


def test_cluster_failure_is_one_line_exit_2_rows_kept(tmp_path, capsys, monkeypatch):
    """A batch the cluster gives up on (KilledWorker: its workers died too often) ends the
    sweep with one line and exit 2; the rows of the batches done stay in --out, and
    --resume (here on local processes) finishes the sweep."""
    from types import SimpleNamespace

    import distributed
    from distributed.scheduler import KilledWorker

    import pbc_formation.sweep as sweep
    run_chunk = sweep._run_chunk

    def dying(values, overrides, scheme, pairs, duration):
        if pairs[0][1] == 4:        # the last batch (seed 4)
            raise KilledWorker(('batch', 4), SimpleNamespace(address='tcp://127.0.0.1:1'), 3)
        return run_chunk(values, overrides, scheme, pairs, duration)
    monkeypatch.setattr(sweep, '_run_chunk', dying)
    out = tmp_path / 'rows.csv'
    args = ['sweep', '--config', str(EXP), '--schemes', 'apbvc', '--uncertainties', '0.8',
            '--seeds', '0-4', '--duration', '1', '--batch', '1', '--out', str(out)]
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                  protocol='tcp', host='127.0.0.1',
                                  dashboard_address=None) as lc:
        status = main(args + ['--scheduler', lc.scheduler_address])
    err = capsys.readouterr().err
    assert status == 2, err
    assert err.count('\n') == 1 and 'Traceback' not in err, err
    assert 'the cluster failed a batch (KilledWorker' in err and 'rerun with --resume' in err
    kept = read_csv_rows(out)
    assert 0 < len(kept) <= 4 and 4 not in [r['seed'] for r in kept]
    monkeypatch.setattr(sweep, '_run_chunk', run_chunk)
    assert main(args + ['--jobs', '1', '--resume']) == 0
    assert sorted(r['seed'] for r in read_csv_rows(out)) == [0, 1, 2, 3, 4]

"""Crash safety of the recorder executable (a subprocess) against a real-time publisher.

SIGKILL of the recorder and its writer process after 10 s of recording: ``bag recover`` keeps
at least the first 9 s of every topic. SIGKILL of the recorder alone: its writer process
finishes the bag with what it was sent (readable without recovery). SIGTERM: the recorder
finishes the bag (readable without recovery, metadata complete).
"""

import os
import signal
import subprocess
import sys
import time

import pytest
import yaml

from pbc_formation.bag.errors import BagError
from pbc_formation.bag.reader import BagReader
from pbc_formation.cli import main as cli_main

from bag_fixtures import SyntheticSuite, wait_matched


def _start_recorder(out):
    return subprocess.Popen([sys.executable, '-c', 'import sys; from pbc_formation.cli import '
                             'recorder_main; sys.exit(recorder_main())', '-o', str(out)],
                            env=dict(os.environ), start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def _record_with(ctx, out, seconds, sig, group=False):
    """Record ``seconds`` of the synthetic suite, then send ``sig`` to the recorder (``group``:
    to its process group, the writer process too)."""
    pub = SyntheticSuite(context=ctx, rate_hz=30.0, node_name='crash_pub')
    proc = _start_recorder(out)
    try:
        assert wait_matched(pub.publishers_by_topic.values(), timeout=20.0), \
            proc.stderr.read1().decode() if proc.poll() is not None else 'no match'
        t_start = time.monotonic()
        k_start = pub.k
        while time.monotonic() - t_start < seconds:
            pub.step()
            delay = t_start + (pub.k - k_start) / pub.rate_hz - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        if group:
            os.killpg(proc.pid, sig)
        else:
            proc.send_signal(sig)
        proc.wait(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        pub.destroy_node()
    return proc.returncode, k_start


def _spans(reader) -> dict:
    """Seconds of log time between the first and the last message of each topic."""
    spans = {}
    for name in reader.topics:
        times = [m.log_time for m in reader.messages([name])]
        spans[name] = (times[-1] - times[0]) / 1e9 if len(times) > 1 else 0.0
    return spans


SLOW = {'/formation/diagnostics', '/formation/markers'}   # every 24th frame: 0.8 s


def test_sigkill_then_recover_keeps_all_but_the_last_second(ctx, tmp_path):
    out = tmp_path / 'killed'
    rc, _ = _record_with(ctx, out, 10.0, signal.SIGKILL, group=True)
    assert rc == -signal.SIGKILL
    with pytest.raises(BagError, match='bag recover'):
        BagReader(out)
    assert cli_main(['bag', 'recover', str(out)]) == 0
    with BagReader(out) as reader:
        assert len(reader.topics) == 23
        spans = _spans(reader)
        shortest = min(v for k, v in spans.items() if k not in SLOW)
        print(f'shortest recovered span {shortest:.3f} s of 10 s recorded')
        for name, span in spans.items():
            assert span >= (9.0 - 0.8 if name in SLOW else 9.0), (name, span)
        # every frame of the first 9 s is there (no hole): 30 Hz frames
        assert reader.topics['/mocap/poses'].count >= 9 * 30
    meta = yaml.safe_load((out / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert meta['custom_data']['pbc_formation.state'] == 'recovered'


def test_sigkill_of_the_recorder_alone_leaves_a_finished_bag(ctx, tmp_path):
    out = tmp_path / 'killed'
    rc, _ = _record_with(ctx, out, 3.0, signal.SIGKILL)
    assert rc == -signal.SIGKILL
    meta = out / 'metadata.yaml'      # rewritten (atomically) when the writer process ends
    deadline = time.monotonic() + 20
    while 'complete' not in meta.read_text() and time.monotonic() < deadline:
        time.sleep(0.05)
    with BagReader(out) as reader:      # no recovery needed
        reader.validate()
        assert len(reader.topics) == 23
        spans = _spans(reader)
    print(f'shortest span {min(v for k, v in spans.items() if k not in SLOW):.3f} s of 3 s')
    for name, span in spans.items():
        assert span >= (2.5 - 0.8 if name in SLOW else 2.5), (name, span)


def test_sigterm_finishes_the_bag(ctx, tmp_path):
    out = tmp_path / 'term'
    rc, _ = _record_with(ctx, out, 2.0, signal.SIGTERM)
    assert rc == 0
    with BagReader(out) as reader:      # no recovery needed
        assert reader.topics['/mocap/poses'].count >= 50
    meta = yaml.safe_load((out / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert meta['custom_data']['pbc_formation.state'] == 'complete'
    assert meta['message_count'] == sum(t['message_count']
                                        for t in meta['topics_with_message_count'])

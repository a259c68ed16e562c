"""``pbc-formation analyze / bag recover / replay / record``: output and every bad input.

Bags are built with BagWriter from the synthetic run (no DDS): the same messages the suite
publishes, serialized.
"""

import json
import math
import re

import numpy as np
import pytest
from rclpy.serialization import serialize_message

from pbc_formation.bag.writer import BagWriter
from pbc_formation.cli import main

from bag_fixtures import synthetic_bag as _synthetic_bag


@pytest.fixture(scope='module')
def bags(tmp_path_factory):
    root = tmp_path_factory.mktemp('bags')
    a, t_conv = _synthetic_bag(root / 'apbvc_run')
    b, _ = _synthetic_bag(root / 'pbvc_run', scheme='pbvc', tau=3.0)
    return a, b, t_conv


def test_analyze_json_reproduces_the_run(bags, capsys):
    a, _, t_conv = bags
    assert main(['analyze', str(a), '--json']) == 0
    s = json.loads(capsys.readouterr().out)
    assert s['scheme'] == 'apbvc' and s['robots'] == ['r1', 'r2', 'r3', 'r4']
    assert s['t_conv'] == pytest.approx(t_conv, abs=1e-9) and s['t_conv_source'] == 'mocap'
    assert s['converged'] and s['duration'] == pytest.approx(8.0)
    assert s['formation_error_m'] < 1e-3 and s['mean_error_last5_m'] < 0.1
    assert s['switches'] == 0
    assert s['theta_hat_final'] == pytest.approx(
        [v * (1 - 0.5 * math.exp(-8.0)) for v in s['theta_true']])
    assert s['energy']['source'] == '/sim/energy' and s['energy']['residual'] == 0.0
    assert s['topics']['/mocap/poses'] == {'type': 'geometry_msgs/msg/PoseArray',
                                           'count': 481, 'rate_hz': 60.0}


def test_analyze_several_bags_table_and_plots(bags, tmp_path, capsys):
    a, b, _ = bags
    assert main(['analyze', str(a), str(b), '--plots', str(tmp_path / 'plots')]) == 0
    out = capsys.readouterr()
    assert 'terminal error [mm]' in out.out and 'apbvc_run' in out.out
    assert 'pbvc_run' in out.out and 'incomplete' not in out.err
    for name in ('apbvc_run.png', 'pbvc_run.png', 'compare.png'):
        assert (tmp_path / 'plots' / name).stat().st_size > 10_000


def test_analyze_of_a_bag_without_run_info_reads_the_bag_or_says_unknown(tmp_path, capsys):
    """A bag as `pbc-formation record` writes it without --run-info: the scheme and the robot
    names come from the controller's diagnostics; without those, from the theta_hat labels;
    without either they are unknown, never None or made-up names."""
    bag, _ = _synthetic_bag(tmp_path / 'recorded', seconds=2.0, info={})
    assert main(['analyze', str(bag), '--json']) == 0
    s = json.loads(capsys.readouterr().out)
    assert s['scheme'] == 'synthetic' and s['robots'] == ['r1', 'r2', 'r3', 'r4']
    assert s['uncertainty'] == 0.0 and s['seed'] is None and s['phi_stop'] is None

    bag, _ = _synthetic_bag(tmp_path / 'labels', seconds=2.0, info={},
                            drop=('/formation/diagnostics',))
    assert main(['analyze', str(bag), '--json']) == 0
    s = json.loads(capsys.readouterr().out)
    assert s['scheme'] is None and s['robots'] == ['r1', 'r2', 'r3', 'r4']

    bag, _ = _synthetic_bag(tmp_path / 'bare', seconds=2.0, info={},
                            drop=('/formation/diagnostics', '/formation/theta_hat'))
    assert main(['analyze', str(bag), '--json']) == 0
    s = json.loads(capsys.readouterr().out)
    assert s['robots'] is None and s['n_robots'] == 4
    assert main(['analyze', str(bag), '--plots', str(tmp_path / 'plots')]) == 0
    out = capsys.readouterr().out
    first = out.splitlines()[:3]
    assert 'scheme unknown' in first[0] and 'robots 4 (names unknown)' in first[0], first
    assert 'seed unknown' in first[0] and 'uncertainty unknown' in first[0], first
    assert first[1] == 'reached: unknown (no phi_stop in the bag)', first
    assert 'None' not in out and 'robot1' not in out
    assert re.search(r'duration 2\.000 s', first[0]), first


def test_analyze_from_per_robot_pose_topics(bags, tmp_path, capsys):
    a, _, t_conv = bags
    bag, _ = _synthetic_bag(tmp_path / 'permocap', drop=('/mocap/poses',))
    assert main(['analyze', str(a), '--json']) == 0
    ref = json.loads(capsys.readouterr().out)
    assert main(['analyze', str(bag), '--json']) == 0
    s = json.loads(capsys.readouterr().out)
    assert s['pose_source'] == 'per-robot pose topics'
    assert ref['pose_source'] == '/mocap/poses'
    assert s['t_conv'] == pytest.approx(t_conv, abs=1e-9)
    assert s['formation_error_m'] == pytest.approx(ref['formation_error_m'], abs=1e-12)


def test_plot_without_energy_is_marked_incomplete(tmp_path, capsys):
    bag, _ = _synthetic_bag(tmp_path / 'noenergy', seconds=2.0,
                            drop=('/sim/energy', '/formation/energy'))
    assert main(['analyze', str(bag), '--plots', str(tmp_path / 'p')]) == 0
    err = capsys.readouterr().err
    assert 'incomplete plot' in err and 'energy audit' in err


def _one_error_line(capsys):
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith('pbc-formation: error: '), err
    assert 'Traceback' not in err
    return lines[0]


def test_bad_inputs_exit_2_with_one_line(bags, tmp_path, capsys):
    a, _, _ = bags
    assert main(['analyze', str(tmp_path / 'missing')]) == 2
    assert 'no such file or directory' in _one_error_line(capsys)
    (tmp_path / 'empty').mkdir()
    assert main(['analyze', str(tmp_path / 'empty')]) == 2
    assert 'empty directory' in _one_error_line(capsys)
    (tmp_path / 'notabag').mkdir()
    (tmp_path / 'notabag' / 'readme.txt').write_text('hello')
    assert main(['analyze', str(tmp_path / 'notabag')]) == 2
    assert 'not a bag' in _one_error_line(capsys)
    # truncated MCAP: suggest recovery, and recovery then makes it analysable
    cut = tmp_path / 'cut'
    cut.mkdir()
    data = (a / 'apbvc_run_0.mcap').read_bytes()
    (cut / 'apbvc_run_0.mcap').write_bytes(data[:len(data) // 2])
    (cut / 'metadata.yaml').write_text((a / 'metadata.yaml').read_text())
    assert main(['analyze', str(cut)]) == 2
    assert f'pbc-formation bag recover {cut}' in _one_error_line(capsys)
    assert main(['replay', str(cut)]) == 2
    assert 'bag recover' in _one_error_line(capsys)
    assert main(['bag', 'recover', str(cut)]) == 0
    capsys.readouterr()
    assert main(['analyze', str(cut), '--json']) == 0
    assert json.loads(capsys.readouterr().out)['duration'] < 8.0
    # corrupt bytes inside the data section
    bad = tmp_path / 'corrupt'
    bad.mkdir()
    raw = bytearray(data)
    raw[len(raw) - 200:len(raw) - 100] = b'\xff' * 100     # inside the summary section
    (bad / 'x.mcap').write_bytes(bytes(raw))
    assert main(['analyze', str(bad)]) == 2
    assert 'corrupt' in _one_error_line(capsys)
    # metadata.yaml garbage
    garbage = tmp_path / 'garbage'
    garbage.mkdir()
    (garbage / 'metadata.yaml').write_text('{{{ not yaml')
    assert main(['analyze', str(garbage)]) == 2
    assert 'metadata' in _one_error_line(capsys)
    # a bag without the needed topics
    nomocap, _ = _synthetic_bag(tmp_path / 'nomocap', seconds=1.0,
                                drop=('/mocap/poses', '/pose'))
    assert main(['analyze', str(nomocap)]) == 2
    assert 'no mocap/poses topic and no <robot>/pose' in _one_error_line(capsys)
    assert not (tmp_path / 'p').exists()
    assert main(['analyze', str(nomocap), '--plots', str(tmp_path / 'p')]) == 2
    _one_error_line(capsys)
    assert not (tmp_path / 'p').exists()          # no partial plot
    # recover: missing path and garbage
    assert main(['bag', 'recover', str(tmp_path / 'missing')]) == 2
    _one_error_line(capsys)
    assert main(['bag', 'recover', str(bad / 'x.mcap'), '-o', str(tmp_path / 'out')]) == 0
    capsys.readouterr()
    (tmp_path / 'junk').mkdir()
    (tmp_path / 'junk' / 'j.mcap').write_bytes(b'junk')
    assert main(['bag', 'recover', str(tmp_path / 'junk')]) == 2
    assert 'not an MCAP file' in _one_error_line(capsys)
    # replay: bad rate, unknown topic; record: existing output
    with pytest.raises(SystemExit) as info:      # refused by argparse, one line
        main(['replay', str(a), '--rate', '-1'])
    assert info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith('pbc-formation replay: error: argument --rate')
    assert main(['replay', str(a), '--topics', '/nope']) == 2
    assert 'no topic /nope' in _one_error_line(capsys)
    assert main(['record', '-o', str(a), '--duration', '0.1']) == 2
    assert 'not an empty directory' in _one_error_line(capsys)


def test_run_info_bad_values(tmp_path, capsys):
    with BagWriter(tmp_path / 'b', run_info={'offsets_x': 'a,b', 'robots': 'r1'}) as w:
        from geometry_msgs.msg import PoseArray, Pose
        w.add_topic('/mocap/poses', 'geometry_msgs/msg/PoseArray')
        w.write('/mocap/poses', serialize_message(PoseArray(poses=[Pose()])), 1)
    assert main(['analyze', str(tmp_path / 'b')]) == 2
    assert 'offsets_x' in _one_error_line(capsys)
    assert np.isfinite(1.0)


def test_a_message_that_does_not_deserialize_is_one_line(tmp_path, capsys):
    from geometry_msgs.msg import Pose, PoseArray
    good = serialize_message(PoseArray(poses=[Pose()]))
    with BagWriter(tmp_path / 'b', run_info={'robots': 'r1'}) as w:
        w.add_topic('/mocap/poses', 'geometry_msgs/msg/PoseArray')
        w.write('/mocap/poses', good, 1)
        w.write('/mocap/poses', good[:12], 2)     # cut inside the pose sequence
    assert main(['analyze', str(tmp_path / 'b')]) == 2
    line = _one_error_line(capsys)
    assert 'a geometry_msgs/msg/PoseArray message on /mocap/poses does not deserialize' in line

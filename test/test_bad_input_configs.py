"""Hostile configuration files (issue 19, item 7): alias bombs, deep nesting, fleets too
large for memory, repeated keys, oversized files.

Every case goes through the file loader in this process (both parsers: libyaml's events
and PyYAML's Python parser, under the same bounded composition) and, for the cases of the
issue, through the ``pbc-formation`` process of each verb that reads a config file
(``simulate``, ``run``, ``sweep``). A child must exit 2 with exactly one line on stderr and
no traceback, and is measured alone (:func:`bad_input_cases.run_measured`, ``wait4``):

* its CPU time minus that of the same verb failing on a missing file (the start-up and the
  imports up to reading the file: the baseline) must stay under 2 s;
* its peak RSS minus the baseline's must stay under 200 MB;
* its wall time is bounded only loosely (the machine is shared): 60 s, the time a hang is
  killed after.
"""

import sys
import time
from pathlib import Path

import pytest

from pbc_formation.core import config as cfgmod
from pbc_formation.core.config import (MAX_ALIAS_VALUES, MAX_ROBOTS, MAX_YAML_DEPTH,
                                       MAX_YAML_VALUES, load_config, max_robots)
from pbc_formation.core.errors import ConfigError, bounded_repr

from bad_input_cases import run_measured

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / 'config' / 'thesis_sim.yaml'
TEXT = SIM.read_text()
MASS = '    mass: [6.7, 3.4, 3.4, 4.2]            # kg\n'
ROBOTS = '    robots: [wmr1, wmr2, wmr3, wmr4]\n'
INERTIA = '    inertia: [0.1, 0.4, 0.075, 0.2]       # kg m^2 about the geometric centre\n'
OFFSET = '    com_offset: [0.1, 0.25, 0.12, 0.075]  # m, d_i\n'
SEED = '    seed: 0\n'
CPU_S = 2.0         # the failing step's CPU time, above the baseline
RSS_MB = 200.0      # its peak RSS, above the baseline
WALL_S = 60.0       # a child still running then is killed (a hang)

assert all(line in TEXT for line in (MASS, ROBOTS, INERTIA, OFFSET, SEED))


def _line_of(text: str, needle: str, start: int = 0) -> int:
    return text[:text.index(needle, start)].count('\n') + 1


def _alias_bomb():
    # 9 levels of 9 aliases each: 9**10 floats once expanded (the hang)
    parts = ['&a0 [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]']
    parts += [f'&a{i} [' + ', '.join([f'*a{i - 1}'] * 9) + ']' for i in range(1, 10)]
    return TEXT.replace(MASS, '    mass: [' + ', '.join(parts) + ']\n'), \
        f'aliases that expand to at most {MAX_ALIAS_VALUES} values'


def _deep_flow():
    # 20,000 nested flow lists (the RecursionError); libyaml's scanner stops these
    # at its own nesting limit, PyYAML's composer at ours
    return TEXT.replace(MASS, '    mass: ' + '[' * 20000 + ']' * 20000 + '\n'), 'nest'


def _deep_block():
    body = ''.join(' ' * (i + 4) + '-\n' for i in range(2000))
    return TEXT.replace(MASS, '    mass:\n' + body), f'nested at most {MAX_YAML_DEPTH} deep'


def _deep_alias():
    # each alias sits 10 levels deep and stands for a 10-level list: the structure is 60
    # deep although no part of the text is
    d = ['&d0 [[[[[[[[[[1.0]]]]]]]]]]']
    d += [f'&d{i} [[[[[[[[[[*d{i - 1}]]]]]]]]]]' for i in range(1, 6)]
    return TEXT.replace(MASS, '    mass: [' + ', '.join(d) + ']\n'), \
        f'nested at most {MAX_YAML_DEPTH} deep'


def _recursive_alias():
    return TEXT.replace(MASS, '    mass: &r [1.0, *r]\n'), 'no alias inside its own anchor'


def _fleet(n, graph=None):
    text = TEXT.replace(ROBOTS, '    robots: [' + ', '.join(f'r{i}' for i in range(n)) +
                        ']\n')
    for line, key, val in ((MASS, 'mass', '1.0'), (INERTIA, 'inertia', '0.1'),
                           (OFFSET, 'com_offset', '0.1')):
        text = text.replace(line, f'    {key}: [' + ', '.join([val] * n) + ']\n')
    if graph:
        text = text.replace('    graph: ring\n', f'    graph: {graph}\n')
    return text


def _robots_100k():
    # the 100,000 robots (a 74.5 GiB Laplacian): refused while the robots list is
    # read, at item MAX_ROBOTS + 1
    return _fleet(100_000), f'robots: invalid value [r0, r1, r2, ... more than {MAX_ROBOTS}'


def _complete_graph():
    # a fleet the lists allow but whose complete graph does not fit: refused by the
    # fleet check before the edges or the Laplacian are built
    n = max_robots('complete') + 1
    return _fleet(n, 'complete'), f'at most {n - 1} robots with the complete graph'


def _per_robot_list():
    return TEXT.replace(MASS, '    mass: [' + ', '.join(['1.0'] * 50_000) + ']\n'), \
        f'mass: invalid value [1.0, 1.0, 1.0, ... more than {MAX_ROBOTS} items]'


def _duplicate_key():
    text = TEXT.replace(SEED, SEED + '    seed: 3\n')
    first = _line_of(text, SEED)
    return text, f"each key once per map: 'seed' is on lines {first} and {first + 1}"


def _duplicate_nested():
    old = '      k_p: 5.0\n'
    text = TEXT.replace(old, old + '      b_s: 1.0\n')
    tv = text.index('    time_varying:\n')
    first, second = _line_of(text, '      b_s: 300.0', tv), _line_of(text, '      b_s: 1.0')
    return text, f"'b_s' is on lines {first} and {second}"


def _duplicate_section():
    text = TEXT + '/**:\n  ros__parameters:\n    seed: 1\n'
    return text, f"'/**' is on lines {_line_of(TEXT, '/**:')} and {TEXT.count(chr(10)) + 1}"


def _too_large():
    return TEXT + ('#' * 99 + '\n') * 50_000, 'a file of at most 4 MiB (this one: 4.'


def _too_many_values():
    edges = ', '.join(['0, 1'] * (MAX_YAML_VALUES // 2 + 1))
    text = TEXT.replace('    graph: ring\n', f'    graph: explicit\n    edges: [{edges}]\n')
    return text, f'at most {MAX_YAML_VALUES} values in all'


def _huge_integer():
    return TEXT.replace(SEED, '    seed: 1' + '0' * 5000 + '\n'), 'valid YAML values'


def _long_key():
    # an explicit key (a plain one is at most 1024 characters in YAML)
    return TEXT.replace(SEED, '    ? ' + 'k' * 100_000 + '\n    : 1\n'), 'k' * 50 + '...: '


def _not_utf8():
    return TEXT.encode().replace(b'wmr1', b'wmr\xff'), 'UTF-8 text'


CASES = {f.__name__[1:]: f for f in (
    _alias_bomb, _deep_flow, _deep_block, _deep_alias, _recursive_alias, _robots_100k,
    _complete_graph, _per_robot_list, _duplicate_key, _duplicate_nested, _duplicate_section,
    _too_large, _too_many_values, _huge_integer, _long_key, _not_utf8)}
# the four findings and the other limits, through the processes
CHILD_CASES = ['alias_bomb', 'deep_flow', 'robots_100k', 'complete_graph', 'duplicate_key',
               'too_large', 'too_many_values']
VERB_CASES = ['alias_bomb', 'deep_flow', 'robots_100k', 'duplicate_key']


@pytest.fixture(scope='module')
def files(tmp_path_factory):
    """{case: (path, expected part of the message)}, written once."""
    base = tmp_path_factory.mktemp('bad_configs')
    out = {}
    for name, make in CASES.items():
        content, expected = make()
        path = base / f'{name}.yaml'
        if isinstance(content, bytes):
            path.write_bytes(content)
        else:
            path.write_text(content)
        out[name] = (path, expected)
    return out


def _verb(verb, path):
    extra = {'simulate': ['--duration', '0.1'], 'run': ['--duration', '0.1'],
             'sweep': ['--seeds', '0', '--duration', '0.1', '--jobs', '1']}[verb]
    return [sys.executable, '-m', 'pbc_formation.cli', verb, '--config', str(path), *extra]


@pytest.fixture(scope='module')
def baselines(tmp_path_factory):
    """Per verb: the child failing on a missing file (start-up, imports, the same error
    path), measured as the cases are."""
    missing = tmp_path_factory.mktemp('baseline') / 'missing.yaml'
    out = {}
    for verb in ('simulate', 'run', 'sweep'):
        res = run_measured(_verb(verb, missing), timeout=WALL_S)
        assert res.returncode == 2 and 'an existing YAML parameter file' in res.stderr, res
        out[verb] = res
    return out


def _one_line(err: str):
    assert err.endswith('\n') and err.count('\n') == 1, err[:2000]
    assert 'Traceback' not in err and err.startswith('pbc-formation: error: '), err[:2000]
    assert len(err) < 1000, err[:2000]     # the value and the name shown are bounded


@pytest.mark.parametrize('parser', ['libyaml', 'python'])
@pytest.mark.parametrize('case', list(CASES))
def test_loader_refuses(files, case, parser, monkeypatch):
    path, expected = files[case]
    if parser == 'python':     # PyYAML's own parser under the same bounded composition
        loaders = cfgmod._loader_classes()
        monkeypatch.setitem(loaders, 'libyaml', loaders['python'])
        if case == 'too_many_values':   # ~10 times slower per value: a smaller bound
            monkeypatch.setattr(cfgmod, 'MAX_YAML_VALUES', 5000)
            expected = 'at most 5000 values in all'
    start = time.process_time()
    with pytest.raises(ConfigError) as info:
        load_config(path)
    spent = time.process_time() - start
    text = str(info.value)
    assert '\n' not in text and len(text) < 900, text[:2000]
    assert expected in text, text
    assert spent < CPU_S, (case, parser, spent)


@pytest.mark.parametrize('case', CHILD_CASES)
def test_simulate_process_refuses(files, baselines, case):
    _check_child('simulate', files[case], baselines)


@pytest.mark.parametrize('verb', ['run', 'sweep'])
@pytest.mark.parametrize('case', VERB_CASES)
def test_other_verbs_refuse(files, baselines, verb, case):
    _check_child(verb, files[case], baselines)


def _check_child(verb, case, baselines):
    path, expected = case
    res = run_measured(_verb(verb, path), timeout=WALL_S)
    base = baselines[verb]
    assert res.returncode == 2, (res.returncode, res.wall_s, res.stderr[-2000:])
    _one_line(res.stderr)
    assert expected in res.stderr, res.stderr
    assert res.stdout == ''
    assert res.cpu_s - base.cpu_s < CPU_S, (res.cpu_s, base.cpu_s)
    assert res.peak_rss_mb - base.peak_rss_mb < RSS_MB, (res.peak_rss_mb, base.peak_rss_mb)
    assert res.wall_s < WALL_S


def test_anchors_used_normally_still_load(tmp_path):
    """Anchors, aliases and merge keys as people use them: a shared list, a shared block
    with an override; the aliased values count against the alias bound, not the file."""
    text = TEXT.replace(INERTIA, '    inertia: &inertia [0.1, 0.4, 0.075, 0.2]\n'
                                 '    estimated_inertia: *inertia\n')
    text = text.replace('    velocity:\n', '    mocap: &noise\n      position_noise: 0.0\n'
                        '      yaw_noise: 0.0\n    velocity:\n')
    text = text.replace('    robust:\n', '    robust:\n      <<: {eta: 5.0, rho: 2.0}\n')
    path = tmp_path / 'anchors.yaml'
    path.write_text(text)
    for parser in ('libyaml', 'python'):
        doc = cfgmod.read_yaml(path, parser=parser)['/**']['ros__parameters']
        assert doc['estimated_inertia'] == [0.1, 0.4, 0.075, 0.2]
        assert doc['robust']['eta'] == 10.0 and doc['robust']['rho'] == 1.0   # own keys win
    cfg = load_config(path)
    assert list(cfg.values['estimated_inertia']) == [0.1, 0.4, 0.075, 0.2]
    assert cfg.values['robust.eta'] == 10.0


def test_limits_are_where_they_are_said():
    """Just inside each YAML limit loads; one more is refused (so the bounds are exact)."""
    def doc(body):
        return '/**:\n  ros__parameters:\n' + body

    inside = [
        doc('    a: &x [' + ', '.join(['1'] * 99) + ']\n    b: [' +
            ', '.join(['*x'] * (MAX_ALIAS_VALUES // 100)) + ']\n'),
        doc('    a: ' + '[' * (MAX_YAML_DEPTH - 3) + ']' * (MAX_YAML_DEPTH - 3) + '\n'),
    ]
    beyond = [
        (doc('    a: &x [' + ', '.join(['1'] * 99) + ']\n    b: [' +
             ', '.join(['*x'] * (MAX_ALIAS_VALUES // 100 + 1)) + ']\n'), 'aliases'),
        (doc('    a: ' + '[' * (MAX_YAML_DEPTH - 2) + ']' * (MAX_YAML_DEPTH - 2) + '\n'),
         'nested'),
    ]
    for parser in ('libyaml', 'python'):
        for text in inside:
            loader = cfgmod._loader_classes()[parser](text)
            assert loader.get_single_data()['/**']
        for text, word in beyond:
            loader = cfgmod._loader_classes()[parser](text)
            with pytest.raises(cfgmod._loader_classes()['limit']) as info:
                loader.get_single_data()
            assert word in str(info.value)


def test_fleet_limit_is_exact():
    """The largest fleet of each graph passes the check, one more robot does not; the
    list bound of the reader is the largest of them (no graph refused by the reader that
    the check allows)."""
    for graph in ('ring', 'path', 'complete'):
        n = max_robots(graph)
        cfgmod.check_fleet_size(n, graph)
        with pytest.raises(ConfigError, match=f'at most {n} robots with the {graph} graph'):
            cfgmod.check_fleet_size(n + 1, graph)
        assert n <= MAX_ROBOTS
    assert cfgmod.fleet_bytes(MAX_ROBOTS) <= cfgmod.FLEET_MEMORY_BYTES < \
        cfgmod.fleet_bytes(MAX_ROBOTS + 1)
    with pytest.raises(ConfigError, match='at most 1986 robots with the ring graph and 7 '):
        cfgmod.check_fleet_size(2100, 'ring', headings=7)      # each heading: one more N x N


def test_fleet_check_before_allocation(monkeypatch):
    """Too many robots is refused by the memory check, before any Laplacian exists."""
    from pbc_formation.core import formation
    built = []
    monkeypatch.setattr(cfgmod, 'laplacian', lambda *a: built.append(a) or
                        formation.laplacian(*a))
    raw = cfgmod.parse_parameters(cfgmod.load_yaml_parameters(SIM))
    n = 100_000
    raw.update(robots=[f'r{i}' for i in range(n)], mass=[1.0] * n, inertia=[0.1] * n,
               com_offset=[0.1] * n)
    with pytest.raises(ConfigError) as info:
        cfgmod.Config(raw)
    assert str(info.value).startswith('robots: invalid value [... 100000 robots]; allowed: '
                                      'at most ')
    assert '512 MiB' in str(info.value) and '100000 robots need 894 GiB' in str(info.value)
    assert built == []


def test_messages_never_repr_the_whole_value():
    """A value that is huge once expanded (the alias bomb's shared lists) or refers to
    itself gives a short message at once, through the check that used to hang."""
    bomb = [1.0] * 9
    for _ in range(12):
        bomb = [bomb] * 9
    me = []
    me.append(me)
    for value in (bomb, me, 'x' * 10**7, 10**100_000):
        start = time.process_time()
        with pytest.raises(ConfigError) as info:
            cfgmod.PARAMETERS['mass'].check(value)
        assert time.process_time() - start < 0.5
        assert len(str(info.value)) < 400
    for value in (1.5, [6.7, 3.4], {'a': [1, 2], 'b': 'x'}, 'wmr3', (1,), None, [0.0, 'n']):
        assert bounded_repr(value) == repr(value)


def test_stdout_reader_gone_ends_quietly(tmp_path):
    """``pbc-formation VERB | head``: the reader closes the pipe, the command stops with
    no traceback and status 141 (128 + SIGPIPE), as other tools in a pipeline do."""
    import subprocess
    proc = subprocess.Popen([sys.executable, '-m', 'pbc_formation.cli', 'simulate',
                             '--config', str(SIM), '--duration', '0.2'],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()             # the reader is gone before anything is written
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 141, err.decode()[-2000:]
    assert err == b''

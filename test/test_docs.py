"""The documentation is true: README.md and every docs/*.md (whoever added it).

* every relative link (file, and ``#anchor`` against the target's headings) exists inside
  the repository;
* every command shown in a code block exists: ``pbc-formation <verb> [<verb>] --flags``
  against the real argparse parsers, ``make <target>`` against the Makefile, the node
  executables (``ros2 run pbc_formation <exe>`` and the bare console scripts) against
  setup.py's console_scripts, with the flags of those that take their own (``recorder``,
  ``replay``), ``python -m <module>`` against the importable modules;
* README.md: at most 200 lines, no line over 120 characters outside code blocks;
* nothing points outside the repository;
* docs/configuration.md is what its generator prints;
* every flag of every ``pbc-formation`` verb has help text, and the node executables'
  ``--help`` is plain text.
"""

import argparse
import importlib.util
from pathlib import Path
import re
import shlex
import subprocess
import sys

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / 'README.md'


def _doc_files():
    return [README] + sorted((ROOT / 'docs').glob('*.md'))


DOCS = _doc_files()

_FENCE = re.compile(r'^\s*(```|~~~)')


def split_markdown(text):
    """(prose lines, code blocks): code blocks are fenced blocks and indented blocks (four
    spaces after a blank line, outside lists); each block is (kind, [lines])."""
    prose, blocks = [], []
    lines = text.splitlines()
    i = 0
    prev_blank = True
    while i < len(lines):
        line = lines[i]
        m = _FENCE.match(line)
        if m:
            fence = m.group(1)
            body = []
            i += 1
            while i < len(lines) and not lines[i].strip().startswith(fence):
                body.append(lines[i])
                i += 1
            blocks.append(('fenced', body))
            i += 1
            prev_blank = False
            continue
        if prev_blank and line.startswith('    ') and line.strip() and \
                not re.match(r'\s*([-*+]|\d+\.)\s', line) and not _in_list(prose):
            body = []
            while i < len(lines) and (lines[i].startswith('    ') or not lines[i].strip()):
                body.append(lines[i][4:])
                i += 1
            blocks.append(('indented', body))
            prev_blank = True
            continue
        prose.append(line)
        prev_blank = not line.strip()
        i += 1
    return prose, blocks


def _in_list(prose):
    """True when the last non-blank prose line belongs to a list (indented text there is a
    list item's continuation, not code)."""
    for line in reversed(prose):
        if line.strip():
            return bool(re.match(r'\s*([-*+]|\d+\.)\s', line)) or line.startswith('  ')
    return False


def _strip_inline_code(line):
    return re.sub(r'`[^`]*`', '', line)


# -- links ---------------------------------------------------------------------------------

_LINK = re.compile(r'!?\[[^\]]*\]\(([^)\s]+)(?:\s+"[^"]*")?\)')


def slugs(path):
    """GitHub's anchors of the headings of a markdown file."""
    out, seen = set(), {}
    prose, _ = split_markdown(path.read_text())
    for line in prose:
        m = re.match(r'^(#{1,6})\s+(.*?)\s*#*\s*$', line)
        if not m:
            continue
        title = re.sub(r'\[([^\]]*)\]\([^)]*\)', r'\1', m.group(2))   # link text only
        slug = re.sub(r'[^\w\- ]', '', title.strip().lower().replace('`', '')).replace(' ', '-')
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        out.add(slug if n == 0 else f'{slug}-{n}')
    for m in re.finditer(r'<a\s+(?:name|id)="([^"]+)"', path.read_text()):
        out.add(m.group(1))
    return out


def links(path):
    prose, _ = split_markdown(path.read_text())
    for line in prose:
        for m in _LINK.finditer(_strip_inline_code(line)):
            yield m.group(1)


def _link_cases():
    return [(doc, target) for doc in DOCS for target in links(doc)
            if not re.match(r'^[a-z][a-z0-9+.-]*:', target)]     # http:, https:, mailto:


# Pages that other branches add (docs/security.md: DDS defaults; docs/results.md: the thesis
# comparison). The README links them already; until they are merged a link to one of them
# is skipped, never passed. Delete this set once both files are in the repository.
PENDING_PAGES = set()


@pytest.mark.parametrize('doc,target', _link_cases(),
                         ids=lambda v: v.name if isinstance(v, Path) else v)
def test_relative_link_exists(doc, target):
    file_part, _, anchor = target.partition('#')
    dest = (doc.parent / file_part).resolve() if file_part else doc
    assert dest == ROOT or ROOT in dest.parents, f'{doc.name}: {target} points outside'
    if not dest.exists() and str(dest.relative_to(ROOT)) in PENDING_PAGES:
        pytest.skip(f'{dest.relative_to(ROOT)} comes with another branch')
    assert dest.exists(), f'{doc.name}: link to a missing file {target}'
    if anchor:
        assert dest.suffix == '.md', f'{doc.name}: anchor into a non-markdown file {target}'
        assert anchor in slugs(dest), \
            f'{doc.name}: no heading #{anchor} in {dest.relative_to(ROOT)}'


def test_every_doc_link_is_checked():
    """The link parser sees the README's links (guards the parser itself)."""
    found = list(links(README))
    assert any(t.startswith('docs/') for t in found), found


# -- commands ------------------------------------------------------------------------------

def _console_scripts():
    text = (ROOT / 'setup.py').read_text()
    block = re.search(r"'console_scripts':\s*\[(.*?)\]", text, re.S).group(1)
    return {name: (module, func) for name, module, func in
            re.findall(r"'([\w-]+)\s*=\s*([\w.]+):(\w+)'", block)}


def _make_targets():
    targets = set()
    for line in (ROOT / 'Makefile').read_text().splitlines():
        m = re.match(r'^([A-Za-z0-9_.\- ]+):(?!=)', line)
        if m and not line.startswith(('\t', '.')):
            targets.update(m.group(1).split())
    return targets


SCRIPTS = _console_scripts()


def _commands(text):
    """Shell command lines of a code block: continuations joined, prompts and comments
    removed."""
    out, pending = [], ''
    for raw in text:
        line = raw.rstrip()
        if pending:
            line = pending + ' ' + line.strip()
            pending = ''
        if line.endswith('\\'):
            pending = line[:-1]
            continue
        line = line.strip()
        if line.startswith('$ '):
            line = line[2:]
        if line and not line.startswith('#'):
            out.append(line)
    return out


PLACEHOLDER = '__placeholder__'


def _split(line):
    """Tokens of one command line, up to the first shell operator (only the first command of
    a pipe or a list is checked; later ones start their own line in our docs)."""
    line = re.sub(r'<[A-Za-z_][\w .-]*>', PLACEHOLDER, line)    # <robot>, <executable>
    try:
        lexer = shlex.shlex(line, posix=True, punctuation_chars='|&;<>')
        lexer.whitespace_split = True
        lexer.commenters = '#'
        tokens = list(lexer)
    except ValueError:          # an unbalanced quote: not a shell line
        return []
    for k, tok in enumerate(tokens):
        if tok and set(tok) <= set('|&;<>'):
            return tokens[:k]
    return tokens


def _subparsers(parser):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action.choices
    return None


def _check_flags(parser, tokens, where):
    """Every option among ``tokens`` (usage brackets and alternatives stripped) is one of
    ``parser``'s."""
    known = parser._option_string_actions
    for tok in tokens:
        if tok == '--ros-args':
            break                      # ROS arguments follow: rclpy's, not ours
        for part in tok.strip('[]').split('|'):
            flag = part.strip('[]').split('=', 1)[0]
            if flag.startswith('-') and not re.match(r'^-\d', flag) and flag not in ('-', '--'):
                assert flag in known, f'{where}: {flag} is not an option of {parser.prog}'


def check_pbc_formation(tokens, where):
    from pbc_formation.cli import build_parser
    parser = build_parser()
    rest = tokens[1:]
    while True:
        choices = _subparsers(parser)
        if choices is None or not rest:
            break
        verb = rest[0]
        if PLACEHOLDER in verb:           # a placeholder such as <command>: nothing to check
            return
        if verb.startswith('-'):
            break
        assert verb in choices, f'{where}: {parser.prog} has no command {verb!r}'
        parser, rest = choices[verb], rest[1:]
    _check_flags(parser, rest, where)


def check_make(tokens, where):
    targets = _make_targets()
    for tok in tokens[1:]:
        if tok.startswith('-') or '=' in tok or PLACEHOLDER in tok:
            continue
        assert tok in targets, f'{where}: the Makefile has no target {tok!r}'


def check_executable(name, args, where):
    assert name in SCRIPTS, f'{where}: {name} is not a console script of setup.py'
    module = importlib.import_module(SCRIPTS[name][0])
    # recorder, replay: their parsers are the face's (cli.build_recorder_parser, ...)
    build = getattr(module, f'build_{name}_parser', None)
    if build is not None:
        _check_flags(build(), args, where)


def check_python_module(tokens, where):
    if len(tokens) > 2 and tokens[1] == '-m':
        name = tokens[2]
        local = ROOT.joinpath(*name.split('.'))
        assert local.with_suffix('.py').is_file() or (local / '__main__.py').is_file() or \
            importlib.util.find_spec(name) is not None, f'{where}: no module {name}'


def check_line(line, where, fenced):
    tokens = _split(line)
    while tokens and re.match(r'^[A-Z_][A-Z0-9_]*=', tokens[0]):    # VAR=value cmd
        tokens = tokens[1:]
    if tokens[:1] in (['sudo'], ['exec']):
        tokens = tokens[1:]
    if not tokens:
        return None
    head = tokens[0]
    if '/' in head and head.rsplit('/', 1)[1] in SCRIPTS:      # .venv/bin/controller, ...
        head = head.rsplit('/', 1)[1]
    if head == 'pbc-formation':
        check_pbc_formation(['pbc-formation'] + tokens[1:], where)
    elif head == 'make':
        check_make(tokens, where)
    elif head == 'ros2' and tokens[1:3] == ['run', 'pbc_formation']:
        assert len(tokens) > 3, f'{where}: ros2 run pbc_formation without an executable'
        if PLACEHOLDER not in tokens[3]:
            check_executable(tokens[3], tokens[4:], where)
    elif fenced and head in SCRIPTS:
        check_executable(head, tokens[1:], where)
    elif head in ('python', 'python3') or head.endswith('/python'):
        check_python_module(tokens, where)
    else:
        return None
    return head


_INLINE_COMMAND = re.compile(r'`((?:pbc-formation|make|ros2 run pbc_formation) [^`]*)`')


def _command_cases():
    """(doc, command line, fenced) of every code block line, and of every inline code span
    that is a ``pbc-formation``, ``make`` or ``ros2 run pbc_formation`` command."""
    cases = []
    for doc in DOCS:
        prose, blocks = split_markdown(doc.read_text())
        for kind, body in blocks:
            for line in _commands(body):
                cases.append((doc, line, kind == 'fenced'))
        for line in prose:
            for m in _INLINE_COMMAND.finditer(line):
                cases.append((doc, m.group(1), False))
    return cases


COMMAND_CASES = _command_cases()


@pytest.mark.parametrize('doc,line,fenced', COMMAND_CASES,
                         ids=lambda v: v.name if isinstance(v, Path) else str(v)[:60])
def test_command_exists(doc, line, fenced):
    check_line(line, f'{doc.name}: {line}', fenced)


def test_commands_are_found():
    """The README shows the two commands and at least one pbc-formation and one node command
    (guards the block parser)."""
    heads = {check_line(line, 'README', fenced) for doc, line, fenced in COMMAND_CASES
             if doc == README}
    assert {'make', 'pbc-formation'} <= heads, heads
    lines = [line for doc, line, _ in COMMAND_CASES if doc == README]
    assert 'make demo' in lines and 'make test' in lines, lines


@pytest.mark.parametrize('line', [
    'pbc-formation simulat --config x.yaml',
    'pbc-formation sweep --no-such-flag 1',
    'pbc-formation bag recver DIR',
    'make no-such-target',
    'ros2 run pbc_formation no_such_node',
    'ros2 run pbc_formation replay BAG --no-such-flag',
    'python -m pbc_formation.no_such_module',
])
def test_a_wrong_command_is_caught(line):
    with pytest.raises(AssertionError):
        check_line(line, 'test', True)


# -- the README's shape, and nothing pointing outside ----------------------------------------

def test_readme_is_short_and_narrow():
    text = README.read_text()
    assert len(text.splitlines()) <= 200
    prose, _ = split_markdown(text)
    long = [line for line in prose if len(line) > 120]
    assert not long, long


@pytest.mark.parametrize('doc', DOCS, ids=lambda p: p.name)
def test_nothing_points_outside_the_repository(doc):
    text = doc.read_text()
    # the forbidden names are built here so that this file does not itself contain them
    for needle in ('..' + '/shared', 'SPEC' + '.md', 'STYLE' + '.md', '/' + 'work/'):
        assert needle not in text, f'{doc.name} mentions {needle}'


def test_readme_has_no_history():
    text = README.read_text()
    for pattern in (r'\bissue \d', r'previous release', r'before the merges',
                    r're-measured', r'\bsince (the )?[a-z]+-[a-z]+\b'):
        assert not re.search(pattern, text, re.I), pattern


# -- generated reference ---------------------------------------------------------------------

def test_configuration_reference_is_current():
    from pbc_formation.tools.docgen import COMMAND, configuration_markdown
    committed = (ROOT / 'docs' / 'configuration.md').read_text()
    assert committed == configuration_markdown(), \
        f'docs/configuration.md is out of date; regenerate it: {COMMAND}'


def test_configuration_reference_lists_every_parameter():
    from pbc_formation.nodes.schema import FILE_PARAMETERS    # the core's and the nodes'
    text = (ROOT / 'docs' / 'configuration.md').read_text()
    for name, p in FILE_PARAMETERS.items():
        row = next((r for r in text.splitlines() if r.startswith(f'| `{name}` |')), None)
        assert row is not None, name
        assert p.description.replace('|', '\\|') in row, name


# -- help texts ------------------------------------------------------------------------------

def _all_parsers():
    from pbc_formation.cli import build_parser
    todo = [build_parser()]
    while todo:
        parser = todo.pop()
        yield parser
        sub = _subparsers(parser)
        if sub:
            todo.extend(sub.values())


def test_every_flag_of_every_verb_has_help():
    missing = []
    for parser in _all_parsers():
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                continue
            if not action.help or action.help == argparse.SUPPRESS:
                missing.append(f'{parser.prog} {"/".join(action.option_strings) or action.dest}')
    assert not missing, missing


@pytest.mark.parametrize('name', ['simulator', 'controller', 'driver', 'recorder', 'replay'])
def test_node_help_is_plain_text(name):
    out = subprocess.run([sys.executable, '-c',
                          'import sys; from {0} import {1}; '
                          'sys.exit({1}(["{2}", "--help"]))'.format(*SCRIPTS[name], name)],
                         capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith('usage:'), out.stdout[:200]
    for markup in ('``', ':class:', ':mod:', ':func:', ':data:', ':attr:', ':meth:'):
        assert markup not in out.stdout, f'{name} --help shows {markup}'


def test_plain_text_of_rest_roles():
    from pbc_formation.nodes.parameters import plain_text
    assert plain_text('a :class:`~pbc_formation.nodes.backend.FrameAssembler` and '
                      ':mod:`pbc_formation.core.config`, ``mocap/poses``') == \
        'a FrameAssembler and pbc_formation.core.config, mocap/poses'


def test_setup_py_warns_of_nothing_deprecated():
    out = subprocess.run([sys.executable, 'setup.py', '--name'], capture_output=True,
                         text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert 'tests_require' not in out.stderr + out.stdout


# -- numbers for people ----------------------------------------------------------------------

def test_numbers_for_people():
    from pbc_formation.core.textfmt import number, seconds, signed
    assert seconds(14.804166666666667) == '14.804 s' and seconds(None) == 'not reached'
    assert number(None) == 'unknown' and number(float('nan'), missing='-') == '-'
    assert number(3.0, 'd') == '3' and number('0.8', '+.2f') == '+0.80'
    assert number(0.00123, '.3f', 'mm', scale=1000) == '1.230 mm' and signed(-0.8) == '-0.80'
    assert number(True) == 'yes' and number('apbvc') == 'apbvc'


def test_simulate_summary_has_no_raw_values():
    from pbc_formation.cli import _summary_text
    s = {'scheme': 'pbvc', 'uncertainty': 0.8, 'seed': 3, 'duration': 20.0, 'wall_s': 1.2345,
         'reached': False, 'converged': False, 't_conv': None, 'phi_stop': 1e-5,
         'phi_final': 0.0123, 'formation_error_m': 0.0034, 'mean_error_m': None,
         'switches': 0, 'theta_hat_final': [0.1],
         'theta_true': [0.5], 'diverged': True, 't_diverged': 14.804166666666667,
         'energy': {'V0': 100.0, 'V_final': 1.0, 'dissipated': 98.0, 'residual': -1.0,
                    'max_leak': 0.5}}
    text = _summary_text(s)
    assert 'None' not in text and '14.804166' not in text, text
    assert 'DIVERGED at t = 14.804 s' in text and 'reached (phi <= 1e-05 J): no' in text
    assert 'converged (reached, stopped): no' in text and 'last part unknown' in text

"""The import rule of docs/architecture.md, checked on the package's source with ``ast``.

Face (``cli.py``) -> {nodes, bag, sweep, tune} -> core, arrows one way. Every ``import`` and
``from ... import`` of every module counts, at module level and inside functions alike:

- core imports only core and the package root, and nothing of ROS, bag formats or the
  optional heavy libraries (:data:`CORE_FORBIDDEN`);
- the package root imports only core;
- bag never imports the nodes, sweep, tune or the face;
- the nodes never import sweep, tune or the face;
- sweep and tune never import the nodes, bag or the face;
- nothing but the face imports the face (its users are the console scripts);
- the face loads no module from a string (``importlib``).
"""

from __future__ import annotations

import ast
import json
from pathlib import Path
import subprocess
import sys

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / 'pbc_formation'

# layer -> the package layers it may import
ALLOWED = {
    'root': {'root', 'core'},
    'core': {'root', 'core'},
    'bag': {'root', 'core', 'bag'},
    'nodes': {'root', 'core', 'bag', 'nodes'},
    'batch': {'root', 'core', 'batch'},
    # the docs generator lists every parameter of a file: core's and the nodes' (schema)
    'tools': {'root', 'core', 'nodes', 'tools'},
    'face': {'root', 'core', 'bag', 'nodes', 'batch', 'face'},
}
# top-level modules the core may not import (ROS, bag formats, optional heavy libraries)
CORE_FORBIDDEN = ('rclpy', 'rcl_interfaces', 'rosidl_runtime_py', 'rosidl_parser',
                  'builtin_interfaces', 'mcap', 'mcap_ros2', 'rosbags', 'foxglove', 'lz4',
                  'zstandard', 'matplotlib', 'distributed', 'dask', 'optuna')


def layer_of(module: str, package: str) -> str | None:
    """The layer of a dotted module name of ``package`` (None: not in the package)."""
    parts = module.split('.')
    if parts[0] != package:
        return None
    if len(parts) == 1:
        return 'root'
    head = parts[1]
    if head == 'cli':
        return 'face'
    if head in ('sweep', 'tune'):
        return 'batch'
    return head if head in ALLOWED else 'other'


def module_names(root: Path) -> dict:
    """{dotted name: path} of every module of the package directory ``root``."""
    out = {}
    for path in sorted(root.rglob('*.py')):
        parts = (root.name,) + path.relative_to(root).with_suffix('').parts
        if parts[-1] == '__init__':
            parts = parts[:-1]
        out['.'.join(parts)] = path
    return out


def imports_of(tree, module: str, is_package: bool, known) -> list:
    """[(line, imported dotted name)] of every import in ``tree`` (relative ones resolved;
    ``from pkg import sub`` counts as importing ``pkg.sub`` where that is a module)."""
    base = module.split('.') if is_package else module.split('.')[:-1]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.extend((node.lineno, alias.name) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                anchor = base[:len(base) - (node.level - 1)]
                target = '.'.join(anchor + ([node.module] if node.module else []))
            else:
                target = node.module or ''
            subs = [f'{target}.{a.name}' for a in node.names if f'{target}.{a.name}' in known]
            out.extend((node.lineno, name) for name in subs)
            if len(subs) < len(node.names):
                out.append((node.lineno, target))
    return out


def _uses_importlib(tree) -> bool:
    return any(isinstance(n, (ast.Import, ast.ImportFrom)) and (
        (getattr(n, 'module', None) or '').split('.')[0] == 'importlib' or
        any(a.name.split('.')[0] == 'importlib' for a in n.names))
        for n in ast.walk(tree))


def violations(root: Path) -> list:
    """One line per import against the rule, in the package directory ``root``."""
    package = root.name
    known = module_names(root)
    found = []
    for module, path in known.items():
        layer = layer_of(module, package)
        tree = ast.parse(path.read_text(), str(path))
        where = path.relative_to(root.parent)
        if layer == 'face' and _uses_importlib(tree):
            found.append(f'{where}: the face loads modules from strings (importlib)')
        for line, name in imports_of(tree, module, path.name == '__init__.py', known):
            target = layer_of(name, package)
            if target is None:
                if layer == 'core' and name.split('.')[0] in CORE_FORBIDDEN:
                    found.append(f'{where}:{line}: core imports {name}')
                continue
            if target not in ALLOWED.get(layer, set()):
                found.append(f'{where}:{line}: {layer} imports {name} ({target})')
    return found


def test_the_package_follows_the_import_rule():
    assert violations(PACKAGE) == []


def _tree(tmp_path, files: dict) -> Path:
    root = tmp_path / 'pbc_formation'
    for rel, text in files.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    for folder in ('core', 'bag', 'nodes'):
        (root / folder).mkdir(parents=True, exist_ok=True)
        (root / folder / '__init__.py').touch()
    (root / '__init__.py').touch()
    return root


CLEAN = {
    'cli.py': 'from pbc_formation import sweep\nfrom pbc_formation.bag import commands\n'
              'def run():\n    from pbc_formation.nodes import bringup\n',
    'sweep.py': 'import numpy\nfrom pbc_formation.core import loop\n',
    'tune.py': 'from pbc_formation import sweep\nfrom .core.loop import run\n',
    'core/loop.py': 'import numpy as np\nimport yaml\nfrom pbc_formation import PbcError\n'
                    'from . import dynamics\n',
    'core/dynamics.py': 'import math\n',
    'bag/commands.py': 'from pbc_formation.bag import reader\nfrom ..core import loop\n',
    'bag/reader.py': 'import mcap\n',
    'nodes/bringup.py': 'import rclpy\nfrom pbc_formation.bag.writer import BagWriter\n',
}


def test_a_clean_tree_passes(tmp_path):
    assert violations(_tree(tmp_path, CLEAN)) == []


def test_every_planted_violation_is_found(tmp_path):
    planted = dict(CLEAN)
    planted.update({
        'core/loop.py': CLEAN['core/loop.py'] + 'def f():\n    import rclpy\n',
        'core/dynamics.py': 'from pbc_formation.nodes import bringup\n',
        'bag/commands.py': CLEAN['bag/commands.py'] + 'def g():\n    from ..nodes import x\n',
        'bag/reader.py': 'from pbc_formation import cli\n',
        'nodes/bringup.py': 'def h():\n    from pbc_formation.cli import main\n',
        'sweep.py': 'from pbc_formation.nodes.bringup import run_suite\n',
        'tune.py': 'import pbc_formation.cli\n',
        'cli.py': 'import importlib\n',
        '__init__.py': 'from pbc_formation.bag import reader\n',
    })
    found = violations(_tree(tmp_path, planted))
    expected = [
        'pbc_formation/core/loop.py:6: core imports rclpy',
        'pbc_formation/core/dynamics.py:1: core imports pbc_formation.nodes.bringup (nodes)',
        'pbc_formation/bag/commands.py:4: bag imports pbc_formation.nodes (nodes)',
        'pbc_formation/bag/reader.py:1: bag imports pbc_formation.cli (face)',
        'pbc_formation/nodes/bringup.py:2: nodes imports pbc_formation.cli (face)',
        'pbc_formation/sweep.py:1: batch imports pbc_formation.nodes.bringup (nodes)',
        'pbc_formation/tune.py:1: batch imports pbc_formation.cli (face)',
        'pbc_formation/cli.py: the face loads modules from strings (importlib)',
        'pbc_formation/__init__.py:1: root imports pbc_formation.bag.reader (bag)',
    ]
    assert sorted(found) == sorted(expected), found


def test_simulate_runs_without_rclpy():
    """The face imports the nodes only inside their commands: with no rclpy (nor
    rcl_interfaces) importable, every parser builds and ``simulate`` runs."""
    code = ('import sys\n'
            "for m in ('rclpy', 'rcl_interfaces', 'foxglove'):\n"
            '    sys.modules[m] = None\n'
            'from pbc_formation.cli import build_parser, main\n'
            'build_parser()\n'
            "sys.exit(main(['simulate', '--config', 'config/thesis_sim.yaml', '--duration', "
            "'0.5', '--json']))\n")
    out = subprocess.run([sys.executable, '-c', code], cwd=ROOT, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert json.loads(out.stdout)['duration'] == 0.5

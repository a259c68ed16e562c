"""ros2msg message definitions, flattened as rosbag2 embeds them in MCAP schemas.

The definition of ``pkg/msg/Type`` is the text of its ``.msg`` file followed, for every
(transitively) used complex type in depth-first order of first use, by a separator line of 80
``=``, a ``MSG: pkg/Type`` line and that type's text. The ``.msg`` files come from the installed
packages' ``share/<pkg>/msg/`` directories (``AMENT_PREFIX_PATH``, then the interpreter prefix).
"""

from __future__ import annotations

import functools
import importlib
import json
import os
from pathlib import Path
import re
import sys

from pbc_formation.bag.errors import BagError

__all__ = ['message_definition', 'type_hash', 'message_class', 'SEPARATOR']

SEPARATOR = '=' * 80
_PRIMITIVES = {
    'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16', 'uint16',
    'int32', 'uint32', 'int64', 'uint64', 'string', 'wstring', 'time', 'duration',
}
_FIELD = re.compile(r'^\s*([A-Za-z][\w/]*)(?:<=\d+)?(?:\[[^\]]*\])?\s+\w+')


def _prefixes() -> list[Path]:
    out = [Path(p) for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    out.append(Path(sys.prefix))
    return out


@functools.lru_cache(maxsize=None)
def _share_file(pkg: str, name: str, suffix: str) -> Path:
    for prefix in _prefixes():
        path = prefix / 'share' / pkg / 'msg' / f'{name}{suffix}'
        if path.is_file():
            return path
    raise BagError(f'message definition {pkg}/msg/{name}{suffix} not found under '
                   f'share/ of AMENT_PREFIX_PATH or {sys.prefix}')


def _split(msgtype: str) -> tuple[str, str]:
    parts = msgtype.split('/')
    if len(parts) == 3 and parts[1] == 'msg':
        return parts[0], parts[2]
    if len(parts) == 2:
        return parts[0], parts[1]
    raise BagError(f'invalid message type {msgtype!r}; expected pkg/msg/Type')


def _dependencies(pkg: str, text: str) -> list[str]:
    deps = []
    for line in text.splitlines():
        match = _FIELD.match(line.split('#', 1)[0])
        if not match:
            continue
        base = match.group(1)
        if base in _PRIMITIVES:
            continue
        if '/' not in base:
            base = f'{pkg}/{base}'
        deps.append(base)
    return deps


@functools.lru_cache(maxsize=None)
def message_definition(msgtype: str) -> str:
    """The flattened ros2msg definition of ``msgtype`` ('pkg/msg/Type')."""
    pkg, name = _split(msgtype)
    root = _share_file(pkg, name, '.msg').read_text()
    parts = [root]
    seen = set()

    def visit(dep_pkg, dep_text):
        for dep in _dependencies(dep_pkg, dep_text):
            if dep in seen:
                continue
            seen.add(dep)
            dpkg, dname = _split(dep)
            text = _share_file(dpkg, dname, '.msg').read_text()
            parts.append(f'{SEPARATOR}\nMSG: {dpkg}/{dname}\n{text}')
            visit(dpkg, text)

    visit(pkg, root)
    return '\n'.join(p.rstrip('\n') for p in parts) + '\n'


@functools.lru_cache(maxsize=None)
def type_hash(msgtype: str) -> str:
    """The RIHS01 type hash of ``msgtype`` from its ``.json`` type description, or ''."""
    pkg, name = _split(msgtype)
    try:
        data = json.loads(_share_file(pkg, name, '.json').read_text())
    except (BagError, OSError, ValueError):
        return ''
    for entry in data.get('type_hashes', []):
        if entry.get('type_name') == f'{pkg}/msg/{name}':
            return entry.get('hash_string', '')
    return ''


@functools.lru_cache(maxsize=None)
def message_class(msgtype: str):
    """The rclpy message class of ``msgtype`` ('pkg/msg/Type')."""
    pkg, name = _split(msgtype)
    try:
        return getattr(importlib.import_module(f'{pkg}.msg'), name)
    except (ImportError, AttributeError):
        raise BagError(f'message type {msgtype} is not installed (no Python package '
                       f'{pkg}.msg with {name})') from None

"""Message definitions and type hashes from rosbags' ROS 2 Jazzy type store.

:func:`message_definition` is the flattened ros2msg text rosbag2 embeds in MCAP schemas (the
type's fields, then for every used complex type in depth-first order of first use a line of 80
``=``, a ``MSG: pkg/Type`` line and its fields), as rosbags' own writer embeds it: without the
``.msg`` files' comments. :func:`type_hash` is the RIHS01 hash ROS 2 gives the type (rclpy's
``topic_type_hash``).
"""

from __future__ import annotations

import functools
import importlib
import re

from rosbags.typesys import get_typestore, Stores

from pbc_formation.bag.errors import BagError

__all__ = ['message_definition', 'type_hash', 'message_class', 'SEPARATOR']

SEPARATOR = '=' * 80
# rosbags gives ``char`` the type id 13; ROS 2 hashes it as uint8 (3)
_CHAR = re.compile(r'^char\b', re.MULTILINE)


@functools.cache
def _store():
    return get_typestore(Stores.ROS2_JAZZY)


def _split(msgtype: str) -> tuple[str, str]:
    parts = msgtype.split('/')
    if len(parts) == 3 and parts[1] == 'msg' or len(parts) == 2:
        return parts[0], parts[-1]
    raise BagError(f'invalid message type {msgtype!r}; expected pkg/msg/Type')


def _known(msgtype: str) -> str:
    pkg, name = _split(msgtype)
    msgtype = f'{pkg}/msg/{name}'
    if msgtype not in _store().fielddefs:
        raise BagError(f'message type {msgtype} is not a ROS 2 Jazzy type known to rosbags')
    return msgtype


@functools.cache
def message_definition(msgtype: str) -> str:
    """The flattened ros2msg definition of ``msgtype`` ('pkg/msg/Type')."""
    return _store().generate_msgdef(_known(msgtype), ros_version=2)[0]


@functools.cache
def type_hash(msgtype: str) -> str:
    """The RIHS01 type hash of ``msgtype``; '' (unknown, as rosbag2 writes it) for a type
    with a ``char`` field, which rosbags hashes differently from ROS 2."""
    msgtype = _known(msgtype)
    if _CHAR.search(message_definition(msgtype)):
        return ''
    return _store().hash_rihs01(msgtype)


@functools.cache
def message_class(msgtype: str):
    """The rclpy message class of ``msgtype`` ('pkg/msg/Type')."""
    pkg, name = _split(msgtype)
    try:
        return getattr(importlib.import_module(f'{pkg}.msg'), name)
    except (ImportError, AttributeError):
        raise BagError(f'message type {msgtype} is not installed (no Python package '
                       f'{pkg}.msg with {name})') from None

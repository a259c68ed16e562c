"""DDS on this host only unless the user opts in: the policy of every entry point.

:func:`apply_policy` runs before any rclpy context is initialised, in the DDS commands of
:func:`pbc_formation.cli.main` and in every node executable
(:func:`pbc_formation.nodes.parameters.run_executable` and ``run_argparse_executable``).
Setting any of :data:`OPT_IN` opts out of it; otherwise the process gets
``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and the Fast DDS profile :data:`PROFILE` (UDPv4
on 127.0.0.1 only and shared memory); ``ROS_SECURITY_ENABLE=true`` without the DDS security
plugins is refused with one line (:class:`~pbc_formation.PbcError`). The table of what each
setting does, and why a profile and not ``LOCALHOST`` alone: docs/security.md.
"""

from __future__ import annotations

import glob
import os
from pathlib import Path
import sys

from pbc_formation import PbcError

__all__ = ['OPT_IN', 'PROFILE', 'PROFILE_VARIABLE', 'policy', 'apply_policy',
           'check_security']

PROFILE = Path(__file__).resolve().with_name('host_only.xml')
PROFILE_VARIABLE = 'FASTRTPS_DEFAULT_PROFILES_FILE'
RANGE_VARIABLE = 'ROS_AUTOMATIC_DISCOVERY_RANGE'
PEERS_VARIABLE = 'ROS_STATIC_PEERS'
OPT_IN = (RANGE_VARIABLE, PEERS_VARIABLE, PROFILE_VARIABLE)
# a string only in a Fast DDS built with the security plugins (builtin authentication)
_SECURITY_MARK = b'DDS:Auth:PKI-DH'


def opted_in(environ) -> list[str]:
    """The variables of :data:`OPT_IN` the user set (non-empty)."""
    return [name for name in OPT_IN if environ.get(name)]


def policy(environ, force: bool = False) -> dict:
    """The variables to set (name -> value; None: remove) for ``environ``.

    Empty when the user opted in; with ``force`` (the test session) host-only whatever the
    user set, static peers removed.
    """
    if opted_in(environ) and not force:
        return {}
    changes = {RANGE_VARIABLE: 'LOCALHOST', PROFILE_VARIABLE: str(PROFILE)}
    if environ.get(PEERS_VARIABLE) is not None:
        changes[PEERS_VARIABLE] = None
    return changes


def apply_policy(environ=None, force: bool = False) -> dict:
    """Check security, then apply :func:`policy` to ``environ`` (default ``os.environ``).

    Call before the first rclpy context is initialised (the middleware reads the variables
    then). Returns the changes made.
    """
    environ = os.environ if environ is None else environ
    check_security(environ)
    changes = policy(environ, force)
    for name, value in changes.items():
        if value is None:
            environ.pop(name, None)
        else:
            environ[name] = value
    return changes


def _fastdds_libraries(environ) -> list[str]:
    """Fast DDS shared libraries this process would load (its prefix, LD_LIBRARY_PATH)."""
    dirs = [os.path.join(sys.prefix, 'lib')] + [
        d for d in environ.get('LD_LIBRARY_PATH', '').split(os.pathsep) if d]
    found = []
    for d in dirs:
        for pattern in ('libfastrtps.so*', 'libfastdds.so*'):
            found.extend(p for p in sorted(glob.glob(os.path.join(d, pattern)))
                         if os.path.isfile(p) and not os.path.islink(p))
    return found


def _has_security(path: str) -> bool:
    import mmap
    with open(path, 'rb') as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as m:
        return m.find(_SECURITY_MARK) >= 0


def check_security(environ) -> None:
    """Refuse ``ROS_SECURITY_ENABLE=true`` where Fast DDS has no security plugins."""
    if environ.get('ROS_SECURITY_ENABLE') != 'true':     # rcl's test: exactly "true"
        return
    rmw = environ.get('RMW_IMPLEMENTATION', '')
    if rmw and not rmw.startswith('rmw_fastrtps'):
        return       # another middleware: its own checks
    libraries = _fastdds_libraries(environ)
    if libraries and not any(_has_security(p) for p in libraries):
        raise PbcError(f'ROS_SECURITY_ENABLE=true, but this Fast DDS ({libraries[0]}) has no '
                       'DDS security plugins (the PyPI ROS 2 wheels are built without them): '
                       'unset ROS_SECURITY_ENABLE, or use a ROS 2 install with SROS2 support')

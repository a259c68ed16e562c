"""Test-session environment for ROS 2.

This runs when pytest loads the conftest, before any test module (and so before rclpy) is
imported: the middleware reads these variables when a context is initialised.

- ``ROS_DOMAIN_ID``: kept if set (``make test`` sets one per run), else 1..100 from this
  process id, so that concurrent test runs on one machine do not discover each other; each
  pytest-xdist worker after the first moves it by 100.
- DDS on this host only, whatever the user set: the policy of every entry point
  (:func:`pbc_formation.nodes.dds.apply_policy`, forced: ``ROS_AUTOMATIC_DISCOVERY_RANGE=
  LOCALHOST``, the host-only Fast DDS profile, no ``ROS_STATIC_PEERS``); tests that need
  other settings give their subprocesses their own environment (test_netns.py).
- ``RMW_IMPLEMENTATION=rmw_fastrtps_cpp``: the only RMW the PyPI wheels provide.
"""

import os

import pytest

from pbc_formation.nodes.dds import apply_policy

_DEFAULTS = {
    'ROS_DOMAIN_ID': str(os.getpid() % 100 + 1),
    'RMW_IMPLEMENTATION': 'rmw_fastrtps_cpp',
}
for _name, _value in _DEFAULTS.items():
    if not os.environ.get(_name):  # unset or empty
        os.environ[_name] = _value
# pytest-xdist workers (`make test` runs two): worker k > 0 moves k * 100 domains up
# (modulo the 0..232 Fast DDS allows), so that parallel tests never discover each other.
_WORKER = os.environ.get('PYTEST_XDIST_WORKER', 'gw0')
if _WORKER.startswith('gw') and _WORKER[2:].isdigit() and int(_WORKER[2:]):
    os.environ['ROS_DOMAIN_ID'] = str(
        (int(os.environ['ROS_DOMAIN_ID']) + 100 * int(_WORKER[2:])) % 230 + 1)
apply_policy(force=True)


@pytest.fixture
def ctx():
    """A fresh rclpy Context per test (as rclpy's own tests do), shut down afterwards."""
    import rclpy
    context = rclpy.context.Context()
    rclpy.init(context=context, args=[])
    try:
        yield context
    finally:
        rclpy.try_shutdown(context=context)

"""Test-session environment for ROS 2.

This runs when pytest loads the conftest, before any test module (and so before rclpy) is
imported: the middleware reads these variables when a context is initialised.

- ``ROS_DOMAIN_ID``: kept if set (``make test`` sets one per run), else 1..100 from this
  process id, so that concurrent test runs on one machine do not discover each other.
- ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``: discovery stays on loopback.
- ``RMW_IMPLEMENTATION=rmw_fastrtps_cpp``: the only RMW the PyPI wheels provide.
"""

import os

import pytest

_DEFAULTS = {
    'ROS_DOMAIN_ID': str(os.getpid() % 100 + 1),
    'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST',
    'RMW_IMPLEMENTATION': 'rmw_fastrtps_cpp',
}
for _name, _value in _DEFAULTS.items():
    if not os.environ.get(_name):  # unset or empty
        os.environ[_name] = _value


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

"""Validation of input messages: :class:`MessageError`, :class:`InputLimits` (the ``input.*``
parameters) and the checked stamp, pose, twist and values every reader and codec uses."""

from __future__ import annotations

import math
from math import isfinite

from pbc_formation import PbcError
from pbc_formation.core.dynamics import quaternion_yaw as yaw
from pbc_formation.nodes.schema import INPUT_PARAMETERS

__all__ = ['MessageError', 'REJECT_REASONS', 'INPUT_PARAMETERS', 'InputLimits', 'WORLD_FRAME',
           'checked_stamp', 'checked_pose', 'check_frame', 'checked_twist', 'checked_pair',
           'yaw']

WORLD_FRAME = 'world'
# Why an input message was rejected (the per-reason counters of the nodes' diagnostics).
REJECT_REASONS = ('malformed', 'non_finite', 'out_of_range', 'quaternion', 'frame_id',
                  'out_of_order', 'future')
UNIT_NORM = 1e-12       # |q| this close to 1 is used as it is (bit for bit as before)


class MessageError(PbcError, ValueError):
    """A message that cannot be converted (the text says why; ``reason`` is one of
    :data:`REJECT_REASONS`)."""

    def __init__(self, text: str, reason: str = 'malformed'):
        super().__init__(text)
        self.reason = reason


class InputLimits:
    """What a pose / odometry input must satisfy (the ``input.*`` parameters).

    * ``frame_id``: the only accepted ``header.frame_id`` of poses (an empty one too is
      rejected);
    * position: x, y, z and the quaternion finite, |x|, |y| <= ``max_position`` [m];
    * orientation: | |q| - 1 | <= ``quaternion_tolerance``: q is normalised before the yaw is
      taken; otherwise (a zero quaternion included) rejected;
    * twist: |v| <= ``max_speed`` [m/s], |w| <= ``max_yaw_rate`` [rad/s], finite;
    * stamp: ``sec >= 0`` and ``nanosec < 1e9`` (checked here); ordering and the future bound
      ``max_future`` [s] are checked by the controller, which knows the last frame and its
      clock.
    """

    def __init__(self, frame_id: str = WORLD_FRAME, max_position: float = 1000.0,
                 max_speed: float = 50.0, max_yaw_rate: float = 100.0,
                 quaternion_tolerance: float = 0.01, max_future: float = 1.0):
        self.frame_id = frame_id
        self.max_position = float(max_position)
        self.max_speed = float(max_speed)
        self.max_yaw_rate = float(max_yaw_rate)
        self.quaternion_tolerance = float(quaternion_tolerance)
        self.max_future_ns = int(round(float(max_future) * 1e9))

    @classmethod
    def from_values(cls, values: dict) -> 'InputLimits':
        """From a node's typed parameter values (``input.*``, defaults where absent)."""
        kw = {name.split('.', 1)[1]: values[name] for name in INPUT_PARAMETERS
              if name in values}
        return cls(**kw)


DEFAULT_LIMITS = InputLimits()


def checked_stamp(sec: int, nanosec: int, what: str) -> int:
    """Integer nanoseconds of a ``builtin_interfaces/Time``; MessageError if invalid."""
    if sec < 0 or not 0 <= nanosec < 1_000_000_000:
        raise MessageError(f'{what}: invalid stamp sec={sec}, nanosec={nanosec}')
    return sec * 1_000_000_000 + nanosec


def checked_pose(x, y, z, qx, qy, qz, qw, limits: InputLimits, what: str) -> float:
    """Yaw [rad] of a validated pose (see :class:`InputLimits`); MessageError otherwise."""
    vals = (x, y, z, qx, qy, qz, qw)
    if not all(math.isfinite(q) for q in vals):
        raise MessageError(f'{what}: non-finite value in {list(vals)}', 'non_finite')
    lim = limits.max_position
    if abs(x) > lim or abs(y) > lim:
        raise MessageError(f'{what}: position ({x!r}, {y!r}) outside +-{lim:g} m '
                           '(input.max_position)', 'out_of_range')
    norm = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    if not abs(norm - 1.0) <= limits.quaternion_tolerance:
        raise MessageError(f'{what}: quaternion norm {norm!r}, expected 1 +- '
                           f'{limits.quaternion_tolerance:g} (input.quaternion_tolerance)',
                           'quaternion')
    if abs(norm - 1.0) > UNIT_NORM:
        qx, qy, qz, qw = qx / norm, qy / norm, qz / norm, qw / norm
    return yaw(qx, qy, qz, qw)


def check_frame(frame_id: str, limits: InputLimits, what: str) -> None:
    """MessageError (reason ``frame_id``) unless ``frame_id`` is ``limits.frame_id``."""
    if frame_id != limits.frame_id:
        raise MessageError(f'{what}: frame_id {frame_id!r}, expected {limits.frame_id!r} '
                           '(input.frame_id)', 'frame_id')


def checked_twist(v: float, w: float, limits: InputLimits | None, what: str = 'odom'):
    """(v [m/s], w [rad/s]), finite and within ``limits``; MessageError otherwise."""
    limits = limits or DEFAULT_LIMITS
    if not (math.isfinite(v) and math.isfinite(w)):
        raise MessageError(f'{what}: non-finite twist {[v, w]}', 'non_finite')
    if abs(v) > limits.max_speed or abs(w) > limits.max_yaw_rate:
        raise MessageError(f'{what}: twist (v, w) = ({v!r}, {w!r}) beyond '
                           f'({limits.max_speed:g} m/s, {limits.max_yaw_rate:g} rad/s) '
                           '(input.max_speed, input.max_yaw_rate)', 'out_of_range')
    return v, w


def checked_pair(a: float, b: float, what: str, robot: str = '') -> tuple:
    """(a, b) if both are finite (a wheel pair, checked per frame by every driver: no list,
    the text built on failure only); MessageError (reason ``non_finite``) otherwise."""
    if isfinite(a) and isfinite(b):
        return a, b
    where = f'{robot}: {what}' if robot else what
    raise MessageError(f'{where}: non-finite value in {[a, b]}', 'non_finite')

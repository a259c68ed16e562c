"""``sensor_msgs/JointState`` of wheels: one robot's command (``<robot>/wheel_torques``,
``<robot>/wheel_cmd``: effort [tau_L, tau_R] of ``left_wheel``, ``right_wheel``) and the
fleet's (``formation/wheel_torques``: effort, ``formation/wheel_states``: velocity, of
``<robot>/left``, ``<robot>/right`` in config order); builders, the reader by name, codecs."""

from __future__ import annotations

import array
import struct
from collections.abc import Sequence

import numpy as np
from sensor_msgs.msg import JointState

from pbc_formation.nodes.msgs.cdr import STAMP, CdrLayout
from pbc_formation.nodes.msgs.fields import set_stamp, split_ns
from pbc_formation.nodes.msgs.limits import (InputLimits, MessageError, checked_pair,
                                             checked_stamp, checked_twist)

__all__ = ['WHEEL_NAMES', 'wheel_msg', 'wheel_efforts', 'joint_values', 'WheelCodec',
           'fleet_wheel_names', 'fleet_wheel_msg', 'FleetWheelCodec', 'FleetWheelStateCodec']

WHEEL_NAMES = ('left_wheel', 'right_wheel')


def joint_values(msg: JointState, field: str, wanted: Sequence[str], what: str,
                 cache: list | None = None):
    """(stamp_ns, [``field`` value of each joint in ``wanted``]) looked up by name (other
    joints may be listed too); MessageError if names and values differ in length, a wanted
    joint is missing or listed twice, or the stamp is invalid. ``cache``: the caller's
    [names, index] of the last name list, compared (not hashed: new strings) before the index
    is built again (a driver reading a foreign fleet message at N = 100: 94 -> 72 us)."""
    names, values = tuple(msg.name), getattr(msg, field)
    if len(values) != len(names):
        raise MessageError(f'{what}: {len(names)} names but {len(values)} {field} values')
    if cache and cache[0] == names:
        index = cache[1]
    else:
        index = {}
        for k, name in enumerate(names):
            index[name] = -1 if name in index else k        # -1: listed twice
        if cache is not None:
            cache[:] = [names, index]
    out = []
    for name in wanted:
        k = index.get(name)
        if k is None or k < 0:
            raise MessageError(f'{what}: {name} listed twice' if k is not None else
                               f'{what}: no {name} among {len(names)} names')
        out.append(float(values[k]))
    st = msg.header.stamp
    return checked_stamp(st.sec, st.nanosec, what), out


def wheel_msg(tau_l: float, tau_r: float, stamp_ns: int) -> JointState:
    """``sensor_msgs/JointState`` with effort [tau_L, tau_R] [N m]."""
    msg = JointState(name=list(WHEEL_NAMES), effort=[float(tau_l), float(tau_r)])
    set_stamp(msg.header, stamp_ns)
    return msg


def wheel_efforts(msg: JointState):
    """(stamp_ns, tau_L, tau_R) looked up by wheel name; raises MessageError if unusable."""
    stamp, (tau_l, tau_r) = joint_values(msg, 'effort', WHEEL_NAMES, 'wheel command')
    return (stamp, *checked_pair(tau_l, tau_r, 'wheel command'))


class WheelCodec:
    """``wheel_torques`` / ``wheel_cmd`` (:func:`wheel_msg`) as CDR bytes."""

    def __init__(self):
        self.layout = CdrLayout(wheel_msg(0.0, 0.0, 0),
                                STAMP + [('d', ('effort', 0)), ('d', ('effort', 1))])

    def encode(self, tau_l: float, tau_r: float, stamp_ns: int) -> bytes:
        return self.layout.encode(*split_ns(stamp_ns), tau_l, tau_r)

    def decode(self, raw: bytes):
        """(stamp_ns, tau_L, tau_R) like :func:`wheel_efforts`."""
        vals = self.layout.decode(raw)
        if vals is None:
            return wheel_efforts(self.layout.deserialize(raw))
        sec, nsec, tau_l, tau_r = vals
        checked_pair(tau_l, tau_r, 'wheel command')
        return checked_stamp(sec, nsec, 'wheel command'), tau_l, tau_r


# -- the fleet --------------------------------------------------------------------------------
def fleet_wheel_names(robots: Sequence[str]) -> list:
    """Joint names of the fleet's messages: ``['<robot>/left', '<robot>/right', ...]`` in
    config order."""
    return [f'{r}/{side}' for r in robots for side in ('left', 'right')]


def fleet_wheel_msg(robots: Sequence[str], left, right, stamp_ns: int,
                    field: str = 'effort') -> JointState:
    """``sensor_msgs/JointState`` of the whole fleet, stamp = the pose frame's, names from
    :func:`fleet_wheel_names`, ``field`` [left1, right1, left2, ...], the other two empty:
    ``effort`` the wheel torques [N m] (``formation/wheel_torques``), ``velocity`` the wheel
    speeds [rad/s] like a robot's ``joint_states`` (``formation/wheel_states``)."""
    msg = JointState(name=fleet_wheel_names(robots))
    set_stamp(msg.header, stamp_ns)
    vals = np.empty(2 * len(robots))
    vals[0::2] = np.asarray(left, float)
    vals[1::2] = np.asarray(right, float)
    setattr(msg, field, array.array('d', vals.tolist()))
    return msg


class FleetWheelCodec:
    """``formation/wheel_torques`` (:func:`fleet_wheel_msg`) as CDR bytes.

    The controller encodes (tau_L, tau_R) arrays (N,); a driver decodes its own pair with
    :meth:`decode_robot`. In this layout the joint names are constant bytes and the efforts
    are one contiguous run of 2N little-endian doubles, so encoding is a join of bytes and a
    driver reads two doubles at a fixed offset after comparing the constant bytes: first with
    this encoder's padding (one comparison, our own messages), else byte run by byte run
    without the padding (rclpy and rclcpp leave CDR padding uninitialised). Any other layout
    (another robot list or order, other names, lengths) is deserialized and looked up by
    name (:func:`joint_values`, the index cached per name list).
    """

    def __init__(self, robots: Sequence[str]):
        self.robots = list(robots)
        n = self.n = len(self.robots)
        layout = self._layout = CdrLayout(
            fleet_wheel_msg(self.robots, np.zeros(n), np.zeros(n), 0),
            STAMP + [('d', ('effort', k)) for k in range(2 * n)])
        raw, self.size = layout.template, layout.size
        self._stamp_at, self._eff_at = layout.offsets[0], layout.offsets[2]
        if layout.offsets != [self._stamp_at, self._stamp_at + 4] + [
                self._eff_at + 8 * k for k in range(2 * n)]:
            raise RuntimeError('FleetWheelCodec: stamp or efforts not contiguous')
        self._head = raw[:self._stamp_at]
        self._mid = raw[self._stamp_at + 8:self._eff_at]
        self._tail = raw[self._eff_at + 16 * n:]
        self._stamp = struct.Struct('<iI')
        self._pair = struct.Struct('<2d')
        self._own = {r: i for i, r in enumerate(self.robots)}
        self._names = []        # [names, index] of the last foreign name list

    def encode(self, tau_l, tau_r, stamp_ns: int) -> bytes:
        """Serialized message of wheel torques (N,) [N m] for the frame at ``stamp_ns``."""
        eff = np.empty(2 * self.n, dtype='<f8')
        eff[0::2] = tau_l
        eff[1::2] = tau_r
        return b''.join((self._head, self._stamp.pack(*split_ns(int(stamp_ns))), self._mid,
                         eff.tobytes(), self._tail))

    def decode_robot(self, raw: bytes, robot: str):
        """(stamp_ns, tau_L, tau_R) of ``robot``; MessageError if the message does not carry
        the robot, has names and efforts of different lengths, or its values are not finite."""
        what = 'fleet wheel torques'
        index = self._own.get(robot)
        if index is not None and len(raw) == self.size and (
                (raw.startswith(self._head) and raw.endswith(self._tail) and
                 raw[self._stamp_at + 8:self._eff_at] == self._mid) or
                self._layout.matches(raw)):
            sec, nsec = self._stamp.unpack_from(raw, self._stamp_at)
            stamp = checked_stamp(sec, nsec, what)
            tau_l, tau_r = self._pair.unpack_from(raw, self._eff_at + 16 * index)
        else:
            stamp, (tau_l, tau_r) = joint_values(self._layout.deserialize(raw), 'effort',
                                                 (f'{robot}/left', f'{robot}/right'), what,
                                                 self._names)
        checked_pair(tau_l, tau_r, what, robot)
        return stamp, tau_l, tau_r


class FleetWheelStateCodec:
    """``formation/wheel_states`` (:func:`fleet_wheel_msg`, velocity) as CDR bytes, converted with
    the drive geometry (wheel radius r_w, half track c, (N,) each; docs/theory.md):

        omega_L = (v - c w) / r_w,  omega_R = (v + c w) / r_w     (:meth:`encode`)
        v = r_w (omega_R + omega_L) / 2,  w = r_w (omega_R - omega_L) / (2 c)   (:meth:`decode`)

    (the operations of :func:`pbc_formation.core.drive.wheel_speeds` / ``body_velocity``, on
    floats). :meth:`decode` validates like odometry (``input.max_speed``,
    ``input.max_yaw_rate``, finite) and needs every robot's two entries; a message of another
    layout (other names, order or robots, position or effort filled) is deserialized and
    read by name (:func:`joint_values`).
    """

    def __init__(self, robots: Sequence[str], wheel_radius, half_track,
                 limits: InputLimits | None = None):
        self.robots = list(robots)
        n = self.n = len(self.robots)
        self.limits = limits
        self.layout = CdrLayout(
            fleet_wheel_msg(self.robots, np.zeros(n), np.zeros(n), 0, 'velocity'),
            STAMP + [('d', ('velocity', k)) for k in range(2 * n)])
        self._geometry = list(zip(*(np.broadcast_to(np.asarray(v, float), (n,)).tolist()
                                    for v in (wheel_radius, half_track))))
        self._names = fleet_wheel_names(self.robots)     # read by name: in config order

    def encode(self, v, w, stamp_ns: int) -> bytes:
        """Serialized wheel speeds of body velocities v [m/s], w [rad/s] (N,)."""
        vel = []
        for vi, wi, (r, c) in zip(v, w, self._geometry):
            vel.append((vi - c * wi) / r)
            vel.append((vi + c * wi) / r)
        return self.layout.encode(*split_ns(int(stamp_ns)), *vel)

    def decode(self, raw: bytes):
        """(stamp_ns, v list (N,) [m/s], w list (N,) [rad/s]) in this codec's robot order;
        MessageError (reason malformed, non_finite, out_of_range) otherwise."""
        vals = self.layout.decode(raw)
        if vals is None:
            stamp, vel = joint_values(self.layout.deserialize(raw), 'velocity', self._names,
                                      'wheel states')
        else:
            stamp, vel = checked_stamp(vals[0], vals[1], 'wheel states'), vals[2:]
        v, w = [], []
        for i, (r, c) in enumerate(self._geometry):
            om_l, om_r = vel[2 * i], vel[2 * i + 1]
            vi, wi = checked_twist(r * (om_r + om_l) / 2, r * (om_r - om_l) / (2 * c),
                                   self.limits)
            v.append(vi)
            w.append(wi)
        return stamp, v, w

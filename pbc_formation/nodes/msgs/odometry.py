"""Body velocities: ``nav_msgs/Odometry`` (``<robot>/odom``, true pose and twist; builder,
codec) and ``geometry_msgs/TwistStamped`` (``<robot>/cmd_vel`` of a velocity-
commanded base, issue 7)."""

from __future__ import annotations

import math

from geometry_msgs.msg import TwistStamped
from nav_msgs.msg import Odometry

from pbc_formation.nodes.msgs.cdr import STAMP, CdrLayout, pose_slots
from pbc_formation.nodes.msgs.fields import set_pose, set_stamp, split_ns
from pbc_formation.nodes.msgs.limits import (WORLD_FRAME, InputLimits, MessageError,
                                             checked_stamp, checked_twist)

__all__ = ['odometry_msg', 'OdometryCodec', 'twist_stamped_msg', 'twist_stamped_to_vw']


def odometry_msg(robot: str, x: float, y: float, th: float, v: float, w: float,
                 stamp_ns: int, frame_id: str = WORLD_FRAME) -> Odometry:
    """``nav_msgs/Odometry``: pose in ``world``, twist in ``<robot>/base_link`` (v, w)."""
    msg = Odometry(child_frame_id=f'{robot}/base_link')
    msg.header.frame_id = frame_id
    set_stamp(msg.header, stamp_ns)
    set_pose(msg.pose.pose, float(x), float(y), float(th))
    msg.twist.twist.linear.x = float(v)
    msg.twist.twist.angular.z = float(w)
    return msg


class OdometryCodec:
    """``<robot>/odom`` (:func:`odometry_msg`) as CDR bytes."""

    def __init__(self, robot: str, frame_id: str = WORLD_FRAME,
                 limits: InputLimits | None = None):
        self.limits = limits
        slots = STAMP + pose_slots(('pose', 'pose')) + [
            ('d', ('twist', 'twist', 'linear', 'x')), ('d', ('twist', 'twist', 'angular', 'z'))]
        self.layout = CdrLayout(odometry_msg(robot, 0.0, 0.0, 0.0, 0.0, 0.0, 0, frame_id),
                                slots)

    def encode(self, x, y, th, v, w, stamp_ns: int) -> bytes:
        half = 0.5 * th
        return self.layout.encode(*split_ns(stamp_ns), x, y, math.sin(half), math.cos(half),
                                  v, w)

    def decode_twist(self, raw: bytes):
        """(stamp_ns, v [m/s], w [rad/s]); MessageError for an invalid stamp, NaN or Inf or
        a twist beyond the limits (:class:`InputLimits`)."""
        vals = self.layout.decode(raw)
        if vals is None:        # another layout (frame ids, covariances): the message's
            msg = self.layout.deserialize(raw)
            st, tw = msg.header.stamp, msg.twist.twist
            sec, nsec, v, w = st.sec, st.nanosec, tw.linear.x, tw.angular.z
        else:
            sec, nsec, _, _, _, _, v, w = vals
        return checked_stamp(sec, nsec, 'odom'), *checked_twist(v, w, self.limits)


def twist_stamped_msg(v: float, w: float, stamp_ns: int, frame_id: str = '') -> TwistStamped:
    """``geometry_msgs/TwistStamped`` for a differential drive: linear.x = v [m/s],
    angular.z = w [rad/s] (what ros2_control's diff_drive_controller reads)."""
    msg = TwistStamped()
    set_stamp(msg.header, stamp_ns)
    msg.header.frame_id = frame_id
    msg.twist.linear.x = float(v)
    msg.twist.angular.z = float(w)
    return msg


def twist_stamped_to_vw(msg: TwistStamped):
    """(stamp_ns, v, w) of a TwistStamped; :class:`MessageError` for an invalid stamp, a
    non-finite value or a component a differential drive cannot follow (linear.y/z,
    angular.x/y not zero)."""
    lin, ang = msg.twist.linear, msg.twist.angular
    vals = [lin.x, lin.y, lin.z, ang.x, ang.y, ang.z]
    if not all(math.isfinite(q) for q in vals):
        raise MessageError(f'cmd_vel: non-finite value in {vals}', 'non_finite')
    if lin.y or lin.z or ang.x or ang.y:
        raise MessageError(f'cmd_vel: a differential drive takes linear.x and angular.z '
                           f'only, got {vals}')
    st = msg.header.stamp
    return checked_stamp(st.sec, st.nanosec, 'cmd_vel'), float(lin.x), float(ang.z)

"""``geometry_msgs/PoseArray`` (``mocap/poses``, one frame of the fleet) and
``geometry_msgs/PoseStamped`` (``<robot>/pose``): builders, readers and codecs."""

from __future__ import annotations

import math
import struct

import numpy as np
from geometry_msgs.msg import Pose, PoseArray, PoseStamped

from pbc_formation.nodes.msgs.cdr import STAMP, CdrLayout, pose_slots
from pbc_formation.nodes.msgs.fields import set_pose, set_stamp, split_ns
from pbc_formation.nodes.msgs.limits import (DEFAULT_LIMITS, UNIT_NORM, WORLD_FRAME,
                                             InputLimits, MessageError, check_frame,
                                             checked_pose, checked_stamp)

__all__ = ['pose_array_msg', 'pose_array_to_arrays', 'PoseArrayCodec', 'pose_stamped_msg',
           'PoseStampedCodec']

_YAW_LOOP_MAX = 16     # robots up to which plain floats beat numpy (its per-call overhead)


def pose_array_msg(x, y, th, stamp_ns: int, frame_id: str = WORLD_FRAME) -> PoseArray:
    """``geometry_msgs/PoseArray`` of one mocap frame, robots in config order."""
    msg = PoseArray()
    msg.header.frame_id = frame_id
    set_stamp(msg.header, stamp_ns)
    for a, b, c in zip(*(np.asarray(v, float).tolist() for v in (x, y, th))):
        msg.poses.append(Pose())
        set_pose(msg.poses[-1], a, b, c)
    return msg


def pose_array_to_arrays(msg: PoseArray, n: int, limits: InputLimits | None = None):
    """(stamp_ns, x, y, th), arrays (n,); raises MessageError for a wrong length, NaN or a
    pose that violates ``limits`` (:class:`InputLimits`; the frame id is checked by the
    codec)."""
    limits = limits or DEFAULT_LIMITS
    if len(msg.poses) != n:
        raise MessageError(f'mocap/poses: {len(msg.poses)} poses, expected {n} (one per robot)')
    xyz = np.empty((3, n))
    for i, p in enumerate(msg.poses):
        q, o = p.position, p.orientation
        xyz[0, i] = q.x
        xyz[1, i] = q.y
        xyz[2, i] = checked_pose(q.x, q.y, q.z, o.x, o.y, o.z, o.w, limits,
                                 f'mocap/poses[{i}]')
    st = msg.header.stamp
    return checked_stamp(st.sec, st.nanosec, 'mocap/poses'), xyz[0], xyz[1], xyz[2]


class PoseArrayCodec:
    """``mocap/poses`` of ``n`` robots in ``frame_id`` as CDR bytes; :meth:`decode` validates
    with ``limits`` (:class:`InputLimits`, whose ``frame_id`` replaces ``frame_id``)."""

    def __init__(self, n: int, frame_id: str = WORLD_FRAME, limits: InputLimits | None = None):
        self.n = n
        self.limits = limits or InputLimits(frame_id=frame_id)
        proto = pose_array_msg(np.zeros(n), np.zeros(n), np.zeros(n), 0, self.limits.frame_id)
        slots = list(STAMP)
        for i in range(n):
            slots += pose_slots(('poses', i))
        self.layout = CdrLayout(proto, slots)
        # the poses are one run of 7 doubles each (position x y z, orientation x y z w):
        # decoding reads them with one numpy view instead of unpacking 4 N numbers
        off = self.layout.offsets
        self._poses_at = off[2] if n else None
        if n and off[2:] != [off[2] + 56 * i + d for i in range(n) for d in (0, 8, 40, 48)]:
            self._poses_at = None
        self._stamp = struct.Struct('<iI')

    def encode(self, x, y, th, stamp_ns: int) -> bytes:
        vals = list(split_ns(stamp_ns))
        for a, b, c in zip(np.asarray(x, float).tolist(), np.asarray(y, float).tolist(),
                           np.asarray(th, float).tolist()):
            half = 0.5 * c
            vals += (a, b, math.sin(half), math.cos(half))
        return self.layout.encode(*vals)

    def decode(self, raw: bytes):
        """(stamp_ns, x, y, th) like :func:`pose_array_to_arrays`; MessageError if unusable."""
        layout, lim = self.layout, self.limits
        if not layout.matches(raw):
            msg = layout.deserialize(raw)
            check_frame(msg.header.frame_id, lim, 'mocap/poses')
            return pose_array_to_arrays(msg, self.n, lim)
        if self._poses_at is None or self.n <= _YAW_LOOP_MAX:
            # few robots: plain floats (numpy's per-call overhead dominates here); the
            # layout fixes z = qx = qy = 0
            vals = layout._struct.unpack_from(raw, 0)
            stamp = checked_stamp(vals[0], vals[1], 'mocap/poses')
            xs, ys = vals[2::4], vals[3::4]
            th = [checked_pose(x, y, 0.0, 0.0, 0.0, qz, qw, lim, f'mocap/poses[{i}]')
                  for i, (x, y, qz, qw) in enumerate(zip(xs, ys, vals[4::4], vals[5::4]))]
            return stamp, np.array(xs), np.array(ys), np.array(th)
        sec, nsec = self._stamp.unpack_from(raw, layout.offsets[0])
        stamp = checked_stamp(sec, nsec, 'mocap/poses')
        v = np.frombuffer(raw, '<f8', 7 * self.n, self._poses_at).reshape(self.n, 7)
        x, y, qz, qw = v[:, 0].copy(), v[:, 1].copy(), v[:, 5], v[:, 6]
        norm = np.hypot(qz, qw)
        if not (np.all(np.abs(v[:, :2]) <= lim.max_position) and
                np.all(np.abs(norm - 1.0) <= lim.quaternion_tolerance)):
            # the exact reason (and the non-finite case) from the scalar check
            for i, (a, b, c, d) in enumerate(zip(x.tolist(), y.tolist(), qz.tolist(),
                                                 qw.tolist())):
                checked_pose(a, b, 0.0, 0.0, 0.0, c, d, lim, f'mocap/poses[{i}]')
        if np.any(np.abs(norm - 1.0) > UNIT_NORM):
            qz, qw = qz / norm, qw / norm
        # the yaw by libm's atan2, as the reference (math.atan2): numpy's arctan2 has SIMD
        # forms (AVX-512) that differ from libm by an ulp
        th = np.array(list(map(math.atan2, (2.0 * (qw * qz + 0.0)).tolist(),
                               (1.0 - 2.0 * (0.0 + qz * qz)).tolist())))
        return stamp, x, y, th


def pose_stamped_msg(x: float, y: float, th: float, stamp_ns: int,
                     frame_id: str = WORLD_FRAME) -> PoseStamped:
    """``geometry_msgs/PoseStamped`` of one rigid body."""
    msg = PoseStamped()
    msg.header.frame_id = frame_id
    set_stamp(msg.header, stamp_ns)
    set_pose(msg.pose, float(x), float(y), float(th))
    return msg


class PoseStampedCodec:
    """``<robot>/pose`` (:func:`pose_stamped_msg`) as CDR bytes."""

    def __init__(self, frame_id: str = WORLD_FRAME, limits: InputLimits | None = None):
        self.limits = limits or InputLimits(frame_id=frame_id)
        self.layout = CdrLayout(pose_stamped_msg(0.0, 0.0, 0.0, 0, self.limits.frame_id),
                                STAMP + pose_slots(('pose',)))

    def encode(self, x: float, y: float, th: float, stamp_ns: int) -> bytes:
        half = 0.5 * th
        return self.layout.encode(*split_ns(stamp_ns), x, y, math.sin(half), math.cos(half))

    def decode(self, raw: bytes):
        """(stamp_ns, x, y, th); MessageError for another frame id, NaN or Inf, or a pose
        that violates the limits."""
        vals = self.layout.decode(raw)
        if vals is None:
            msg = self.layout.deserialize(raw)
            check_frame(msg.header.frame_id, self.limits, 'pose')
            q, o, st = msg.pose.position, msg.pose.orientation, msg.header.stamp
            th = checked_pose(q.x, q.y, q.z, o.x, o.y, o.z, o.w, self.limits, 'pose')
            return checked_stamp(st.sec, st.nanosec, 'pose'), float(q.x), float(q.y), th
        sec, nsec, x, y, qz, qw = vals
        th = checked_pose(x, y, 0.0, 0.0, 0.0, qz, qw, self.limits, 'pose')
        return checked_stamp(sec, nsec, 'pose'), x, y, th

"""Mocap input mapping (issue 7): per-robot pose topic names and the missing/late report.

Pure Python (no rclpy), used by the controller (subscriptions) and the simulator (its
per-robot pose output, so that it can stand in for a lab's mocap driver).

* :func:`pose_topics`: the topic of every robot from ``mocap.topic_pattern`` (``{robot}``
  and ``{body}`` replaced; ``{robot}/pose``, relative, is the suite's own name;
  ``/vrpn_mocap/{body}/pose`` is what the vrpn_mocap driver publishes) and ``mocap.bodies``
  (one rigid-body name per robot; default the robot names).
* :class:`MocapMonitor`: wraps a :class:`~pbc_formation.nodes.backend.FrameAssembler` and
  counts, per body, the inputs that came *late* (stamped at or before a frame that was
  already assembled, so they were dropped; the controller also counts here the poses its
  input check rejects as ``out_of_order``) and the frames that were dropped *missing* that
  body (an incomplete frame overtaken by a complete newer one, or pushed out of the queue).
"""

from __future__ import annotations

import re

from pbc_formation.core.errors import ConfigError

__all__ = ['pose_topics', 'MocapMonitor']

_TOKEN = re.compile(r'^[A-Za-z_][A-Za-z0-9_]*$')


def pose_topics(pattern: str, robots, bodies=None) -> list:
    """Per-robot pose topic names (see the module docstring); ConfigError when invalid."""
    robots = list(robots)
    if bodies is None:
        bodies = robots
    bodies = list(bodies)
    if len(bodies) != len(robots):
        raise ConfigError('mocap.bodies', bodies, f'{len(robots)} names, one per robot '
                          f'({", ".join(robots)})')
    for body in bodies:
        if not _TOKEN.match(body):
            raise ConfigError('mocap.bodies', body, 'names of letters, digits and _ '
                              'starting with a letter or _ (ROS name tokens)')
    if '{robot}' not in pattern and '{body}' not in pattern:
        raise ConfigError('mocap.topic_pattern', pattern, "a topic name containing '{robot}' "
                          "or '{body}', e.g. '/vrpn_mocap/{body}/pose'")
    topics = []
    for robot, body in zip(robots, bodies):
        try:
            name = pattern.format(robot=robot, body=body)
        except (KeyError, IndexError, ValueError):
            raise ConfigError('mocap.topic_pattern', pattern, "only the fields {robot} and "
                              "{body}") from None
        tokens = name[1:].split('/') if name.startswith('/') else name.split('/')
        if not all(_TOKEN.match(t) for t in tokens):
            raise ConfigError('mocap.topic_pattern', pattern, f'a valid ROS topic name '
                              f'(got {name!r} for {robot})')
        topics.append(name)
    if len(set(topics)) != len(topics):
        raise ConfigError('mocap.topic_pattern', pattern, 'a different topic per robot')
    return topics


class MocapMonitor:
    """Per-body counts of late inputs and of dropped frames that missed the body.

    State: ``late`` and ``missing`` (one int per body), ``last_stamp`` (last stamp per body,
    ns, -1: never). ``bodies``: the names used in the report.
    """

    def __init__(self, bodies):
        self.bodies = list(bodies)
        n = len(self.bodies)
        self.late = [0] * n
        self.missing = [0] * n
        self.last_stamp = [-1] * n

    def add_pose(self, assembler, i: int, stamp_ns: int, x, y, th):
        """``assembler.add_pose`` with the bookkeeping; returns its result."""
        last = assembler.last_ns
        if last is not None and stamp_ns <= last + assembler.tolerance_ns:
            self.late[i] += 1
        self.last_stamp[i] = max(self.last_stamp[i], int(stamp_ns))
        before = list(assembler.pending)
        out = assembler.add_pose(i, stamp_ns, x, y, th)
        emitted = out[0] if out is not None else None
        for fr in before:
            if any(fr is p for p in assembler.pending) or fr.stamp == emitted:
                continue
            for j, have in enumerate(fr.have_pose):
                if not have:
                    self.missing[j] += 1
        return out

    def report(self) -> dict:
        """Diagnostics KeyValues: ``mocap_missing`` / ``mocap_late`` as 'body:count' lists
        of the bodies with a non-zero count (empty: none), and their totals."""
        def fmt(counts):
            return ','.join(f'{b}:{c}' for b, c in zip(self.bodies, counts) if c)
        return {'mocap_missing': fmt(self.missing), 'mocap_late': fmt(self.late),
                'mocap_missing_total': sum(self.missing), 'mocap_late_total': sum(self.late)}

    def silent(self, now_ns: int, age_ns: int) -> list:
        """Bodies not heard of for more than ``age_ns`` before ``now_ns`` (or never)."""
        return [b for b, s in zip(self.bodies, self.last_stamp)
                if s < 0 or now_ns - s > age_ns]

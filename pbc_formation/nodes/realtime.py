"""Scheduling of a control process: real-time priority and garbage-collection policy.

The controller's late cycles on a shared machine are scheduling delays and, in a long run,
pauses of Python's cyclic garbage collector, not compute (docs/performance.md). Two start-up
settings address them (parameters ``realtime.priority`` and ``realtime.gc``, docs/nodes.md):

* :func:`set_fifo_priority`: SCHED_FIFO for every thread of the process (the executor, the
  DDS receive and event threads; threads created later inherit it from their creator),
  with ``SCHED_RESET_ON_FORK`` so that child processes get normal scheduling. The kernel's
  real-time throttling (``sched_rt_runtime_us``, 95 % by default) still bounds a runaway.
* :class:`GcPolicy`: ``freeze`` moves the start-up heap into the permanent generation;
  ``frame`` also turns the automatic collector off and collects right after a frame's
  torques are published, once the young generation holds more than its usual threshold
  (with the older generations every 10th time, as Python's own scheme), and from the fault
  check while no frame comes; ``auto`` leaves Python's defaults.

Both are process-wide (in the one-process bring-up, the simulator and the drivers too).
Pure functions of the standard library; no rclpy.
"""

from __future__ import annotations

import gc
import os

__all__ = ['set_fifo_priority', 'GcPolicy', 'GC_MODES']

GC_MODES = ('freeze', 'frame', 'auto')


def set_fifo_priority(priority: int) -> str | None:
    """SCHED_FIFO at ``priority`` (1-99) for every thread of this process, children not
    inheriting it. Returns None on success, else the reason (no permission, not Linux);
    ``priority`` 0 changes nothing and returns None."""
    if priority <= 0:
        return None
    if not hasattr(os, 'sched_setscheduler') or not os.path.isdir('/proc/self/task'):
        return 'SCHED_FIFO is not available on this system'
    policy = os.SCHED_FIFO | getattr(os, 'SCHED_RESET_ON_FORK', 0)
    param = os.sched_param(int(priority))
    try:
        for tid in os.listdir('/proc/self/task'):
            try:
                os.sched_setscheduler(int(tid), policy, param)
            except ProcessLookupError:      # a thread that ended meanwhile
                pass
    except PermissionError as exc:
        return f'no permission for SCHED_FIFO ({exc.strerror}; needs CAP_SYS_NICE or ' \
               f'an rtprio limit, e.g. in /etc/security/limits.conf)'
    return None


class GcPolicy:
    """The garbage-collection policy ``mode`` (one of :data:`GC_MODES`) of this process.

    ``apply()`` once after start-up (``release()`` undoes it); with ``frame``, call
    ``after_frame()`` after each frame's output is published (cheap: one ``gc.get_count()``
    when nothing is due) and ``idle()`` from a periodic check. ``collections`` counts the
    collections it ran.
    """

    def __init__(self, mode: str):
        if mode not in GC_MODES:
            raise ValueError(f'realtime.gc: {mode!r} is not one of {", ".join(GC_MODES)}')
        self.mode = mode
        self.collections = 0
        self._young = 0
        self._applied = False
        self._threshold = gc.get_threshold()[0] or 700

    def apply(self) -> None:
        if self.mode == 'auto' or self._applied:
            return
        self._applied = True
        gc.freeze()
        if self.mode == 'frame':
            gc.disable()

    def release(self) -> None:
        """Undo :meth:`apply` (node destroyed): the frozen objects back into the oldest
        generation, where garbage among them can be collected; automatic collection on."""
        if not self._applied:
            return
        self._applied = False
        gc.unfreeze()
        if self.mode == 'frame':
            gc.enable()

    def after_frame(self) -> None:
        if self.mode == 'frame' and gc.get_count()[0] > self._threshold:
            self._young += 1
            gen = 2 if self._young % 100 == 0 else (1 if self._young % 10 == 0 else 0)
            gc.collect(gen)
            self.collections += 1

    idle = after_frame      # the periodic check while no frame comes: the same test

"""Counting rejected input messages, one mechanism for every node.

A node's input callbacks decode and validate each message (``nodes.msgs`` codecs); a
message that fails is rejected: counted in ``rejected`` and by reason in ``rejected_by``
(``msgs.limits.REJECT_REASONS``; an exception without a ``reason`` counts as ``malformed``),
logged (throttled to 1/s) and it changes nothing. Nodes with a status of their own on
``formation/diagnostics`` (simulator, drivers) report the counters there at most once a
second after a rejection (:meth:`InputRejections._report_rejections`, also called once per
frame or period to flush a pending report); the controller reports them in its own periodic
diagnostics and so does not report here.
"""

from __future__ import annotations

import time

from pbc_formation.nodes.msgs.display import diagnostics_cdr
from pbc_formation.nodes.msgs.limits import REJECT_REASONS

__all__ = ['InputRejections']


class InputRejections:
    """Mixin for :class:`rclpy.node.Node` subclasses. A node that reports sets
    ``rejection_status`` (the status name) and has ``pub_diag``, ``diagnostics()`` and
    ``_rejection_stamp()``."""

    rejection_status: str | None = None   # None: counted only (the controller)
    REPORT_PERIOD_S = 1.0

    def _init_rejections(self, extra_reasons=()) -> None:
        self.rejected = 0
        self.rejected_by = dict.fromkeys(REJECT_REASONS + tuple(extra_reasons), 0)
        self._diag_wall = None        # time.monotonic() of the last rejection report
        self._diag_pending = False

    def _reject(self, what: str, exc: Exception) -> None:
        """Count, log and (reporting nodes) report the rejection of a ``what`` message."""
        reason = getattr(exc, 'reason', 'malformed')
        self.rejected += 1
        self.rejected_by[reason] = self.rejected_by.get(reason, 0) + 1
        self.get_logger().warning(f'{what} rejected ({reason}): {exc}',
                                  throttle_duration_sec=1.0)
        if self.rejection_status is not None:
            self._diag_pending = True
            self._report_rejections()

    def _report_rejections(self) -> None:
        """Publish the counters (status ``rejection_status``), at most once per
        ``REPORT_PERIOD_S``, while a rejection is pending."""
        now = time.monotonic()
        if not self._diag_pending or (self._diag_wall is not None and
                                      now - self._diag_wall < self.REPORT_PERIOD_S):
            return
        self._diag_wall = now
        self._diag_pending = False
        self.pub_diag.publish(diagnostics_cdr(
            self.rejection_status, self.diagnostics(), self._rejection_stamp(), 1,
            f'{self.rejected} input messages rejected'))

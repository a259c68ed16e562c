"""Numbers for people: the text summaries of ``simulate``, ``run``, ``analyze`` and the
simulator's log line format their values here, so that a missing value reads as a word
(``unknown``, ``not reached``) instead of ``None`` and a float has the digits it needs.

:class:`Progress` is the one progress line of the long commands (``sweep``, ``run``,
``analyze``, ``replay``): on stderr only when it is a terminal, rewritten in place.
"""

from __future__ import annotations

import contextlib
import math
import sys
import threading
import time

__all__ = ['number', 'seconds', 'signed', 'Progress']


def number(value, spec: str = '.4g', unit: str = '', missing: str = 'unknown',
           scale: float = 1.0) -> str:
    """``value * scale`` formatted with ``spec`` and followed by `` unit``; ``missing`` for
    None and NaN; a bool prints as yes / no, text that is not a number as it is."""
    if value is None:
        return missing
    if isinstance(value, bool):
        return 'yes' if value else 'no'
    if not isinstance(value, (int, float)):
        try:
            value = float(value)      # e.g. a number kept as text in a bag's run info
        except (TypeError, ValueError):
            return str(value)
    if math.isnan(value):
        return missing
    if scale != 1.0:
        value = value * scale
    if spec.endswith('d') and float(value).is_integer():
        value = int(value)
    text = f'{value:{spec}}'
    return f'{text} {unit}' if unit else text


def seconds(value, missing: str = 'not reached') -> str:
    """A time in seconds with millisecond resolution (``12.413 s``), or ``missing``."""
    return number(value, '.3f', 's', missing)


def signed(value, spec: str = '+.2f', missing: str = 'unknown') -> str:
    """A signed number such as an uncertainty U (``+0.80``), or ``missing``."""
    return number(value, spec, missing=missing)


class Progress:
    """One status line on ``stream`` (stderr), rewritten with ``\\r`` at most every
    ``interval`` s of wall time and cleared by :meth:`close`; shown only when ``enabled``
    (default: the stream is a terminal). Cheap when off or not due: callers on a loop test
    :meth:`due` before they format a line. :meth:`warn` prints a line even when the progress
    line is off (a warning), clearing the progress line first."""

    def __init__(self, enabled: bool | None = None, stream=None, interval: float = 0.25):
        self.stream = sys.stderr if stream is None else stream
        if enabled is None:
            try:
                enabled = self.stream.isatty()
            except (AttributeError, ValueError):
                enabled = False
        self.enabled = bool(enabled)
        self.interval = float(interval)
        self._next = 0.0
        self._width = 0
        self._lock = threading.Lock()

    def due(self) -> bool:
        """Whether a line given now would be shown."""
        return self.enabled and time.monotonic() >= self._next

    def show(self, text: str, force: bool = False) -> None:
        """Rewrite the line with ``text`` (unless not due and not ``force``)."""
        if not self.enabled:
            return
        with self._lock:
            now = time.monotonic()
            if not force and now < self._next:
                return
            self._next = now + self.interval
            pad = ' ' * max(self._width - len(text), 0)
            self._write(f'\r{text}{pad}')
            self._width = len(text)

    def _clear(self) -> None:
        if self._width:
            self._write('\r' + ' ' * self._width + '\r')
            self._width = 0

    def _write(self, text: str) -> None:
        try:
            self.stream.write(text)
            self.stream.flush()
        except (OSError, ValueError):
            self.enabled = False      # the terminal went away: no more progress

    def warn(self, text: str) -> None:
        """Print ``text`` as a line of its own (progress line or not)."""
        with self._lock:
            self._clear()
            self._next = 0.0
            self._write(text + '\n')

    def close(self) -> None:
        """Clear the line."""
        with self._lock:
            self._clear()

    @contextlib.contextmanager
    def ticking(self, text):
        """A context manager that shows ``text()`` every ``interval`` s from a daemon
        thread (for work that cannot call :meth:`show` itself) and clears the line at the
        end; ``text`` runs in that thread: it only reads the worker's state."""
        stop = threading.Event()

        def tick() -> None:
            while True:
                try:
                    line = text()
                except Exception:  # noqa: BLE001  (a state read mid-update: skip this tick)
                    line = None
                if line is not None:
                    self.show(line, force=True)
                if stop.wait(self.interval):
                    return
        thread = threading.Thread(target=tick, daemon=True, name='progress')
        if self.enabled:
            thread.start()
        try:
            yield self
        finally:
            stop.set()
            if thread.is_alive():
                thread.join()
            self.close()

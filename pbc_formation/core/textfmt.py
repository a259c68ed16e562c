"""Numbers for people: the text summaries of ``simulate``, ``run``, ``analyze`` and the
simulator's log line format their values here, so that a missing value reads as a word
(``unknown``, ``not reached``) instead of ``None`` and a float has the digits it needs.
"""

from __future__ import annotations

import math

__all__ = ['number', 'seconds', 'signed']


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

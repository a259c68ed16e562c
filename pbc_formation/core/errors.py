"""Error hierarchy of the numerical core."""

import reprlib

from pbc_formation import PbcError

__all__ = ['ConfigError', 'PbcError', 'bounded_repr']

MESSAGE_VALUE_CHARS = 240
"""The longest value text a message holds (the value's repr, shortened beyond this)."""
MESSAGE_NAME_CHARS = 120
"""The longest parameter name a message holds (an unknown key from a file can be long)."""


class _BoundedRepr(reprlib.Repr):
    """``repr`` for short values; for long or deep ones a shortened text built without ever
    walking more than a few dozen items (``...`` marks what was left out)."""

    def __init__(self):
        super().__init__()
        self.maxlevel = 4
        self.maxlist = self.maxtuple = self.maxset = self.maxfrozenset = self.maxdeque = 16
        self.maxdict = 16
        self.maxarray = 16
        self.maxstring = MESSAGE_VALUE_CHARS
        self.maxother = MESSAGE_VALUE_CHARS
        self.maxlong = 60

    def repr_dict(self, x, level):
        # insertion order, as repr (reprlib sorts the keys)
        if not x:
            return '{}'
        if level <= 0:
            return '{...}'
        items = []
        for i, (key, val) in enumerate(x.items()):
            if i == self.maxdict:
                items.append('...')
                break
            items.append(f'{self.repr1(key, level - 1)}: {self.repr1(val, level - 1)}')
        return '{' + ', '.join(items) + '}'

    def repr_int(self, x, level):
        if x.bit_length() > 4 * self.maxlong:      # no decimal conversion of a huge integer
            return f'<an integer of {x.bit_length()} bits>'
        return super().repr_int(x, level)


_REPR = _BoundedRepr()


def bounded_repr(value) -> str:
    """``repr(value)`` when it is short; else a shortened text of at most about
    :data:`MESSAGE_VALUE_CHARS` characters, built in bounded time (deep, long, huge or
    self-referencing values included)."""
    text = _REPR.repr(value)
    if len(text) > MESSAGE_VALUE_CHARS:
        text = text[:MESSAGE_VALUE_CHARS - 3] + '...'
    return text


class ConfigError(PbcError, ValueError):
    """A parameter is missing, malformed or out of its allowed range.

    The message always names the parameter, the offending value (:func:`bounded_repr`) and
    what is allowed.
    """

    def __init__(self, name: str, value, allowed: str):
        self.name = name
        self.value = value
        self.allowed = allowed
        shown = str(name)
        if len(shown) > MESSAGE_NAME_CHARS:
            shown = shown[:MESSAGE_NAME_CHARS - 3] + '...'
        super().__init__(f'{shown}: invalid value {bounded_repr(value)}; allowed: {allowed}')

"""Error hierarchy of the numerical core."""

from pbc_formation import PbcError

__all__ = ['ConfigError', 'PbcError']


class ConfigError(PbcError, ValueError):
    """A parameter is missing, malformed or out of its allowed range.

    The message always names the parameter, the offending value and what is allowed.
    """

    def __init__(self, name: str, value, allowed: str):
        self.name = name
        self.value = value
        self.allowed = allowed
        super().__init__(f'{name}: invalid value {value!r}; allowed: {allowed}')

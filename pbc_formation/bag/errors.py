"""The error hierarchy of :mod:`pbc_formation.bag`."""

from pbc_formation import PbcError

__all__ = ['BagError']


class BagError(PbcError):
    """A bag cannot be written, read, recovered or analysed; the message is one line."""

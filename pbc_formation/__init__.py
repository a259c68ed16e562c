"""pbc_formation: passivity-based formation control of differential-drive robots.

The numerical core lives in :mod:`pbc_formation.core` (pure numpy); ROS 2 nodes in
:mod:`pbc_formation.nodes`.
"""

__version__ = '0.1.0'


class PbcError(Exception):
    """Base class of every error raised by pbc_formation."""


__all__ = ['PbcError', '__version__']

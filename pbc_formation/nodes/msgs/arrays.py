"""Labelled vectors: ``std_msgs/Float64MultiArray`` with one layout dimension labelled with
the comma-joined field names (``sim/energy``, ``formation/energy``,
``formation/theta_hat``); builder and codec."""

from __future__ import annotations

import array
from collections.abc import Sequence

import numpy as np
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from pbc_formation.nodes.msgs.cdr import CdrLayout
from pbc_formation.nodes.msgs.limits import MessageError

__all__ = ['SIM_ENERGY_FIELDS', 'CTRL_ENERGY_FIELDS', 'labelled_array_msg', 'ArrayCodec']

SIM_ENERGY_FIELDS = ('V', 'kappa_s', 'phi', 'dissipated', 'residual')
CTRL_ENERGY_FIELDS = ('V', 'kappa_s', 'phi', 'dissipated')


def labelled_array_msg(values, labels: Sequence[str] | str) -> Float64MultiArray:
    """``std_msgs/Float64MultiArray`` with one dimension labelled ``','.join(labels)``
    (a string label is used as it is)."""
    data = array.array('d', np.ravel(np.asarray(values, dtype=float)).tolist())
    label = labels if isinstance(labels, str) else ','.join(labels)
    msg = Float64MultiArray(data=data)
    msg.layout.dim = [MultiArrayDimension(label=label, size=len(data), stride=len(data))]
    return msg


class ArrayCodec:
    """A labelled Float64MultiArray of ``n`` values (:func:`labelled_array_msg`) as CDR
    bytes."""

    def __init__(self, labels, n: int):
        self.n = n
        self.layout = CdrLayout(labelled_array_msg(np.zeros(n), labels),
                                [('d', ('data', i)) for i in range(n)])

    def encode(self, values) -> bytes:
        """The message of ``values`` (a tuple of numbers as it is, else an array-like)."""
        if values.__class__ is not tuple:
            values = np.asarray(values, float).tolist()
        return self.layout.encode(*values)

    def decode(self, raw: bytes) -> np.ndarray:
        """The values (n,); MessageError for another length or non-finite values."""
        vals = self.layout.decode(raw)
        if vals is None:
            vals = list(self.layout.deserialize(raw).data)
        arr = np.asarray(vals, float)
        if arr.shape != (self.n,) or not np.all(np.isfinite(arr)):
            raise MessageError(f'array: expected {self.n} finite values, got {arr.tolist()}')
        return arr

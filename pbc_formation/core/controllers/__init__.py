"""The four schemes behind one interface; :func:`make_controller` builds one by name."""

import math

from pbc_formation.core.controllers.base import ControllerState, ControlOutput, Controller, Gains
from pbc_formation.core.controllers.switching import PBSC, RPBSC
from pbc_formation.core.controllers.time_varying import APBVC, PBVC
from pbc_formation.core.errors import ConfigError

__all__ = ['SCHEMES', 'Controller', 'ControllerState', 'ControlOutput', 'Gains', 'PBVC',
           'APBVC', 'PBSC', 'RPBSC', 'make_controller']

SCHEMES = {'pbvc': PBVC, 'apbvc': APBVC, 'pbsc': PBSC, 'rpbsc': RPBSC}
IMPLS = ('auto', 'vector', 'scalar')


def make_controller(scheme: str, gains: Gains, formation, theta_hat0, batch_shape=(),
                    mass_hat=None, impl: str = 'auto', inertia_hat=None):
    """Controller for ``scheme`` (pbvc, apbvc, pbsc, rpbsc); ``mass_hat`` [kg] (..., N)
    sets RPBSC's implicit signum boundary and equivalent control; ``inertia_hat``
    [kg m^2] (..., N) the feedforward I_hat r_o'' of shaped set-points (``turn_time``).


    ``impl``: ``'vector'`` (numpy over the batch and robots), ``'scalar'`` (Python floats,
    one scenario: batch shape () or (1,); see :mod:`~pbc_formation.core.controllers.scalar`)
    or ``'auto'``: scalar for one scenario of at most ``SCALAR_MAX_ROBOTS`` robots, else
    vector. Both give the same results to rounding and the same interface.
    """
    from pbc_formation.core.controllers.scalar import SCALAR_MAX_ROBOTS, SCALAR_SCHEMES
    try:
        cls = SCHEMES[scheme]
    except KeyError:
        raise ConfigError('scheme', scheme, ', '.join(SCHEMES)) from None
    if impl not in IMPLS:
        raise ConfigError('impl', impl, ', '.join(IMPLS))
    single = math.prod(tuple(batch_shape)) == 1 and len(tuple(batch_shape)) <= 1
    if impl == 'scalar' and not single:
        raise ConfigError('impl', impl, "'scalar' only for batch shape () or (1,)")
    if impl == 'scalar' or (impl == 'auto' and single and formation.n <= SCALAR_MAX_ROBOTS):
        cls = SCALAR_SCHEMES[scheme]
    return cls(gains, formation, theta_hat0, batch_shape, mass_hat, inertia_hat)

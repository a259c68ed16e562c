"""The four schemes behind one interface; :func:`make_controller` builds one by name."""

from pbc_formation.core.controllers.base import ControllerState, ControlOutput, Controller, Gains
from pbc_formation.core.controllers.switching import PBSC, RPBSC
from pbc_formation.core.controllers.time_varying import APBVC, PBVC
from pbc_formation.core.errors import ConfigError

__all__ = ['SCHEMES', 'Controller', 'ControllerState', 'ControlOutput', 'Gains', 'PBVC',
           'APBVC', 'PBSC', 'RPBSC', 'make_controller']

SCHEMES = {'pbvc': PBVC, 'apbvc': APBVC, 'pbsc': PBSC, 'rpbsc': RPBSC}


def make_controller(scheme: str, gains: Gains, formation, theta_hat0, batch_shape=(),
                    mass_hat=None):
    """Controller for ``scheme`` (pbvc, apbvc, pbsc, rpbsc); ``mass_hat`` [kg] (..., N)
    sets RPBSC's implicit signum boundary."""
    try:
        cls = SCHEMES[scheme]
    except KeyError:
        raise ConfigError('scheme', scheme, ', '.join(SCHEMES)) from None
    return cls(gains, formation, theta_hat0, batch_shape, mass_hat)

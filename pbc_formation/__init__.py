"""pbc_formation: passivity-based formation control of differential-drive robots.

The numerical core lives in :mod:`pbc_formation.core` (pure numpy); ROS 2 nodes in
:mod:`pbc_formation.nodes`.
"""

import argparse
import ipaddress
import math
import sys

__version__ = '0.1.0'

LOCALHOST = '127.0.0.1'
"""Where every server binds unless the user gives another address."""
FOXGLOVE_PORT = 8765
"""The Foxglove WebSocket port (the app's default)."""


class PbcError(Exception):
    """Base class of every error raised by pbc_formation."""


def report_errors(name: str, main) -> int:
    """``main()``'s exit status; a :class:`PbcError` (bad input) is one line
    ``NAME: error: ...`` on stderr and status 2."""
    try:
        return main()
    except PbcError as exc:
        print(f'{name}: error: {exc}', file=sys.stderr)
        return 2


class OneLineParser(argparse.ArgumentParser):
    """An argument parser whose errors are one line on stderr and exit status 2."""

    def error(self, message):
        self.exit(2, f'{self.prog}: error: {message}\n')


def checked_argument(name: str, convert, ok, allowed: str, unparsable: str | None = None):
    """An argparse ``type``: ``convert(text)`` if ``ok`` of it, else the line ``NAME: invalid
    value 'TEXT'; allowed: ALLOWED`` (``unparsable``, if given, when it does not convert)."""
    def conv(text):
        try:
            value = convert(text)
        except ValueError:
            value = None
        if value is None or not ok(value):
            told = unparsable if value is None and unparsable else allowed
            raise argparse.ArgumentTypeError(f'{name}: invalid value {text!r}; allowed: {told}')
        return value
    return conv


def finite_argument(name, lo=-math.inf, hi=math.inf, lo_open=False, hi_open=False):
    """An argparse ``type``: a finite number in the interval (NaN and inf refused)."""
    def ok(v):
        return math.isfinite(v) and (v > lo if lo_open else v >= lo) and \
            (v < hi if hi_open else v <= hi)
    lb, rb = '(' if lo_open else '[', ')' if hi_open else ']'
    return checked_argument(name, float, ok, f'a number in {lb}{lo:g}, {hi:g}{rb}', 'a number')


def parameter_argument(name):
    """The argparse ``type`` of ``--NAME``: a finite number in the range of the core's
    parameter ``name`` (:data:`pbc_formation.core.config.PARAMETERS`)."""
    from pbc_formation.core.config import PARAMETERS
    p = PARAMETERS[name]
    return finite_argument(f'--{name}', p.lo, p.hi, p.lo_open, p.hi_open)


seed_argument = checked_argument('--seed', int, lambda v: 0 <= v <= 2**31 - 1,
                                 'an integer in [0, 2147483647]')
"""argparse type of ``--seed``: an integer in [0, 2**31 - 1]."""


def seconds_argument(name: str):
    """An argparse ``type`` of a wall-time limit ``name``: seconds in (0, 1 year]."""
    return checked_argument(name, float, lambda v: math.isfinite(v) and 0 < v <= 86400 * 365,
                            'a number of seconds in (0, 31536000]')


positive_seconds = seconds_argument('--duration')
"""argparse type of ``bridge --duration`` (and, with that name in its message,
``status --timeout`` and ``--period``)."""


def parse_address(text: str) -> tuple[str, int]:
    """``[HOST:]PORT`` -> (host, port); argparse type of ``--foxglove``.

    HOST: an IPv4 or IPv6 address (``[::1]:8765``) or ``localhost``; default
    :data:`LOCALHOST`. PORT: 0..65535 (0: any free port, the one chosen is printed).
    """
    host, sep, port = text.rpartition(':')
    bracketed = host.startswith('[') and host.endswith(']')
    if not sep:
        host = LOCALHOST
    elif bracketed:
        host = host[1:-1]
    if host == 'localhost':
        host = LOCALHOST
    try:
        if ':' in host and not bracketed:
            raise ValueError('an IPv6 address needs brackets')
        ipaddress.ip_address(host)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f'--foxglove: invalid host {host!r} in {text!r}; allowed: an IP address '
            '(IPv6 in brackets) or localhost ([HOST:]PORT)') from None
    try:
        number = int(port)
    except ValueError:
        number = -1
    if not 0 <= number <= 65535:
        raise argparse.ArgumentTypeError(
            f'--foxglove: invalid port {port!r} in {text!r}; allowed: an integer in '
            '[0, 65535] ([HOST:]PORT)')
    return host, number


def add_scenario_arguments(parser) -> None:
    """--config, --scheme, --uncertainty, --seed, --duration (simulate, run)."""
    from pbc_formation.core.controllers import SCHEMES
    parser.add_argument('--config', required=True, metavar='FILE',
                        help='ROS 2 parameter YAML file (e.g. config/thesis_sim.yaml)')
    parser.add_argument('--scheme', choices=list(SCHEMES), help='override the scheme')
    parser.add_argument('--uncertainty', type=parameter_argument('uncertainty'), metavar='U',
                        help='estimates = true * (1 - U), U < 1')
    parser.add_argument('--seed', type=seed_argument, metavar='K',
                        help='seed of the initial poses (3 m x 3 m box) and noise')
    parser.add_argument('--duration', type=parameter_argument('duration'), metavar='S',
                        help='simulated time [s]')


__all__ = ['PbcError', 'OneLineParser', 'checked_argument', 'finite_argument',
           'parameter_argument', 'seed_argument', 'positive_seconds', 'seconds_argument',
           'parse_address', 'add_scenario_arguments', 'report_errors', 'LOCALHOST',
           'FOXGLOVE_PORT', '__version__']

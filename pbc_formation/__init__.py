"""pbc_formation: passivity-based formation control of differential-drive robots.

The numerical core lives in :mod:`pbc_formation.core` (pure numpy); ROS 2 nodes in
:mod:`pbc_formation.nodes`.
"""

import argparse
import math

__version__ = '0.1.0'


class PbcError(Exception):
    """Base class of every error raised by pbc_formation."""


class OneLineParser(argparse.ArgumentParser):
    """An argument parser whose errors are one line on stderr and exit status 2."""

    def error(self, message):
        self.exit(2, f'{self.prog}: error: {message}\n')


def finite_argument(name, lo=-math.inf, hi=math.inf, lo_open=False, hi_open=False):
    """An argparse ``type``: a finite number in the interval (NaN and inf refused)."""
    def conv(text):
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f'{name}: invalid value {text!r}; allowed: a '
                                             'number') from None
        ok = math.isfinite(value) and (value > lo if lo_open else value >= lo) and \
            (value < hi if hi_open else value <= hi)
        if not ok:
            lb = '(' if lo_open else '['
            rb = ')' if hi_open else ']'
            raise argparse.ArgumentTypeError(
                f'{name}: invalid value {text!r}; allowed: a number in {lb}{lo:g}, {hi:g}{rb}')
        return value
    return conv


def seed_argument(text):
    """argparse type of ``--seed``: an integer in [0, 2**31 - 1]."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'--seed: invalid value {text!r}; allowed: an '
                                         'integer in [0, 2147483647]') from None
    if not 0 <= value <= 2**31 - 1:
        raise argparse.ArgumentTypeError(f'--seed: invalid value {text!r}; allowed: an '
                                         'integer in [0, 2147483647]')
    return value


def add_scenario_arguments(parser) -> None:
    """--config, --scheme, --uncertainty, --seed, --duration (simulate, run)."""
    from pbc_formation.core.controllers import SCHEMES
    parser.add_argument('--config', required=True, metavar='FILE',
                        help='ROS 2 parameter YAML file (e.g. config/thesis_sim.yaml)')
    parser.add_argument('--scheme', choices=list(SCHEMES), help='override the scheme')
    parser.add_argument('--uncertainty',
                        type=finite_argument('--uncertainty', -9.0, 1.0, hi_open=True),
                        metavar='U',
                        help='estimates = true * (1 - U), U < 1')
    parser.add_argument('--seed', type=seed_argument, metavar='K',
                        help='seed of the initial poses (3 m x 3 m box) and noise')
    parser.add_argument('--duration',
                        type=finite_argument('--duration', 0.0, 86400.0, lo_open=True),
                        metavar='S', help='simulated time [s]')


__all__ = ['PbcError', 'OneLineParser', 'finite_argument', 'seed_argument',
           'add_scenario_arguments', '__version__']

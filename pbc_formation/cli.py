"""The ``pbc-formation`` command.

``pbc-formation simulate --config FILE [--scheme S] [--uncertainty U] [--seed K]
[--duration S] [--json] [--plot FILE.png]`` runs the headless closed loop of the core.
A bad file or flag exits with status 2 and one line naming the parameter, the value and
what is allowed; never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import select
import sys

from pbc_formation import OneLineParser, add_scenario_arguments, finite_argument, seed_argument
from pbc_formation.core.textfmt import run_summary_text

__all__ = ['main', 'build_parser']

# Modules that add sub-commands: each defines ``register(subparsers)``, which adds its
# parsers with ``set_defaults(func=callable(args) -> exit status)``.
_COMMAND_MODULES = ('pbc_formation.nodes.bringup', 'pbc_formation.bag.commands',
                    'pbc_formation.sweep', 'pbc_formation.tune', 'pbc_formation.nodes.foxglove',
                    'pbc_formation.nodes.status')
# Sub-commands that start DDS participants: the host-only policy of
# :mod:`pbc_formation.nodes.dds` applies before they run.
DDS_COMMANDS = ('run', 'record', 'replay', 'bridge', 'status')


_Parser = OneLineParser
_finite = finite_argument
_seed = seed_argument
_summary_text = run_summary_text


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``pbc-formation``."""
    parser = _Parser(prog='pbc-formation',
                     description='Passivity-based formation control of differential-drive '
                                 'robots (PBVC, APBVC, PBSC, RPBSC).')
    sub = parser.add_subparsers(dest='command', metavar='COMMAND', parser_class=_Parser)
    sub.required = True
    sim = sub.add_parser('simulate', help='headless closed-loop simulation of the core')
    add_scenario_arguments(sim)
    sim.add_argument('--json', action='store_true', help='print one JSON object')
    sim.add_argument('--plot', metavar='FILE.png', help='write thesis-style plots')
    sim.set_defaults(func=_cmd_simulate)
    for modname in _COMMAND_MODULES:
        try:
            module = importlib.import_module(modname)
        except ModuleNotFoundError as exc:   # that part of the suite is not installed
            if exc.name != modname:
                raise
            continue
        module.register(sub)
    return parser


def _trace_from_result(result, cfg, index=0) -> dict:
    ser = result.series
    return {'t': result.t, 'x': ser['x'][:, index], 'y': ser['y'][:, index],
            'th': ser['th'][:, index], 'theta_hat': ser['theta_hat'][:, index],
            'phi': ser['phi'][:, index], 'V': ser['V'][:, index], 'D': ser['D'][:, index],
            'theta_true': cfg.fleet.theta, 'edges': list(cfg.formation.edges),
            'phi_stop': result.summaries[index]['phi_stop'], 'robots': list(cfg.fleet.names),
            'title': f"{result.scheme.upper()}, U = {result.summaries[index]['uncertainty']:g}"
                     f", seed {result.summaries[index]['seed']}"}


def _cmd_simulate(args) -> int:
    from pbc_formation.core.config import load_config
    from pbc_formation.core.scenario import simulate
    cfg = load_config(args.config, scheme=args.scheme, uncertainty=args.uncertainty,
                      seed=args.seed, duration=args.duration)
    if cfg.values['driver.output'] == 'velocity':   # velocity-controlled bases (issue 7)
        from pbc_formation.core.scenario import simulate_velocity_batch
        result = simulate_velocity_batch(cfg)
    else:
        result = simulate(cfg)
    summary = result.summaries[0]
    if args.plot:
        from pbc_formation.bag.plots import plot_run
        plot_run(_trace_from_result(result, cfg), args.plot)
        summary['plot'] = args.plot
    if args.json:
        print(json.dumps(summary))
    else:
        print(_summary_text(summary))
        if args.plot:
            print(f'plots written to {args.plot}')
    return 0


SIGPIPE_STATUS = 141
"""Exit status when the reader of stdout went away (``| head``): 128 + SIGPIPE, what a
process that the shell's pipeline closed on reports."""


def _stdout_closed() -> bool:
    """Whether stdout is a pipe or socket whose reader has gone (poll: error or hang-up)."""
    try:
        poller = select.poll()
        poller.register(sys.stdout.fileno(), select.POLLOUT)
        return any(ev & (select.POLLERR | select.POLLHUP) for _, ev in poller.poll(0))
    except (OSError, ValueError, AttributeError):
        return False


def _quiet_stdout() -> None:
    """Point stdout at /dev/null, so that the interpreter's final flush of what could not be
    written raises nothing more."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError, AttributeError):
        pass


def main(argv=None) -> int:
    """Entry point; returns the exit status.

    Any verb: a ``PbcError`` is one line on stderr and status 2; the reader of stdout going
    away (``pbc-formation analyze BAG | head -3``) ends the command quietly with
    :data:`SIGPIPE_STATUS`, as for other command-line tools in a pipeline.
    """
    from pbc_formation import PbcError
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        try:
            if args.command in DDS_COMMANDS:
                from pbc_formation.nodes.dds import apply_policy
                apply_policy()
            status = int(args.func(args))
        except PbcError as exc:
            print(f'pbc-formation: error: {exc}', file=sys.stderr)
            return 2
        sys.stdout.flush()
        return status
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        if not _stdout_closed():
            raise           # another pipe (not the user's stdout): a real error
        _quiet_stdout()
        return SIGPIPE_STATUS


if __name__ == '__main__':
    sys.exit(main())

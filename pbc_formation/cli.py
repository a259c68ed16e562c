"""The ``pbc-formation`` command: the face of the suite.

Every argparse parser of the suite is here (the sub-commands and the stand-alone
``recorder`` and ``replay`` executables), with the text summary of a run. Each command calls
the layer that does the work: the core, the nodes (imported inside the command, so that
``simulate`` needs no rclpy), the bags, the sweep. A bad file or flag exits with status 2
and one line naming the parameter, the value and what is allowed; never a traceback.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import select
import sys

from pbc_formation import (FOXGLOVE_PORT, LOCALHOST, OneLineParser, PbcError,
                           add_scenario_arguments, checked_argument, finite_argument,
                           parameter_argument,
                           parse_address, positive_seconds, report_errors, seconds_argument,
                           seed_argument)
from pbc_formation import sweep, tune
from pbc_formation.bag import commands as bag_commands
from pbc_formation.bag.walker import DEFAULT_MAX_DECOMPRESSED
from pbc_formation.core.config import load_config
from pbc_formation.core.scenario import simulate, simulate_velocity_batch
from pbc_formation.core.textfmt import number, seconds, signed
from pbc_formation.nodes.dds import apply_policy
from pbc_formation.nodes.schema import FILE_PARAMETERS

__all__ = ['main', 'build_parser', 'recorder_main', 'replay_main', 'DDS_COMMANDS']

# Sub-commands that start DDS participants: the host-only policy of
# :mod:`pbc_formation.nodes.dds` applies before they run.
DDS_COMMANDS = ('run', 'record', 'replay', 'bridge', 'status', 'param')
EXECUTORS = ('events', 'single', 'multi')
TOPIC_LAYOUTS = ('auto', 'per_robot', 'fleet')


# -- argument types and shared flags ---------------------------------------------------------

_mib = checked_argument('--max-decompressed', lambda text: int(text) * 2**20, lambda v: v > 0,
                        'a whole number of MiB > 0')


def _add_max_decompressed(parser) -> None:
    """The ``--max-decompressed MIB`` flag (bytes in ``args.max_decompressed``)."""
    parser.add_argument('--max-decompressed', type=_mib, metavar='MIB',
                        default=DEFAULT_MAX_DECOMPRESSED,
                        help='refuse a chunk, message or file that decompresses to more than '
                             f'MIB MiB (default {DEFAULT_MAX_DECOMPRESSED >> 20})')


def _add_foxglove(parser, default=None) -> None:
    """``--foxglove [HOST:]PORT`` (run, bridge)."""
    parser.add_argument('--foxglove', type=parse_address, default=default,
                        metavar='[HOST:]PORT',
                        help='serve the topics and parameters to the Foxglove app over '
                             f'WebSocket (host default {LOCALHOST}; port 0: any free one)')


def _add_cluster(p) -> None:
    """--scheduler, --connect-timeout (sweep, tune)."""
    p.add_argument('--scheduler', metavar='tcp://HOST:PORT',
                   help='run the batches on this Dask distributed scheduler\'s workers '
                   '(default: local processes)')
    p.add_argument('--connect-timeout', type=finite_argument('--connect-timeout', 0.0, 600.0,
                                                             lo_open=True),
                   default=10.0, metavar='S', help='give up on --scheduler after S seconds')


# -- the parsers -----------------------------------------------------------------------------

def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``pbc-formation``."""
    parser = OneLineParser(prog='pbc-formation',
                           description='Passivity-based formation control of differential-'
                                       'drive robots (PBVC, APBVC, PBSC, RPBSC).')
    sub = parser.add_subparsers(dest='command', metavar='COMMAND', parser_class=OneLineParser)
    sub.required = True
    sim = sub.add_parser('simulate', help='headless closed-loop simulation of the core')
    add_scenario_arguments(sim)
    sim.add_argument('--json', action='store_true', help='print one JSON object')
    sim.add_argument('--plot', metavar='FILE.png', help='write thesis-style plots')
    sim.set_defaults(func=_cmd_simulate)
    _add_run(sub)
    _add_bag_commands(sub)
    _add_sweep(sub)
    _add_tune(sub)
    _add_bridge(sub)
    _add_status(sub)
    _add_param(sub)
    return parser


def _add_run(sub) -> None:
    run = sub.add_parser('run', help='run the ROS 2 node suite in one process')
    add_scenario_arguments(run)
    mode = run.add_mutually_exclusive_group()
    mode.add_argument('--lockstep', dest='lockstep', action='store_true', default=True,
                      help='sim time, advance on commands (default): deterministic')
    mode.add_argument('--realtime', dest='lockstep', action='store_false',
                      help='pace at wall-clock rate')
    run.add_argument('--record', metavar='DIR', help='record the topics to a bag in DIR')
    run.add_argument('--executor', choices=EXECUTORS, default=None,
                     help='rclpy executor (default: events when available, else single)')
    run.add_argument('--torques', choices=TOPIC_LAYOUTS, default=None,
                     help='wheel-torque topics from controller to drivers: per_robot '
                          '(<robot>/wheel_torques), fleet (formation/wheel_torques, one '
                          'message per frame), auto (per_robot up to 8 robots; default: the '
                          'config file\'s torque_output / torque_input)')
    run.add_argument('--velocities', choices=TOPIC_LAYOUTS, default=None,
                     help='odometry topics from simulator to controller: per_robot '
                          '(<robot>/odom), fleet (formation/wheel_states, the fleet\'s wheel '
                          'speeds in one message per frame), auto (per_robot up to 8 robots; '
                          'default: the config file\'s velocity.topic)')
    run.add_argument('--json', action='store_true', help='print one JSON object')
    run.add_argument('--driver-output', choices=('effort', 'velocity'), default=None,
                     help='drivers command torques (effort) or cmd_vel twists to a '
                          'velocity-controlled base (default: driver.output of the file)')
    _add_foxglove(run)
    run.set_defaults(func=_cmd_run)


def _record_arguments(parser):
    """Arguments of the stand-alone recorder (``ros2 run pbc_formation recorder``, also
    ``pbc-formation record``)."""
    parser.description = ('Record the pbc_formation topics to a rosbag2 MCAP bag (Ctrl-C or '
                          'SIGTERM to stop).')
    parser.add_argument('-o', '--output', metavar='DIR',
                        help='bag directory to create (default rosbag2_<date>-<time>)')
    parser.add_argument('--topics', nargs='+', metavar='TOPIC',
                        help='topics to record (default: every topic of the suite)')
    parser.add_argument('--run-info', nargs='+', metavar='KEY=VALUE', default=[],
                        help="run information stored in the bag's 'pbc_formation' metadata")
    parser.add_argument('--duration', type=float, metavar='S',
                        help='stop after S seconds of wall time')
    return parser


def _replay_arguments(parser):
    """Arguments of ``replay`` (also ``pbc-formation replay``)."""
    parser.description = ('Republish a bag with its recorded timing: observations only '
                          '(command topics need --include-commands).')
    parser.add_argument('bag', metavar='BAG', help='bag directory (or .mcap file)')
    parser.add_argument('--rate', type=finite_argument('--rate', lo=0.0, lo_open=True),
                        default=1.0, metavar='R',
                        help='speed factor (2 = twice as fast); default 1')
    parser.add_argument('--topics', nargs='+', metavar='TOPIC', help='replay only these')
    parser.add_argument('--start', type=finite_argument('--start', lo=0.0), default=0.0,
                        metavar='S', help='skip the first S seconds of the bag')
    parser.add_argument('--duration', type=finite_argument('--duration', lo=0.0,
                                                           lo_open=True),
                        metavar='S', help='replay S seconds of bag time')
    parser.add_argument('--loop', action='store_true', help='start over at the end')
    parser.add_argument('--clock', action='store_true',
                        help='publish /clock (bag time) for nodes with use_sim_time')
    parser.add_argument('--sim-time', action='store_true',
                        help='follow the recorded /clock (sim time) instead of the log time, '
                             'e.g. for a lock-step run recorded faster than real time')
    parser.add_argument('--wait-for-subscribers', type=finite_argument(
                        '--wait-for-subscribers', lo=0.0), default=0.0, metavar='S',
                        help='wait up to S seconds for a subscriber on every topic first')
    parser.add_argument('--include-commands', action='store_true',
                        help='also publish the command topics (torques, wheel commands and '
                             'states, e-stop, driver heartbeats): this can move robots')
    _add_max_decompressed(parser)
    return parser


def build_recorder_parser() -> argparse.ArgumentParser:
    """The parser of the ``recorder`` executable."""
    return _record_arguments(argparse.ArgumentParser(prog='recorder'))


def build_replay_parser() -> argparse.ArgumentParser:
    """The parser of the ``replay`` executable."""
    return _replay_arguments(OneLineParser(prog='replay'))


def _add_bag_commands(sub) -> None:
    rec = sub.add_parser('record', help='record the suite topics to a bag (stand-alone)')
    _record_arguments(rec)
    rec.set_defaults(func=_cmd_record)

    rep = sub.add_parser('replay', help='republish a bag with its timing')
    _replay_arguments(rep)
    rep.set_defaults(func=_cmd_replay)

    ana = sub.add_parser('analyze', help='summaries (and plots) of recorded runs')
    ana.add_argument('bags', nargs='+', metavar='BAG', help='bag directories')
    ana.add_argument('--json', action='store_true',
                     help='print JSON (an object, or a list for several bags)')
    ana.add_argument('--plots', metavar='DIR', help='write thesis-style PNG plots to DIR')
    _add_max_decompressed(ana)
    ana.set_defaults(func=bag_commands.analyze)

    bag = sub.add_parser('bag', help='bag maintenance')
    bag_sub = bag.add_subparsers(dest='bag_command', metavar='COMMAND',
                                 parser_class=OneLineParser)
    bag_sub.required = True
    recover = bag_sub.add_parser('recover', help='rebuild a readable bag from a truncated MCAP')
    recover.add_argument('bag', metavar='DIR', help='bag directory (or .mcap file)')
    recover.add_argument('-o', '--output', metavar='DIR',
                         help='write the recovered bag here (default: in place, the damaged '
                              'file kept as <file>.damaged)')
    recover.add_argument('--json', action='store_true', help='print one JSON object')
    _add_max_decompressed(recover)
    recover.set_defaults(func=bag_commands.recover)


def _add_sweep(sub) -> None:
    p = sub.add_parser('sweep', help='Monte-Carlo sweep over schemes, uncertainties, seeds')
    p.add_argument('--config', required=True, metavar='FILE',
                   help='ROS 2 parameter YAML file (e.g. config/thesis_sim.yaml)')
    p.add_argument('--schemes', default='apbvc,rpbsc', help='comma-separated schemes')
    p.add_argument('--uncertainties', metavar='U,U,...', help='default: the file\'s U')
    p.add_argument('--seeds', default='0-9', help="e.g. '0-99' or '1,5,7'")
    p.add_argument('--duration', type=parameter_argument('duration'), metavar='S',
                   help='simulated time of every run [s] (default: the file\'s duration)')
    p.add_argument('--jobs', type=int, default=os.cpu_count() or 1, metavar='J',
                   help='worker processes (default: CPU count)')
    p.add_argument('--batch', type=int, default=None, metavar='B',
                   help='scenarios advanced together per core call (default: as many as '
                   'give every worker one task, at most %d)' % sweep.MAX_AUTO_BATCH)
    p.add_argument('--out', metavar='results.csv', help='write one CSV row per run')
    p.add_argument('--plots', metavar='DIR',
                   help='write t_conv distributions and convergence rates (sweep.png) to DIR')
    p.add_argument('--json', action='store_true',
                   help='print one JSON object (summary, runs, wall time)')
    _add_cluster(p)
    p.add_argument('--resume', action='store_true',
                   help='continue the sweep whose rows are in --out (same arguments)')
    p.set_defaults(func=sweep.command)


def _add_tune(sub) -> None:
    p = sub.add_parser('tune', help='robust gain tuning over an uncertainty range (Optuna)')
    # '--uncertainties -0.8:0.8': argparse takes only plain negative numbers for values
    # (its matcher is an instance attribute; without it, write --uncertainties=-0.8:0.8)
    if hasattr(p, '_negative_number_matcher'):
        p._negative_number_matcher = re.compile(r'^-\d+$|^-\d*\.\d+$|^-[0-9.]+:-?[0-9.]+$')
    p.add_argument('--config', required=True, metavar='FILE',
                   help='ROS 2 parameter YAML file whose gains are the starting point')
    p.add_argument('--scheme', required=True, choices=sorted(tune.SEARCH_SPACE),
                   help='the scheme whose gains are searched')
    p.add_argument('--uncertainties', default='-0.8:0.8', metavar='LO:HI',
                   help='range of U searched over (a grid of --u-points, ends included)')
    p.add_argument('--u-points', type=int, default=tune.HOLDOUT_U, metavar='N',
                   help='points of the U grid, both ends included (default: %(default)s)')
    p.add_argument('--seeds', default='0-49', help="search seeds, e.g. '0-49'")
    p.add_argument('--holdout-seeds', metavar='SEEDS',
                   help='seeds of the report (default: as many seeds above --seeds)')
    p.add_argument('--trials', type=int, metavar='N',
                   help='complete trials of the study (a rerun continues up to N; '
                   'default: as many as --budget allows)')
    p.add_argument('--budget', type=finite_argument('--budget', 0.0, 86400.0),
                   default=tune.DEFAULT_BUDGET, metavar='S',
                   help='wall-clock seconds for the whole command, search and held-out '
                   'runs (default: %(default)g, within 10 minutes; 0: none, needs --trials)')
    p.add_argument('--duration', type=parameter_argument('duration'), metavar='S',
                   help='simulated time of each run [s] (default: the file\'s)')
    p.add_argument('--storage', metavar='URL',
                   help='Optuna RDB storage (default: sqlite:///<out>.optuna.db)')
    p.add_argument('--study', metavar='NAME', help='study name (default: <config>-<scheme>)')
    p.add_argument('--seed', type=seed_argument, metavar='K',
                   help='sampler seed (reproducible)')
    p.add_argument('--jobs', type=int, default=os.cpu_count() or 1, metavar='J',
                   help='local worker processes (default: the number of cores)')
    p.add_argument('--out', required=True, metavar='tuned.yaml',
                   help='the tuned parameter file (the report is written beside it)')
    p.add_argument('--allow-saturation', action='store_true',
                   help='a run that asks for more than wheel_torque_limit is not a failure '
                   '(the drivers clip it, as the simulation does)')
    p.add_argument('--json', action='store_true',
                   help='print one JSON object (best gains, objective, output paths, study)')
    _add_cluster(p)
    p.set_defaults(func=tune.command)


def _add_bridge(sub) -> None:
    bridge = sub.add_parser(
        'bridge', help='serve a suite running in other processes to the Foxglove app')
    _add_foxglove(bridge, default=(LOCALHOST, FOXGLOVE_PORT))
    bridge.add_argument('--topics', nargs='+', metavar='TOPIC',
                        help='topics to serve (default: every topic of the suite)')
    bridge.add_argument('--duration', type=positive_seconds, metavar='S',
                        help='stop after S seconds of wall time (default: Ctrl-C / SIGTERM)')
    bridge.set_defaults(func=_cmd_bridge)


def _add_status(sub) -> None:
    status = sub.add_parser('status', help='live table of a running suite')
    status.add_argument('--once', action='store_true', help='print one snapshot and exit')
    status.add_argument('--json', action='store_true', help='with --once: one JSON object')
    status.add_argument('--timeout', type=positive_seconds, default=15.0, metavar='S',
                        help='with --once: wait at most S seconds for the suite (default 15)')
    status.add_argument('--period', type=positive_seconds, default=0.5, metavar='S',
                        help='refresh period of the live table (default 0.5 s)')
    status.set_defaults(func=_cmd_status)


def _add_param(sub) -> None:
    param = sub.add_parser('param', help='list, read and set the parameters of a running node')
    verbs = param.add_subparsers(dest='param_command', metavar='COMMAND',
                                 parser_class=OneLineParser)
    verbs.required = True
    helps = {'list': 'the names of the node\'s parameters',
             'get': 'the value of one parameter',
             'set': 'set one parameter (the node validates it)',
             'dump': 'every parameter as YAML (for load and --ros-args --params-file)',
             'load': 'apply a parameter YAML file, all or nothing'}
    for verb, text in helps.items():
        p = verbs.add_parser(verb, help=text)
        p.add_argument('node', metavar='NODE',
                       help='the node\'s name, e.g. /controller or /robot1/driver')
        if verb in ('get', 'set'):
            p.add_argument('name', metavar='NAME', help='parameter name, e.g. '
                           'time_varying.gamma')
        if verb == 'set':
            p.add_argument('value', metavar='VALUE',
                           help='a YAML scalar or list, as for ros2 param set (3.5, true, '
                                '[1.0, 2.0], text)')
        if verb == 'load':
            p.add_argument('file', metavar='FILE.yaml',
                           help='ROS 2 parameter YAML (the node\'s section and /**)')
        p.add_argument('--timeout', type=seconds_argument('--timeout'), default=5.0, metavar='S',
                       help='wait at most S seconds for the node and each answer '
                            '(default 5)')
        p.set_defaults(func=_cmd_param)


# -- the commands ----------------------------------------------------------------------------

def _summary_text(s: dict) -> str:
    """The text summary of one run (a summary dict of ``simulate`` or ``run``)."""
    e = s['energy']
    reach = f"yes, t_conv = {seconds(s['t_conv'])}" if s['reached'] else 'no'
    conv = 'yes' if s['converged'] else 'no'
    lines = [
        f"scheme {s['scheme']}  uncertainty {signed(s['uncertainty'])}  seed "
        f"{number(s['seed'], 'd')}  duration {number(s['duration'], 'g', 's')}  "
        f"(wall {number(s['wall_s'], '.2f', 's')})",
        f"reached (phi <= {number(s['phi_stop'], 'g', 'J')}): {reach}  converged (reached, "
        f"stopped): {conv}",
        f"phi_final {s['phi_final']:.3e} J  formation error {s['formation_error_m'] * 1000:.3f}"
        f" mm  mean over the last part {number(s['mean_error_m'], '.3f', 'mm', scale=1000)}"
        f"  switches {s['switches']}",
        'Theta_hat / Theta: ' + '  '.join(f'{h:.4f}/{t:.4f}' for h, t in
                                          zip(s['theta_hat_final'], s['theta_true'])),
        f"energy: V0 {e['V0']:.4g} J  V_final {e['V_final']:.4g} J  dissipated "
        f"{e['dissipated']:.4g} J  residual {e['residual']:+.3g} J  max leak "
        f"{e['max_leak']:.3g} J ({100 * e['max_leak'] / e['V0']:.3f} % of V0)",
    ]
    if s.get('diverged'):
        lines.append(f"DIVERGED at t = {seconds(s['t_diverged'], 'unknown')}")
    return '\n'.join(lines)


def _trace_from_result(result, cfg, index=0) -> dict:
    s = result.summaries[index]
    trace = {k: result.series[k][:, index]
             for k in ('x', 'y', 'th', 'theta_hat', 'phi', 'V', 'D')}
    return {**trace, 't': result.t, 'theta_true': cfg.fleet.theta,
            'edges': list(cfg.formation.edges), 'phi_stop': s['phi_stop'],
            'robots': list(cfg.fleet.names),
            'title': f"{result.scheme.upper()}, U = {s['uncertainty']:g}, seed {s['seed']}"}


def _cmd_simulate(args) -> int:
    cfg = load_config(args.config, schema=FILE_PARAMETERS, scheme=args.scheme,
                      uncertainty=args.uncertainty, seed=args.seed, duration=args.duration)
    if cfg.values['driver.output'] == 'velocity':   # velocity-controlled bases (issue 7)
        result = simulate_velocity_batch(cfg)
    else:
        result = simulate(cfg)
    summary = result.summaries[0]
    if args.plot:
        from pbc_formation.bag.plots import plot_run     # matplotlib
        plot_run(_trace_from_result(result, cfg), args.plot)
        summary['plot'] = args.plot
    return _report(args, summary, [f'plots written to {args.plot}'] if args.plot else [])


def _report(args, summary: dict, lines) -> int:
    """The run's summary: one JSON object (``--json``), else its text and ``lines``."""
    print(json.dumps(summary) if args.json else '\n'.join([_summary_text(summary), *lines]))
    return 0


def _cmd_run(args) -> int:
    from pbc_formation.nodes.bringup import run_suite
    summary, _ = run_suite(args.config, lockstep=args.lockstep, scheme=args.scheme,
                           uncertainty=args.uncertainty, seed=args.seed,
                           duration=args.duration, executor=args.executor, record=args.record,
                           driver_output=args.driver_output, torques=args.torques,
                           velocities=args.velocities, foxglove=args.foxglove,
                           progress=not args.json)
    if args.record:
        summary['record'] = args.record
    return _report(args, summary, [
        f"node suite: {summary['mode']}, real-time factor {summary['real_time_factor']:.2f}, "
        f"lock-step timeouts {summary['lockstep_timeouts']}, rejected inputs "
        f"{summary['rejected_inputs']}, stale inputs {summary['stale_inputs']}"] +
        ([f'bag written to {args.record}'] if args.record else []))


def _cmd_record(args) -> int:
    from pbc_formation.nodes import recorder
    return recorder.run(args)


def _cmd_replay(args) -> int:
    from pbc_formation.nodes import replay
    return replay.run(args)


def _cmd_bridge(args) -> int:
    from pbc_formation.nodes import foxglove
    return foxglove.serve(args.foxglove, args.topics, args.duration)


def _cmd_status(args) -> int:
    from pbc_formation.nodes import status
    if args.json and not args.once:
        raise PbcError('status: --json needs --once (the live table is for a terminal)')
    return status.watch(once=args.once, as_json=args.json, timeout_s=args.timeout,
                        period_s=args.period)


def _cmd_param(args) -> int:
    from pbc_formation.nodes import param
    verb = args.param_command
    node = param.node_name(args.node)
    # the value and the file first: bad input costs no wait for the node
    if verb == 'set':
        value = param.parse_value(args.value)
    elif verb == 'load':
        values, wildcard = param.load_file(args.file, node)
    with param.ParameterClient(node, timeout_s=args.timeout) as client:
        if verb == 'list':
            print('\n'.join(client.names()))
        elif verb == 'get':
            print(param.value_text(client.get(args.name)))
        elif verb == 'set':
            client.set({args.name: value})
            print(f'set {args.name} = {param.value_text(client.get(args.name))}')
        elif verb == 'dump':
            sys.stdout.write(param.dump_yaml(node, client.get_all()))
        else:
            sent = client.set(values, wildcard)
            print(f'loaded {len(sent)} parameters from {args.file} into {node} '
                  f'({len(values) - len(sent)} left out: read-only and unchanged, or for '
                  'other nodes)')
    return 0


# -- entry points ----------------------------------------------------------------------------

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


def _command(args) -> int:
    if args.command in DDS_COMMANDS:
        apply_policy()
    return int(args.func(args))


def main(argv=None) -> int:
    """Entry point; returns the exit status.

    Any verb: a ``PbcError`` is one line on stderr and status 2; the reader of stdout going
    away (``pbc-formation analyze BAG | head -3``) ends the command quietly with
    :data:`SIGPIPE_STATUS`, as for other command-line tools in a pipeline.
    """
    try:
        args = build_parser().parse_args(argv)
        status = report_errors('pbc-formation', lambda: _command(args))
        sys.stdout.flush()
        return status
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        if not _stdout_closed():
            raise           # another pipe (not the user's stdout): a real error
        _quiet_stdout()
        return SIGPIPE_STATUS


def recorder_main(args=None) -> int:
    """Entry point of the ``recorder`` executable (``ros2 run pbc_formation recorder``)."""
    from pbc_formation.nodes import parameters, recorder
    return parameters.run_argparse_executable('recorder', build_recorder_parser, recorder.run,
                                              args)


def replay_main(args=None) -> int:
    """Entry point of the ``replay`` executable (``ros2 run pbc_formation replay``)."""
    from pbc_formation.nodes import parameters, replay
    return parameters.run_argparse_executable('replay', build_replay_parser, replay.run, args)


if __name__ == '__main__':
    sys.exit(main())

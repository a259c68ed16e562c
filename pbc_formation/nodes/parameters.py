"""ROS parameters of the nodes, declared from the whole table
:data:`pbc_formation.nodes.schema.FILE_PARAMETERS`, each value checked once by
:func:`pbc_formation.core.config.parse_parameters` (docs/nodes.md, Parameters); the
executables' ``main`` and their shutdown order.

Where the values come from, lowest priority first: the table's defaults; the YAML file of
the ``config_file`` parameter (its ``/**`` section and the node's own); ROS overrides
(``--ros-args --params-file``, ``-p name:=value``, ``Node(parameter_overrides=...)``), an
integer for a float converted as in files. At run time :class:`CheckedParameters` checks
each change (:func:`precheck`) before rclpy's descriptor checks, so that every refusal
names the parameter, the value and what is allowed; :func:`check_changes` then rebuilds the
whole :class:`Config` (cross-parameter rules) in the node's on-set callback.
"""

from __future__ import annotations

import difflib
import math
from pathlib import Path
import re
import signal
import sys
import threading

from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                SetParametersResult)
import rclpy
from rclpy.exceptions import ParameterUninitializedException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation
from rclpy.parameter import Parameter
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import remove_ros_args

from pbc_formation import report_errors
from pbc_formation.core.config import Config, load_yaml_parameters, parse_parameters
from pbc_formation.core.errors import ConfigError
from pbc_formation.nodes.dds import apply_policy
from pbc_formation.nodes.schema import FILE_PARAMETERS

__all__ = ['TYPES', 'descriptor', 'declare_from_table', 'check_changes',
           'CONFIG_FILE', 'usage_requested', 'CheckedParameters', 'precheck', 'check_overrides',
           'check_ros_arguments', 'close_ros']

CONFIG_FILE = 'config_file'
# parameters rclpy declares on every node (not in the table; rclpy checks them)
ROS_PARAMETERS = ('use_sim_time', 'start_type_description_service')

TYPES = {
    'float': Parameter.Type.DOUBLE, 'int': Parameter.Type.INTEGER,
    'str': Parameter.Type.STRING, 'bool': Parameter.Type.BOOL,
    'float_list': Parameter.Type.DOUBLE_ARRAY, 'int_list': Parameter.Type.INTEGER_ARRAY,
    'str_list': Parameter.Type.STRING_ARRAY,
}


def descriptor(p) -> ParameterDescriptor:
    """The ROS descriptor of a :class:`~pbc_formation.core.config.Param`."""
    unit = f' [{p.unit}]' if p.unit else ''
    desc = ParameterDescriptor(name=p.name, type=TYPES[p.kind].value,
                               description=f'{p.description}{unit}',
                               additional_constraints=f'allowed: {p.allowed()}',
                               read_only=bool(p.read_only))
    if math.isfinite(p.lo) and math.isfinite(p.hi):
        if p.kind == 'float':
            desc.floating_point_range = [FloatingPointRange(from_value=float(p.lo),
                                                            to_value=float(p.hi), step=0.0)]
        elif p.kind == 'int':
            desc.integer_range = [IntegerRange(from_value=int(p.lo), to_value=int(p.hi),
                                               step=0)]
    return desc


def _to_ros(p, value):
    if p.kind == 'float':
        return float(value)
    if p.kind == 'float_list':
        return [float(q) for q in value]
    if p.kind == 'int_list':
        return [int(q) for q in value]
    return value


def check_overrides(node, own=()) -> dict:
    """Every parameter given to ``node`` (params files, ``-p``, ``parameter_overrides``),
    typed; an unknown name (with the closest known one) or a bad value raises
    :class:`ConfigError`, as a ``--config`` file does, also for table parameters this node
    does not use. ``own``: the node's parameters outside the table (rclpy checks them)."""
    overrides = getattr(node, '_parameter_overrides', {})
    skip = {CONFIG_FILE, *ROS_PARAMETERS, *own}
    return parse_parameters({name: _plain(prm.value) for name, prm in overrides.items()
                             if name not in skip and not name.startswith('qos_overrides.')},
                            FILE_PARAMETERS)


def declare_from_table(node, names, own=()) -> dict:
    """Declare ``names`` (keys of FILE_PARAMETERS) and the read-only ``config_file`` on
    ``node`` and return the typed values of those set (optional ones without a value are
    declared typed but unset). Every parameter given and every one of the ``config_file`` is
    checked first (:func:`check_overrides`)."""
    given = check_overrides(node, own)
    path = node.declare_parameter(
        CONFIG_FILE, '', ParameterDescriptor(
            description='optional ROS parameter YAML file; its values are the defaults of '
                        'the other parameters (overrides win)', read_only=True)).value
    from_file = {}
    if path:        # as load_config: unknown names, bad values
        from_file = parse_parameters(load_yaml_parameters(path, node.get_fully_qualified_name()),
                                     FILE_PARAMETERS)
    values = {}
    for name in names:
        p = FILE_PARAMETERS[name]
        value = given.get(name, from_file.get(name, p.default))
        desc = descriptor(p)
        if value is None:
            node.declare_parameter(name, TYPES[p.kind], desc, ignore_override=True)
            continue
        node.declare_parameter(name, _to_ros(p, value), desc, ignore_override=True)
        values[name] = value
    return values


def check_changes(current: dict, params, build_config: bool = True):
    """A parameter change: (result, new_values, new_config or None).

    ``current``: the node's typed values; ``params``: the rclpy Parameters being set, each
    already checked and typed by :func:`precheck` (the one path of every set: the services
    and ``set_parameters`` of :class:`CheckedParameters`). With ``build_config`` the whole
    set is rebuilt as a :class:`Config` (cross-parameter rules). Nothing is applied here.
    """
    new = dict(current)
    changed = [p for p in params if p.name in FILE_PARAMETERS]
    for prm in changed:
        new[prm.name] = _plain(prm.value)
    try:
        cfg = Config(dict(new), FILE_PARAMETERS) if build_config else None
    except ConfigError as exc:
        # a cross-parameter rule: name what was set, then the rule that failed
        if len(changed) == 1 and changed[0].name != exc.name:
            prm = changed[0]
            reason = str(ConfigError(prm.name, new[prm.name],
                                     f'consistent with the other parameters ({exc})'))
        else:
            reason = str(exc)
        return SetParametersResult(successful=False, reason=reason), None, None
    return SetParametersResult(successful=True), new, cfg


def _plain(value):
    if isinstance(value, (list, tuple)) or hasattr(value, 'tolist'):
        return list(value)
    return value


def precheck(node, prm):
    """``(parameter, None)`` ready for rclpy (typed as the table says), or ``(None, reason)``
    with the reason of a :class:`ConfigError` (see the module doc)."""
    name, value = prm.name, _plain(prm.value)
    if not node.has_parameter(name):
        names = node.list_parameters([], 0).names
        close = difflib.get_close_matches(name, names, n=1, cutoff=0.5)
        hint = f' (did you mean {close[0]!r}?)' if close else ''
        return None, str(ConfigError(name, value, f'a parameter of node '
                                     f'{node.get_fully_qualified_name()}{hint}'))
    p = FILE_PARAMETERS.get(name)
    if node.describe_parameter(name).read_only:      # table structure, config_file, robot
        try:
            current = _plain(node.get_parameter(name).value)
        except ParameterUninitializedException:
            current = None
        return None, str(ConfigError(name, value, f'read-only (structure, fixed at start: '
                                     f'--ros-args -p / a params file); current value '
                                     f'{current!r}'))
    if p is None:
        return prm, None      # use_sim_time and other node-specific ones: rclpy's checks
    if prm.type_ == Parameter.Type.NOT_SET:
        return None, str(ConfigError(name, None, 'a value (parameters cannot be unset)'))
    try:
        checked = parse_parameters({name: value}, FILE_PARAMETERS)[name]
    except ConfigError as exc:
        return None, str(exc)
    return Parameter(name, TYPES[p.kind], _to_ros(p, checked)), None


class CheckedParameters:
    """Mixin for :class:`rclpy.node.Node` subclasses: :func:`precheck` every parameter of a
    ``set_parameters_atomically`` call (the path of both parameter services) first, and of
    ``set_parameters`` (in process), which then sets each parameter this way."""

    def set_parameters(self, parameter_list):
        return [self.set_parameters_atomically([prm]) for prm in parameter_list]

    def set_parameters_atomically(self, parameter_list):
        checked = []
        for prm in parameter_list:
            prm, reason = precheck(self, prm)
            if reason is not None:
                return SetParametersResult(successful=False, reason=reason)
            checked.append(prm)
        return super().set_parameters_atomically(checked)


_ROLE = re.compile(r':[a-z]+:`~?([^`<]*?)\s*(?:<[^>]*>)?`')


def plain_text(doc: str) -> str:
    """``doc`` (a module docstring in reST) as plain text for ``--help``: roles such as
    :class:`~a.b.C` become ``C`` (the target's last part with ``~``), double and single
    backquotes are dropped."""
    def role(m):
        text = m.group(0)
        target = m.group(1)
        return target.rsplit('.', 1)[-1] if ':`~' in text else target
    text = _ROLE.sub(role, doc)
    return text.replace('``', '').replace('`', '')


def usage_requested(args=None) -> bool:
    """True when ``-h``/``--help`` is among the non-ROS arguments of an executable."""
    argv = list(sys.argv if args is None else args)
    return any(a in ('-h', '--help') for a in remove_ros_args(args=argv)[1:])


def params_files(argv) -> list[str]:
    """The ``--params-file`` arguments among the ROS arguments (``--ros-args ... [--]``)."""
    files, in_ros, i = [], False, 0
    while i < len(argv):
        arg = argv[i]
        if arg == '--ros-args':
            in_ros = True
        elif arg == '--':
            in_ros = False
        elif in_ros and arg == '--params-file' and i + 1 < len(argv):
            files.append(argv[i + 1])
            i += 1
        i += 1
    return files


def check_ros_arguments(argv) -> None:
    """Before rclpy parses them: every params file exists (as ``--config`` must), and the
    ROS arguments parse; else a :class:`ConfigError` (one line)."""
    for path in params_files(argv):
        if not Path(path).is_file():
            raise ConfigError('--params-file', path, 'an existing YAML parameter file')
    try:
        remove_ros_args(args=argv)
    except rclpy_implementation.RCLInvalidROSArgsError as exc:
        reason = str(exc).split(', at ', 1)[0]
        raise ConfigError('--ros-args', ' '.join(argv[argv.index('--ros-args') + 1:]
                                                 if '--ros-args' in argv else []),
                          f'valid ROS arguments ({reason})') from None


def _prepare(args):
    """Host-only DDS policy and the ROS arguments checked, before ``rclpy.init``."""
    apply_policy()
    argv = list(sys.argv if args is None else args)
    check_ros_arguments(argv)
    return argv


def run_executable(name: str, usage: str, doc: str, make_node, args=None, done=None) -> int:
    """The ``main()`` of every executable (ros2/examples pattern): :func:`_prepare`;
    ``-h``/``--help`` prints ``usage`` and ``doc``; otherwise ``rclpy.init(args=args)``, the
    node of ``make_node()`` (which checks its parameters: :func:`declare_from_table`) spun
    until SIGINT / SIGTERM or ``done(node)``. Bad input: one line on stderr, status 2.

    Shutdown order: the signals only set a flag (rclpy's own handlers, which shut the context
    down at once, are off), so no callback is running or will run when the loop ends; then
    :func:`close_ros`. With rclpy's handlers a callback still publishing (the controller's
    zero torques while its input is stale) met a shut-down context: "publisher's context is
    invalid", a traceback about one Ctrl-C in seven.
    """
    return report_errors(name, lambda: _spin(_prepare(args), usage, doc, make_node, done))


def _spin(argv, usage, doc, make_node, done) -> int:
    if usage_requested(argv):
        print(f'usage: {usage}\n\n{plain_text(doc)}')
        return 0
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set())
                for sig in (signal.SIGINT, signal.SIGTERM)}
    rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    node = executor = None
    try:
        node = make_node()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        # a signal is seen within one wait (0.1 s) even when nothing else wakes the executor
        while not stop.is_set() and rclpy.ok() and not (done is not None and done(node)):
            executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        close_ros(node, executor)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0


def close_ros(node, executor, context=None) -> None:
    """The one teardown of a node spun by its own executor (node executables, ``bridge``,
    ``status``): the executor shut down (no callback runs after it), then the node destroyed
    (its timers and publishers), then the context; ``None`` for what was never made."""
    if executor is not None:
        executor.shutdown()
    if node is not None:
        node.destroy_node()
    rclpy.try_shutdown(context=context)


def run_argparse_executable(name: str, build_parser, run, args=None) -> int:
    """``main()`` of an executable with its own flags (recorder, replay): :func:`_prepare`,
    the non-ROS arguments to ``build_parser()``, then ``run(parsed, ros_args=argv)``; bad
    input is one line on stderr and status 2."""
    def main():
        argv = _prepare(args)
        return run(build_parser().parse_args(remove_ros_args(argv)[1:]), ros_args=argv)
    return report_errors(name, main)

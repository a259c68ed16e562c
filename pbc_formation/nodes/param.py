"""Parameters of any running ROS 2 node over its standard ``rcl_interfaces`` services.

What ``pbc-formation param list|get|set|dump|load`` runs (its parser is in
:mod:`pbc_formation.cli`), and the service helpers the Foxglove bridge and the status view
share (:func:`wait_future`, :func:`remote_parameters`). Works on any node, ours or not, like
``ros2 param``: ListParameters, DescribeParameters, GetParameterTypes, GetParameters and
SetParametersAtomically.

- A value from the command line is parsed as ``ros2 param set`` does: one YAML scalar or
  flow list (``3.5``, ``true``, ``[1.0, 2.0]``, ``text``); an integer for a parameter the
  node declares as a float (or float list) is sent as a float.
- Every set, one parameter or a whole file, is one SetParametersAtomically request: the node
  validates every value and applies all of them or none; a refusal is the node's reason.
- ``dump`` writes the node's section of a ROS 2 parameter file (nested maps), which ``load``
  and ``--ros-args --params-file`` read back; ``load`` takes the node's own section and the
  wildcard sections (``/**``, ``/*/driver``), leaves out a read-only parameter whose value
  is the current one (the structure a dump holds) and the names of a wildcard section the
  node does not declare (they are for other nodes), and refuses any other undeclared name.

Bad input (no such node within the wait, an unknown name, a value that is no YAML or no
ROS parameter value, a file that is no parameter file) is a :class:`ParamError`: one line.
"""

from __future__ import annotations

import difflib
import math
import os
import re
import threading
import time

import rclpy
from rcl_interfaces.msg import ParameterType, ParameterValue
from rclpy.context import Context
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.parameter import Parameter, parameter_value_to_python
from rclpy.parameter_client import AsyncParameterClient
import yaml

from pbc_formation import PbcError
from pbc_formation.core.config import flatten_parameters

__all__ = ['ParamError', 'ParameterClient', 'node_name', 'parse_value', 'value_text', 'dump_yaml',
           'load_file', 'wait_future', 'remote_parameters', 'SERVICE_TIMEOUT_S']

SERVICE_TIMEOUT_S = 5.0      # one parameter service call
_NODE_NAME = re.compile(r'(/[A-Za-z_][A-Za-z0-9_]*)+')
_ARRAYS = {ParameterType.PARAMETER_BOOL_ARRAY, ParameterType.PARAMETER_INTEGER_ARRAY,
           ParameterType.PARAMETER_DOUBLE_ARRAY, ParameterType.PARAMETER_STRING_ARRAY,
           ParameterType.PARAMETER_BYTE_ARRAY}


class ParamError(PbcError):
    """Bad input of ``pbc-formation param`` or a refusal of the node (one line)."""


def wait_future(future, timeout_s: float = SERVICE_TIMEOUT_S):
    """The result of a service future answered on another thread's executor, or None."""
    deadline = time.monotonic() + timeout_s
    while not future.done():
        if time.monotonic() > deadline:
            future.cancel()
            return None
        time.sleep(0.002)
    return future.result()


def remote_parameters(client, names, timeout_s: float = SERVICE_TIMEOUT_S) -> dict | None:
    """{name: rcl_interfaces ParameterValue} of ``names`` on the node of ``client`` (an
    rclpy AsyncParameterClient; its node spun by another thread); an unset parameter's value
    has type NOT_SET. None: no answer, or an undeclared name. (The GetParameters service
    answers nothing at all when one name is declared but unset, optional parameters: the
    types first, then the values of the set ones.)"""
    types = wait_future(client.get_parameter_types(list(names)), timeout_s)
    if types is None or len(types.types) != len(names):
        return None         # an undeclared name: the service answers every type
    have = [p for p, t in zip(names, types.types) if t != 0]
    res = wait_future(client.get_parameters(have), timeout_s) if have else None
    if have and res is None:
        return None
    values = dict(zip(have, res.values)) if res is not None else {}
    return {p: values.get(p, ParameterValue()) for p in names}


def node_name(text: str) -> str:
    """The fully qualified name of a node given as ``controller`` or ``/robot1/driver``."""
    name = text if text.startswith('/') else '/' + text
    if not _NODE_NAME.fullmatch(name):
        raise ParamError(f'NODE: invalid value {text!r}; allowed: a node name such as '
                         '/controller or /robot1/driver')
    return name


def parse_value(text: str):
    """A command-line value as ``ros2 param set`` reads it: one YAML scalar or flow list."""
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        reason = ' '.join(str(exc).split())
        raise ParamError(f'VALUE: invalid value {text!r}; allowed: a YAML scalar or list '
                         f'({reason})') from None
    if value is None:
        return text          # '' and '~': the text itself, as ros2 param set does
    return value


def _python(msg):
    value = parameter_value_to_python(msg)
    return list(value) if isinstance(value, (list, tuple)) or hasattr(value, 'tolist') \
        else value


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def to_parameter(name: str, value, declared: int) -> Parameter:
    """An rclpy Parameter of ``value`` for a parameter the node declared with type
    ``declared`` (rcl_interfaces ParameterType): an integer becomes a float for a float
    parameter, an empty list takes the declared array type."""
    T = ParameterType
    if declared == T.PARAMETER_DOUBLE and _number(value):
        value = float(value)
    elif isinstance(value, list) and declared == T.PARAMETER_DOUBLE_ARRAY and \
            all(_number(v) for v in value):
        value = [float(v) for v in value]
    elif isinstance(value, list) and value and all(_number(v) for v in value) and \
            any(isinstance(v, float) for v in value):
        value = [float(v) for v in value]      # [1, 2.5]: a float list
    if value == [] and declared in _ARRAYS:
        return Parameter(name, Parameter.Type(declared), [])
    try:
        return Parameter(name, value=value)
    except (TypeError, ValueError):
        raise ParamError(f'{name}: invalid value {value!r}; allowed: a ROS parameter value '
                         '(a bool, integer, float, text, or a list of one of them)') from None


def value_text(value) -> str:
    """A value as ``set`` reads it back (YAML flow); ``(not set)`` for an unset one."""
    if value is None:
        return '(not set)'
    text = yaml.safe_dump(value, default_flow_style=True, width=math.inf).strip()
    return text[:-4].rstrip() if text.endswith('\n...') else text


def _nested(values: dict) -> dict:
    """Dotted names as nested maps (a name that is also a prefix of another stays flat)."""
    out = {}
    prefixes = {n.rsplit('.', i)[0] for n in values for i in range(1, n.count('.') + 1)}
    for name in sorted(values):
        if name in prefixes:
            out[name] = values[name]
            continue
        tree, parts = out, name.split('.')
        for part in parts[:-1]:
            tree = tree.setdefault(part, {})
        tree[parts[-1]] = values[name]
    return out


def dump_yaml(node: str, values: dict) -> str:
    """The ROS 2 parameter file of ``values`` (unset ones left out) for the node ``node``."""
    plain = {k: v for k, v in values.items() if v is not None}
    return yaml.safe_dump({node: {'ros__parameters': _nested(plain)}}, sort_keys=False,
                          default_flow_style=None, width=99)


def _matches(pattern: str, node: str) -> bool:
    """A node-name key of a parameter file (``/**``, ``/*/driver``, ``controller``)."""
    pattern = pattern if pattern.startswith('/') else '/' + pattern
    rx = ''.join('.*' if part == '**' else '[^/]*' if part == '*' else re.escape(part)
                 for part in re.split(r'(\*\*|\*)', pattern))
    return re.fullmatch(rx, node) is not None


def load_file(path: str, node: str) -> tuple[dict, set]:
    """({name: value}, names from wildcard sections) of the parameter file ``path`` for the
    node ``node``: the wildcard sections first, the node's own section over them."""
    try:
        with open(path, encoding='utf-8') as fh:
            doc = yaml.safe_load(fh)
    except (OSError, UnicodeDecodeError) as exc:
        raise ParamError(f'{path}: cannot read ({exc.strerror or exc})') from None
    except yaml.YAMLError as exc:
        raise ParamError(f'{path}: invalid YAML ({" ".join(str(exc).split())})') from None
    if not isinstance(doc, dict):
        raise ParamError(f'{path}: not a ROS 2 parameter file (a map of node names to '
                         '{ros__parameters: ...})')
    values, wild = {}, set()
    keys = [k for k in doc if isinstance(k, str) and '*' in k and _matches(k, node)]
    own = [k for k in doc if isinstance(k, str) and '*' not in k and _matches(k, node)]
    if not keys and not own:
        raise ParamError(f'{path}: no section for {node} (nor /**); sections: '
                         f'{", ".join(map(str, doc))}'[:300])
    for key in keys + own:
        body = doc[key]
        if not isinstance(body, dict) or not isinstance(body.get('ros__parameters'), dict):
            raise ParamError(f'{path}: section {key!r} has no ros__parameters map')
        flat = flatten_parameters(body['ros__parameters'])
        if key in keys:
            wild.update(flat)
        else:
            wild.difference_update(flat)
        values.update(flat)
    return values, wild


class ParameterClient:
    """The parameter services of the node ``node``, from a node of a private context spun on
    a thread. Construction waits up to ``timeout_s`` for the node; each call then waits up to
    ``timeout_s`` for its answer. A context manager: leaving it shuts the context down."""

    def __init__(self, node: str, timeout_s: float = SERVICE_TIMEOUT_S):
        self.node_name = node_name(node)
        self.timeout_s = float(timeout_s)
        self._context = Context()
        rclpy.init(context=self._context, args=[])
        self._executor = self._thread = None
        try:
            self._node = rclpy.create_node(f'pbc_formation_param_{os.getpid()}',
                                           context=self._context,
                                           start_parameter_services=False,
                                           enable_rosout=False)
            self._client = AsyncParameterClient(self._node, self.node_name)
            self._executor = SingleThreadedExecutor(context=self._context)
            self._executor.add_node(self._node)
            self._thread = threading.Thread(target=self._spin, name='param-client',
                                            daemon=True)
            self._thread.start()
            deadline = time.monotonic() + self.timeout_s
            while not self._client.services_are_ready() and time.monotonic() < deadline:
                time.sleep(0.02)
            if not self._client.services_are_ready():
                raise ParamError(f'{self.node_name}: no such node answering within '
                                 f'{self.timeout_s:g} s (ROS_DOMAIN_ID '
                                 f'{os.environ.get("ROS_DOMAIN_ID", "0")})')
        except BaseException:
            self.close()
            raise

    def _spin(self) -> None:
        try:
            while self._context.ok():
                self._executor.spin_once(timeout_sec=0.05)
        except (ExternalShutdownException, RuntimeError):
            pass        # the context went down under the spin: closing

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Shut the private context down and join the spinning thread."""
        rclpy.try_shutdown(context=self._context)
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        if self._executor is not None:
            self._executor.shutdown(timeout_sec=1.0)

    def _answer(self, future, what: str):
        res = wait_future(future, self.timeout_s)
        if res is None:
            raise ParamError(f'{self.node_name}: no answer to {what} within '
                             f'{self.timeout_s:g} s')
        return res

    def names(self) -> list[str]:
        """The names of the node's parameters, sorted."""
        return sorted(self._answer(self._client.list_parameters(), 'ListParameters')
                      .result.names)

    def _known(self, names) -> None:
        have = self.names()
        for name in names:
            if name not in have:
                close = difflib.get_close_matches(name, have, n=1, cutoff=0.5)
                hint = f' (did you mean {close[0]!r}?)' if close else ''
                raise ParamError(f'{self.node_name} has no parameter {name!r}{hint}')

    def describe(self, names) -> dict:
        """{name: rcl_interfaces ParameterDescriptor} of declared ``names``."""
        names = list(names)
        res = self._answer(self._client.describe_parameters(names), 'DescribeParameters')
        return dict(zip(names, res.descriptors))

    def get_values(self, names) -> dict:
        """{name: Python value, None when unset} of declared ``names``."""
        names = list(names)
        self._known(names)
        msgs = remote_parameters(self._client, names, self.timeout_s)
        if msgs is None:
            raise ParamError(f'{self.node_name}: no answer to GetParameters within '
                             f'{self.timeout_s:g} s')
        return {n: _python(m) for n, m in msgs.items()}

    def get(self, name: str):
        """The value of one parameter (None: declared, unset)."""
        return self.get_values([name])[name]

    def get_all(self) -> dict:
        """Every parameter of the node: {name: value, None when unset}."""
        return self.get_values(self.names())

    def set(self, values: dict, wildcard=()) -> list[str]:
        """Set ``values`` {name: Python value} in one SetParametersAtomically request (all
        or nothing); return the names sent. Left out: the names of ``wildcard`` the node
        does not declare, and read-only parameters whose value is the current one. A
        refusal raises :class:`ParamError` with the node's reason."""
        have = set(self.names())
        values = {k: v for k, v in values.items() if k in have or k not in wildcard}
        self._known(values)
        info = self.describe(values)
        current = self.get_values([n for n, d in info.items() if d.read_only])
        params = [to_parameter(name, value, info[name].type) for name, value in values.items()
                  if not (info[name].read_only and _same(current[name], value))]
        if not params:
            return []
        res = self._answer(self._client.set_parameters_atomically(params),
                           'SetParametersAtomically')
        if not res.result.successful:
            reason = ' '.join(res.result.reason.split()) or 'no reason given'
            raise ParamError(f'{self.node_name} refused: {reason}')
        return [p.name for p in params]


def _same(a, b) -> bool:
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if _number(a) and _number(b):
        return float(a) == float(b)
    return a == b

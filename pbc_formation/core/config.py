"""Typed, validated configuration from a ROS 2 parameter YAML file (docs/configuration.md).

:data:`PARAMETERS` lists every core parameter (type, default, range, unit, meaning; the nodes
declare their ROS parameters from it too) and :func:`parse_parameters` is the one check of
every value: a wrong one raises :class:`~pbc_formation.core.errors.ConfigError` naming the
parameter, the value and what is allowed, an unknown name comes with the closest valid one.
:func:`read_yaml` reads every file within limits checked before the cost they bound is
paid, and :func:`check_fleet_size` bounds the fleet's N x N matrices before any is built.
"""

from __future__ import annotations

import bisect
import difflib
import functools
import math
from dataclasses import dataclass, field, make_dataclass
from pathlib import Path

import numpy as np

from pbc_formation.core.controllers import SCHEMES, Gains
from pbc_formation.core.errors import ConfigError, bounded_repr
from pbc_formation.core.formation import (GRAPH_PRESETS, SHAPE_PRESETS, Formation,
                                          edges_for, laplacian, shape_offsets)
from pbc_formation.core.noise import widen_for_noise
from pbc_formation.core.params import Estimates, Fleet, as_robot_array

__all__ = ['Param', 'PARAMETERS', 'NODE_NAMES', 'Config', 'Timing', 'Sensor', 'Actuator',
           'load_config', 'parse_parameters', 'fleet_from_values', 'estimates_from_values',
           'load_yaml_parameters', 'read_yaml', 'check_fleet_size', 'fleet_bytes',
           'max_robots', 'MAX_ROBOTS', 'flatten_parameters', 'TIME_VARYING', 'REQUIRED',
           'typed_view']

TIME_VARYING = ('pbvc', 'apbvc')
REQUIRED = ('robots', 'mass', 'inertia', 'com_offset')     # the parameters without a default
INF = math.inf


@dataclass(frozen=True)
class Param:
    """One parameter: ``kind`` is float, int, str, bool, float_list, int_list, str_list."""

    name: str
    kind: str
    default: object
    description: str
    unit: str = ''
    lo: float = -INF
    hi: float = INF
    lo_open: bool = False
    choices: tuple = ()
    hi_open: bool = False
    read_only: bool = False

    def allowed(self, unit: bool = True) -> str:
        """Human description of the allowed values (with the unit, unless ``unit`` is
        false)."""
        if self.choices:
            return 'one of ' + ', '.join(self.choices)
        base = {'float': 'a number', 'int': 'an integer', 'str': 'a string',
                'bool': 'true or false', 'float_list': 'a list of numbers',
                'int_list': 'a list of integers', 'str_list': 'a list of strings'}[self.kind]
        if self.lo > -INF or self.hi < INF:
            lo = '(' if self.lo_open else '['
            hi = ')' if self.hi_open else ']'
            base += f' in {lo}{_bound(self.lo, self.kind)}, {_bound(self.hi, self.kind)}{hi}'
        if self.unit and unit:
            base += f' [{self.unit}]'
        return base

    def check(self, value):
        """Return ``value`` converted to this parameter's type, or raise ConfigError."""
        bad = ConfigError(self.name, value, self.allowed())
        if not self.kind.endswith('_list'):
            return self._item(self.kind, value, bad)
        if not isinstance(value, (list, tuple)) or len(value) == 0:
            raise bad
        return [self._item(self.kind[:-5], item, bad) for item in value]

    def _item(self, kind, value, bad):
        """One value (a scalar or a list's item) of ``kind`` float, int, str or bool."""
        if kind in ('str', 'bool'):
            if not isinstance(value, str if kind == 'str' else bool) or \
                    (self.choices and value not in self.choices):
                raise bad
            return value
        if isinstance(value, bool) or not isinstance(value, (int, float)) or \
                (kind == 'int' and isinstance(value, float) and not value.is_integer()):
            raise bad
        try:
            value = int(value) if kind == 'int' else float(value)
        except OverflowError:       # an integer of hundreds of digits: beyond every range
            raise bad from None
        if (isinstance(value, float) and not math.isfinite(value)) or value < self.lo or \
                value > self.hi or (self.lo_open and value == self.lo) or \
                (self.hi_open and value == self.hi):
            raise bad
        return value


def _bound(value: float, kind: str) -> str:
    # integer bounds in full (2147483647, not 2.14748e+09)
    if kind in ('int', 'int_list') and math.isfinite(value):
        return str(int(value))
    return f'{value:g}'


_p = Param
_ROBOT = 'one per robot'


def _gains(family, k_s, phi_stop):
    """The gains of both schemes of ``family`` (time_varying, switching)."""
    return [
        _p(f'{family}.k_s', 'float', k_s, 'potential gain k_s (5.3)', 'N/m', 0, lo_open=True),
        _p(f'{family}.b_s', 'float', 60.0, 'damping b_s', 'N s/m', 0, lo_open=True),
        _p(f'{family}.k_p', 'float', 5.0, 'heading stiffness k_p', 'N m/rad', 0, lo_open=True),
        _p(f'{family}.k_d', 'float', 3.0, 'heading damping k_d', 'N m s/rad', 0, lo_open=True),
        _p(f'{family}.phi_stop', 'float', phi_stop, 'stopping threshold on phi', 'J', 0,
           lo_open=True),
        _p(f'{family}.stop_speed', 'float', 0.01, 'max ||v|| for the practical stop', 'm/s',
           0, lo_open=True),
    ]


PARAMETERS = {p.name: p for p in [
    _p('robots', 'str_list', None, 'robot names, also their ROS namespaces', read_only=True),
    _p('mass', 'float_list', None, f'true mass m_i, {_ROBOT}', 'kg', 0, lo_open=True,
       read_only=True),
    _p('inertia', 'float_list', None, f'true inertia I_i about the centre, {_ROBOT}',
       'kg m^2', 0, lo_open=True, read_only=True),
    _p('com_offset', 'float_list', None, f'centre-of-mass offset d_i ahead of the centre, '
       f'{_ROBOT}', 'm', 0, read_only=True),
    _p('wheel_radius', 'float_list', [0.0325], f'wheel radius r_w, {_ROBOT} or one value',
       'm', 0, lo_open=True, read_only=True),
    _p('half_track', 'float_list', [0.1], f'centre-to-wheel distance c, {_ROBOT} or one '
       'value', 'm', 0, lo_open=True, read_only=True),
    _p('gear_ratio', 'float_list', [1.0], f'gearbox ratio G (motor/wheel), {_ROBOT} or one '
       'value', '', 0, lo_open=True, read_only=True),
    _p('wheel_torque_limit', 'float', None, 'max |torque| per wheel at the wheel shaft; '
       'both wheels are scaled together (absent: no limit)', 'N m', 0, lo_open=True),
    _p('wheel_friction', 'float', 0.0, 'viscous friction of every wheel (bearings, gearbox): '
       'tau = -wheel_friction * wheel speed, in the plant (simulate and the simulator; '
       'torque drivers only; 0: none)', 'N m s/rad', 0.0, 1.0),
    _p('estimated_mass', 'float_list', None, 'nominal mass m_hat (overrides uncertainty)',
       'kg', 0, lo_open=True),
    _p('estimated_inertia', 'float_list', None, 'nominal inertia I_hat (overrides '
       'uncertainty)', 'kg m^2', 0, lo_open=True),
    _p('estimated_theta', 'float_list', None, 'nominal Theta_hat = m_hat d (overrides '
       'uncertainty)', 'kg m'),
    _p('uncertainty', 'float', 0.0, 'U: estimates = true * (1 - U); negative over-estimates',
       '', -9.0, 1.0, read_only=True, hi_open=True),
    _p('uncertainty_scope', 'str', 'theta', 'what U applies to: theta (m, I and Theta = m d '
       'each by (1 - U)) or parameters (m, I and the offset d each by (1 - U): Theta_hat = '
       '(1 - U)^2 Theta)', choices=('theta', 'parameters'), read_only=True),
    _p('scheme', 'str', 'apbvc', 'control scheme', choices=tuple(SCHEMES)),
    _p('graph', 'str', 'ring', 'formation graph', choices=GRAPH_PRESETS + ('explicit',),
       read_only=True),
    _p('edges', 'int_list', None, 'explicit edges as a flat list i0, j0, i1, j1, ...', '',
       0, read_only=True),
    _p('shape', 'str', 'polygon', 'desired shape', choices=SHAPE_PRESETS, read_only=True),
    _p('shape_size', 'float', 1.0, 'polygon side / line spacing / isosceles base', 'm', 0,
       lo_open=True, read_only=True),
    _p('shape_height', 'float', None, 'isosceles apex height', 'm', 0, lo_open=True,
       read_only=True),
    _p('offsets_x', 'float_list', None, 'explicit offsets o_d x', 'm', read_only=True),
    _p('offsets_y', 'float_list', None, 'explicit offsets o_d y', 'm', read_only=True),
    _p('initial_x', 'float_list', None, 'initial x (else drawn from the seed)', 'm'),
    _p('initial_y', 'float_list', None, 'initial y (else drawn from the seed)', 'm'),
    _p('initial_yaw', 'float_list', None, 'initial yaw (else drawn from the seed)', 'rad'),
    _p('initial_box', 'float', 3.0, 'side of the square initial positions are drawn from',
       'm', 0, lo_open=True),
    _p('initial_jitter', 'float_list', None, 'placement error of the given initial poses: '
       'position and yaw standard deviations [m, rad], normal per robot, drawn from the seed '
       '(absent: the poses as given)', '', 0.0),
    _p('seed', 'int', 0, 'random seed for initial poses and noise', '', 0, 2**31 - 1),
    _p('duration', 'float', 30.0, 'simulated time', 's', 0, 86400.0, lo_open=True),
    _p('control_rate', 'float', 240.0, 'controller rate (the mocap rate)', 'Hz', 1.0,
       10000.0, read_only=True),
    _p('plant_rate', 'float', 1000.0, 'minimal RK4 rate of the plant (>= control_rate)',
       'Hz', 1.0, 1e6, read_only=True),
    _p('final_heading', 'float', None, 'final heading r_d after the stop (absent: hold)',
       'rad', -10.0, 10.0),
    _p('restart_ratio', 'float', 100.0, 'resume after a stop when phi > ratio * phi_stop '
       '(0: never)', '', 0.0),
    _p('zoh_compensation', 'bool', True, 'evaluate position/heading terms at mid-period '
       '(second-order accurate zero-order hold)'),
    _p('mocap.position_noise', 'float', 0.0, 'mocap position noise (std): the simulator '
       'adds it, the stop and switching tests allow for it', 'm', 0.0, 1.0),
    _p('mocap.yaw_noise', 'float', 0.0, 'mocap yaw noise (std): the simulator adds it, the '
       'switching tests allow for it', 'rad', 0.0, 1.0),
    _p('supervisor.pose_predict', 'str', 'auto', 'the supervisor\'s pose average is carried '
       'forward between steps with the measured twist (twist), or not (none); auto: twist '
       'unless the velocities are differentiated from the same poses',
       choices=('auto', 'twist', 'none')),
    _p('noise_allowance', 'bool', True, 'the stop and switching tests allow for the '
       'declared mocap noise (core/noise.py); false: they test the poses as measured'),
    _p('velocity.source', 'str', 'plant', 'plant (ground truth / odometry) or differentiate '
       '(from mocap poses)', choices=('plant', 'differentiate')),
    _p('velocity.window', 'int', 2, 'poses in the least-squares derivative window (2: '
       'finite difference)', '', 2, 240),
    _p('velocity.filter_hz', 'float', 20.0, 'low-pass cut-off of differentiated velocity',
       'Hz', 0.0, 1e4, lo_open=True),
] + _gains('time_varying', 500.0, 1e-5) + [
    _p('time_varying.omega_o', 'float', 1.0, 'heading reference rate omega_o', 'rad/s',
       -50.0, 50.0),
    _p('time_varying.heading0', 'float', 0.0, 'heading reference th_o(0)', 'rad', -10.0, 10.0),
    _p('time_varying.gamma', 'float', 50.0, 'APBVC adaptation gain gamma (3.10)', '', 0,
       lo_open=True),
] + _gains('switching', 200.0, 2e-5) + [
    _p('switching.headings', 'float_list', [0.0, math.pi / 2], 'switching headings th_sigma',
       'rad', -10.0, 10.0),
    _p('switching.delta_m', 'float', 1e-4, 'strip half-width delta_m around G_sigma', 'm', 0,
       lo_open=True),
    _p('switching.eps_v', 'float', 1e-3, 'max ||v|| to switch', 'm/s', 0, lo_open=True),
    _p('switching.heading_tol', 'float', 1e-3, 'max |th - th_sigma| to switch', 'rad', 0,
       lo_open=True),
    _p('switching.rate_tol', 'float', 1e-2, 'max |w| to switch; sgn -> sat below it',
       'rad/s', 0, lo_open=True),
    _p('switching.min_dwell', 'float', 0.5, 'min time between switches', 's', 0.0),
    _p('switching.turn_time', 'float', 0.0, 'each set-point change followed as a '
       'minimum-jerk transition of this duration (0: a step, as in the thesis)', 's', 0.0,
       10.0),
    _p('robust.eta', 'float', 5.0, 'RPBSC sliding gain eta (4.5), >= |Theta_tilde| |w|',
       'kg m/s', 0.0),
    _p('robust.rho', 'float', 1.0, 'RPBSC bound rho >= ||Theta - Theta_hat|| (4.10)',
       'kg m', 0.0),
    _p('robust.eps_r', 'float', 1e-3, 'boundary layer eps of (4.11)', 'kg m^2/s^3', 0,
       lo_open=True),
    _p('robust.eps_s', 'float', 1e-3, 'sat(v / eps_s) boundary layer of (4.13)', 'm/s', 0,
       lo_open=True),
    _p('robust.sliding', 'str', 'equivalent', 'realisation of sgn(v) at the control rate',
       choices=('equivalent', 'implicit', 'sgn')),
    _p('robust.leak_norm', 'str', 'robot', 'robot: |w_i| per robot; stacked: ||r\'||',
       choices=('robot', 'stacked')),
    # The simulated world beyond the plant: the mocap sensor's faults, the motor drivers'
    # model and brake, the velocity-commanded base (issue 7). The simulator node and the
    # drivers read them; simulate and sweep model the velocity base.
    _p('mocap.latency', 'float', 0.0, 'delay of the published mocap frames (rounded to '
       'whole frames)', 's', 0.0, 1.0),
    _p('mocap.drop_rate', 'float', 0.0, 'probability that a mocap frame is dropped '
       '(seeded)', '', 0.0, 0.5),
    _p('driver.torque_constant', 'float', 0.1, 'motor torque constant k_t', 'N m/A', 0,
       lo_open=True),
    _p('driver.current_limit', 'float', 0.0, 'motor current limit (0: none)', 'A', 0.0),
    _p('driver.torque_limit', 'float', 0.0, 'motor torque limit, before the gearbox '
       '(0: none)', 'N m', 0.0),
    _p('driver.output', 'str', 'effort', 'effort: wheel_cmd torques; velocity: cmd_vel '
       '(TwistStamped) integrated from the torques with the nominal dynamics. The simulator '
       'and simulate model the matching base', choices=('effort', 'velocity'), read_only=True),
    _p('driver.max_speed', 'float', 0.0, 'velocity mode: limit of |v| commanded (0: none)',
       'm/s', 0.0),
    _p('driver.max_yaw_rate', 'float', 0.0, 'velocity mode: limit of |w| commanded '
       '(0: none)', 'rad/s', 0.0),
    _p('driver.max_accel', 'float', 0.0, 'velocity mode: limit of |v\'| of the integrator '
       '(0: none)', 'm/s^2', 0.0),
    _p('driver.max_yaw_accel', 'float', 0.0, 'velocity mode: limit of |w\'| of the '
       'integrator (0: none)', 'rad/s^2', 0.0),
    _p('base.bandwidth', 'float', 10.0, 'simulated velocity base: bandwidth of its '
       'wheel-speed loop', 'Hz', 0.0, 1e4, lo_open=True),
    _p('base.torque_limit', 'float', 0.0, 'simulated velocity base: wheel torque limit of '
       'its loop, ratio kept (0: none)', 'N m', 0.0),
    _p('mocap.jitter', 'float', 0.0, 'simulator: age of each mocap measurement, uniform in '
       '[0, jitter) (seeded, at most one control period); the frame keeps its nominal stamp',
       's', 0.0, 1.0),
    _p('brake.damping', 'float', 0.05, 'simulator: motor drivers\' brake on a stop (zero) '
       'command or a command timeout, tau = -damping * wheel speed, limited by '
       'wheel_torque_limit (0: coast)', 'N m s/rad', 0.0, 10.0),
]}

NODE_NAMES = frozenset((
    'pose_input', 'sync_tolerance', 'diagnostics_rate', 'lockstep', 'lockstep_timeout',
    'cmd_timeout', 'driver.watchdog_periods', 'mocap.topic_pattern', 'mocap.bodies',
    'velocity.odom_sync', 'input.frame_id', 'input.max_position', 'input.max_speed',
    'input.max_yaw_rate', 'input.quaternion_tolerance', 'input.max_future', 'torque_output',
    'torque_input', 'velocity.topic', 'pose_timeout', 'driver_timeout', 'realtime.priority',
    'realtime.gc'))
"""Names a parameter file may also hold: the nodes' own parameters, declared by
:data:`pbc_formation.nodes.schema.NODE_PARAMETERS` (test_core_config checks that the two
agree). Without a ``schema`` (``sweep``, ``tune``, a bag's run information) they are kept
unchecked, so that one file configures every program."""


def flatten_parameters(tree, prefix=''):
    """A parameter file's nested ``ros__parameters`` as dotted names -> values."""
    out = {}
    for key, val in tree.items():
        name = f'{prefix}{key}'
        if isinstance(val, dict):
            out.update(flatten_parameters(val, name + '.'))
        else:
            out[name] = val
    return out


def parse_parameters(raw: dict, schema: dict | None = None) -> dict:
    """Validate a flat {name: value} dict; return typed values (missing keys absent).

    THE check of every parameter value, wherever it comes from: a file, a command-line
    override, a node's ROS parameters at start or a live change. ``schema``: {name:
    :class:`Param`} (default: the core table :data:`PARAMETERS`, the nodes' names
    :data:`NODE_NAMES` kept as given). An unknown name is refused with the closest known
    one, the same whatever the schema."""
    table = PARAMETERS if schema is None else schema
    out = {}
    for name, value in raw.items():
        p = table.get(name)
        if p is not None:
            out[name] = p.check(value)
        elif schema is None and name in NODE_NAMES:
            out[name] = value
        else:
            known = sorted(set(table) | set(PARAMETERS) | NODE_NAMES)
            close = difflib.get_close_matches(name, known, n=1, cutoff=0.5)
            hint = f'a known parameter (did you mean {close[0]!r}?)' if close else \
                'a known parameter (see docs/configuration.md)'
            raise ConfigError(name, value, hint)
    return out


# -- limits of a configuration (issue 19, item 7) -------------------------------------------
FLEET_MEMORY_BYTES = 512 * 2**20
"""What the matrices of one fleet may take: the Laplacian, its eigen-decomposition and the
switching manifold's projection per heading are dense N x N float64 matrices (measured:
about 10 + P of them at once for P headings), and each edge of the graph takes about 200
bytes (edge lists of the config and the formation)."""
EDGE_BYTES = 200
MAX_FILE_BYTES = 4 * 2**20
"""The largest parameter file read (larger: refused before it is read)."""
MAX_YAML_VALUES = 50_000
"""YAML nodes (scalars, lists, maps) of one file, aliases counted as what they expand to."""
MAX_ALIAS_VALUES = 10_000
"""YAML nodes that aliases may add in all (an alias counts as the nodes it stands for)."""
MAX_YAML_DEPTH = 32
"""Nesting of lists and maps in a file (aliases counted at the depth they expand to)."""


def fleet_bytes(n: int, headings: int = 2, edges: int = 0) -> int:
    """Memory [bytes] the dense matrices and the edge lists of ``n`` robots take with
    ``headings`` switching headings and ``edges`` edges (see :data:`FLEET_MEMORY_BYTES`)."""
    return 8 * (10 + headings) * n * n + EDGE_BYTES * edges


def graph_edge_count(graph: str | None, n: int, edges=None) -> int:
    """Edges of a preset graph of ``n`` robots (or of an explicit flat list), not built;
    0 for ``graph=None`` (no graph known: a lower bound)."""
    if graph is None:
        return 0
    if graph == 'complete':
        return n * (n - 1) // 2
    if graph == 'path':
        return max(n - 1, 0)
    if graph == 'explicit':
        return len(edges) // 2 if isinstance(edges, (list, tuple)) else 0
    return n if n >= 3 else int(n == 2)


def max_robots(graph: str | None = None, headings: int = 2, edges=None) -> int:
    """The largest fleet whose :func:`fleet_bytes` fits :data:`FLEET_MEMORY_BYTES` (``graph``
    None: whatever the graph, the edges not counted)."""
    cap = math.isqrt(FLEET_MEMORY_BYTES // (8 * (10 + headings))) + 1
    # the fleets of 0..cap robots that fit come first (fleet_bytes grows with n)
    return bisect.bisect_right(range(cap + 1), FLEET_MEMORY_BYTES, key=lambda n: fleet_bytes(
        n, headings, graph_edge_count(graph, n, edges))) - 1


MAX_ROBOTS = max_robots()
"""No configuration has more robots (two headings, no edges counted); a list longer than
this in a file (other than ``edges``) is refused while the file is read."""


def _size_text(nbytes: float) -> str:
    for unit, scale in (('GiB', 2**30), ('MiB', 2**20), ('KiB', 2**10)):
        if nbytes >= scale:
            return f'{nbytes / scale:.3g} {unit}'
    return f'{int(nbytes)} bytes'


def fleet_allowed(n: int | None = None, graph: str | None = None, headings: int = 2,
                  edges=None) -> str:
    """What a fleet too large for memory is allowed (``n`` robots: and what they need)."""
    which = f' with the {graph} graph' if graph else ''
    text = (f'at most {max_robots(graph, headings, edges)} robots{which} and {headings} '
            f'headings (a fleet holds about {10 + headings} N x N matrices of 8-byte floats '
            f'and {EDGE_BYTES} bytes per edge; limit {_size_text(FLEET_MEMORY_BYTES)}')
    if n:
        need = fleet_bytes(n, headings, graph_edge_count(graph, n, edges))
        text += f'; {n} robots need {_size_text(need)}'
    return text + ')'


def check_fleet_size(n: int, graph: str | None = 'ring', edges=None,
                     headings: int = 2) -> None:
    """Raise ConfigError('robots', ...) when ``n`` robots would not fit
    :data:`FLEET_MEMORY_BYTES` (checked before anything of size N x N is allocated)."""
    if fleet_bytes(n, headings, graph_edge_count(graph, n, edges)) > FLEET_MEMORY_BYTES:
        raise ConfigError('robots', _Excerpt(f'[... {n} robots]'),
                          fleet_allowed(n, graph, headings, edges))


class _Excerpt(str):
    """A value shown as it is in a message (an excerpt of a value too long to show)."""

    def __repr__(self):
        return str(self)


def _scalar_excerpt(nodes, limit: int) -> _Excerpt:
    """``[a, b, c, ... more than LIMIT items]`` from the first composed items of a list."""
    shown = []
    for node in nodes[:3]:
        text = node.value if isinstance(node.value, str) else f'<{node.id}>'
        shown.append(text if len(text) <= 24 else text[:21] + '...')
    return _Excerpt('[' + ', '.join(shown) + f', ... more than {limit} items]')


@functools.cache
def _loader_classes():
    """The YAML loaders of :func:`load_yaml_parameters` (yaml is imported only here):
    PyYAML's safe loader with bounded composition and strict maps, over libyaml's event
    parser when PyYAML has it (3 to 10 times faster), else over PyYAML's Python parser."""
    import yaml
    from yaml.composer import Composer
    from yaml.events import AliasEvent
    from yaml.nodes import MappingNode, ScalarNode, SequenceNode

    class _Limit(yaml.YAMLError):
        """A file beyond a limit: ``name`` (a parameter, else None: the file), value, allowed."""

        def __init__(self, name, value, allowed):
            super().__init__(allowed)
            self.parts = (name, value, allowed)

    class Bounded(Composer):
        """Composition that counts what it builds (values, aliases, depth, list lengths) and
        refuses a file beyond the limits; maps whose keys repeat are refused."""

        def __init__(self, stream):
            self._parser.__init__(self, stream)
            Composer.__init__(self)     # the anchors (libyaml's loader composes in C)
            self._values = 0          # nodes composed, aliases counted as they expand
            self._aliased = 0         # nodes added by aliases
            self._deepest = 0         # deepest level reached in the current subtree
            self._keys = []           # the key of each open collection (None: no key)
            self._open = set()        # anchors whose node is still being composed
            self._sizes = {}          # id(anchored node) -> (values, height)

        def compose_node(self, parent, index):
            if isinstance(parent, SequenceNode):
                self._count_item(parent, index)
            if self.check_event(AliasEvent):
                event = self.peek_event()
                node = self.anchors.get(event.anchor)
                if node is not None:
                    if event.anchor in self._open:
                        raise _Limit(None, None, 'no alias inside its own anchor (line '
                                     f'{event.start_mark.line + 1} refers to *'
                                     f'{event.anchor[:40]} before its end)')
                    size, height = self._sizes[id(node)]
                    self._aliased += size
                    if self._aliased > MAX_ALIAS_VALUES:
                        raise _Limit(None, None, f'aliases that expand to at most '
                                     f'{MAX_ALIAS_VALUES} values in all (the alias on line '
                                     f'{event.start_mark.line + 1} goes beyond)')
                    self._add_values(size, event)
                    self._reach(len(self._keys) + height, event)
                return super().compose_node(parent, index)
            event = self.peek_event()
            self._add_values(1, event)
            collection = not isinstance(event, yaml.ScalarEvent)
            start, outer = self._values - 1, self._deepest
            level = len(self._keys) + 1     # one open collection per level around it
            self._deepest = level
            self._reach(level, event)
            if collection:
                self._keys.append(index.value if isinstance(index, ScalarNode) else None)
            if event.anchor is not None:
                self._open.add(event.anchor)
            try:
                node = super().compose_node(parent, index)
            finally:
                if collection:
                    self._keys.pop()
            if event.anchor is not None:
                self._open.discard(event.anchor)
                self._sizes[id(node)] = (self._values - start, self._deepest - level + 1)
            self._deepest = max(outer, self._deepest)
            return node

        def _add_values(self, count, event):
            self._values += count
            if self._values > MAX_YAML_VALUES:
                raise _Limit(None, None, f'at most {MAX_YAML_VALUES} values in all, aliases '
                             f'expanded (line {event.start_mark.line + 1} goes beyond)')

        def _reach(self, level, event):
            self._deepest = max(self._deepest, level)
            if level > MAX_YAML_DEPTH:
                raise _Limit(None, None, f'lists and maps nested at most {MAX_YAML_DEPTH} '
                             f'deep (line {event.start_mark.line + 1} is deeper)')

        def _count_item(self, parent, index):
            key = self._keys[-1] if self._keys else None
            if index < MAX_ROBOTS or key == 'edges':
                return
            sample = _scalar_excerpt(parent.value, MAX_ROBOTS)
            name = key if isinstance(key, str) else '--config'
            if key == 'robots':
                raise _Limit('robots', sample, fleet_allowed())
            raise _Limit(name, sample, f'a list of at most {MAX_ROBOTS} items (one per '
                         f'robot, at most {MAX_ROBOTS} robots)')

        def construct_mapping(self, node, deep=False):
            if isinstance(node, MappingNode):
                seen = {}
                for key_node, _ in node.value:
                    if key_node.tag == 'tag:yaml.org,2002:merge':
                        continue    # merged keys are overridden by the map's own, as meant
                    key = self.construct_object(key_node, deep=True)
                    try:
                        first = seen.setdefault(key, key_node)
                    except TypeError:       # unhashable: PyYAML's own error below
                        continue
                    if first is not key_node:
                        raise _Limit(None, None, f'each key once per map: {bounded_repr(key)} '
                                     f'is on lines {first.start_mark.line + 1} and '
                                     f'{key_node.start_mark.line + 1}')
            return super().construct_mapping(node, deep=deep)

    parsers = {'python': yaml.SafeLoader}
    if getattr(yaml, '__with_libyaml__', False):
        parsers['libyaml'] = yaml.CSafeLoader
    loaders = {'limit': _Limit}
    for key, parser in parsers.items():
        loaders[key] = type(f'{key}_loader', (Bounded, parser), {'_parser': parser})
    return loaders


def read_yaml(path, parser: str | None = None, option: str = '--config'):
    """The document of the YAML file ``path``, read within the limits above; a file beyond
    them, or not YAML, raises one ConfigError naming ``option`` (the command-line option
    that gave the file) or the parameter at fault.

    ``parser``: 'libyaml' or 'python' (default: libyaml when PyYAML has it)."""
    import yaml
    path = Path(path)
    try:
        exists = path.is_file()
    except (OSError, ValueError):       # a name too long, a NUL byte
        exists = False
    if not exists:
        raise ConfigError(option, str(path), 'an existing YAML parameter file')
    try:
        with path.open('rb') as fh:         # never more than the limit in memory
            data = fh.read(MAX_FILE_BYTES + 1)
        size = max(path.stat().st_size, len(data))
    except OSError as exc:
        raise ConfigError(option, str(path), f'a readable file ({exc.strerror})') from None
    if len(data) > MAX_FILE_BYTES:
        raise ConfigError(option, str(path), f'a file of at most '
                          f'{_size_text(MAX_FILE_BYTES)} (this one: {_size_text(size)})')
    try:
        text = data.decode('utf-8')
    except UnicodeDecodeError as exc:
        raise ConfigError(option, str(path), f'UTF-8 text (byte {exc.start} is '
                          'not)') from None
    loaders = _loader_classes()
    loader = loaders[parser or ('libyaml' if 'libyaml' in loaders else 'python')](text)
    try:
        return loader.get_single_data()
    except loaders['limit'] as exc:
        name, value, allowed = exc.parts
        if name is None:
            name, value = option, str(path)
        raise ConfigError(name, value, allowed) from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, 'problem_mark', None)
        problem = str(getattr(exc, 'problem', None) or '')[:80]
        where = ', '.join(([f'line {mark.line + 1}'] if mark else []) +
                          ([problem] if problem else []))
        raise ConfigError(option, str(path), f'valid YAML ({where})' if where else
                          'valid YAML') from None
    except (ValueError, TypeError, OverflowError) as exc:   # e.g. an int of 5000 digits
        raise ConfigError(option, str(path), f'valid YAML values ({str(exc)[:80]})') \
            from None
    finally:
        loader.dispose()


def load_yaml_parameters(path, node: str | None = None, option: str = '--config') -> dict:
    """Read the flat parameters of ``/**`` (and of the section ``node``) from a YAML file
    (:func:`read_yaml`: bounded size, values, aliases and depth, no repeated key); errors
    about the file name ``option`` (``--config``, or ``--params-file`` for a node)."""
    doc = read_yaml(path, option=option)
    path = Path(path)
    if not isinstance(doc, dict) or not doc:
        raise ConfigError(option, str(path), "a map '/**: {ros__parameters: {...}}'")
    flat = {}
    for section in ['/**'] + ([node] if node else []):
        if section not in doc:
            continue
        body = doc[section]
        if not isinstance(body, dict) or set(body) != {'ros__parameters'} or \
                not isinstance(body['ros__parameters'], dict):
            raise ConfigError(section, body, "a map with the single key 'ros__parameters'")
        flat.update(flatten_parameters(body['ros__parameters']))
    if '/**' not in doc:
        raise ConfigError(option, str(path), "a '/**:' section with ros__parameters")
    return flat


_BROADCAST = ('wheel_radius', 'half_track', 'gear_ratio')   # one value: every robot's


def fleet_from_values(v: dict) -> Fleet:
    """The :class:`Fleet` (true parameters) of validated values; a one-item list of
    ``wheel_radius``, ``half_track`` or ``gear_ratio`` is every robot's value."""
    per = {name: v[name][0] if name in _BROADCAST and len(v[name]) == 1 else v[name]
           for name in ('mass', 'inertia', 'com_offset') + _BROADCAST}
    return Fleet(names=tuple(v['robots']), **per)


def estimates_from_values(fleet: Fleet, v: dict, uncertainty: float | None = None) -> Estimates:
    """The controller's nominal parameters: ``estimated_*`` where given, else the true ones
    scaled by U (``uncertainty``, default: the configured one) as ``uncertainty_scope``
    says; new arrays on every call (a controller adapts its own). An explicit U is checked
    as the parameter is (the configured one was, when it was read)."""
    u = v['uncertainty'] if uncertainty is None else PARAMETERS['uncertainty'].check(uncertainty)
    return fleet.estimates(u,
                           mass=v.get('estimated_mass'), inertia=v.get('estimated_inertia'),
                           theta=v.get('estimated_theta'), scope=v['uncertainty_scope'])


@dataclass(frozen=True)
class Timing:
    """Rates and durations of a run, built once from the validated values."""

    control_rate: float     # [Hz], the mocap rate
    plant_rate: float       # [Hz], the minimal RK4 rate
    duration: float         # [s]
    seed: int
    control_period: float   # [s], 1 / control_rate
    substeps: int           # RK4 sub-steps per control period: ceil(plant / control rate)

    @classmethod
    def from_values(cls, v: dict) -> 'Timing':
        rate, plant = v['control_rate'], v['plant_rate']
        return cls(rate, plant, v['duration'], v['seed'], 1.0 / rate,
                   int(math.ceil(plant / rate - 1e-9)))


_TYPES = {'float': float, 'int': int, 'str': str, 'bool': bool}


def typed_view(name: str, table: dict, names, strip=(), doc: str = '', module: str = __name__):
    """A frozen dataclass ``name`` with one field per parameter of ``names`` (keys of
    ``table``), named as the parameter with a prefix in ``strip`` left out and its dots as
    underscores. ``from_values(values)`` builds it from validated values: the table's default
    where a name is absent, a list as a tuple."""
    attrs = {}
    for param in names:
        short = next((param[len(prefix):] for prefix in strip if param.startswith(prefix)),
                     param)
        attrs[short.replace('.', '_')] = param

    def from_values(cls, values: dict):
        kw = {}
        for attr, param in attrs.items():
            value = values.get(param, table[param].default)
            kw[attr] = tuple(value) if isinstance(value, list) else value
        return cls(**kw)

    def annotation(p):
        kind = tuple if p.kind.endswith('_list') else _TYPES[p.kind]
        return kind if p.default is not None else kind | None
    return make_dataclass(name, [(attr, annotation(table[param])) for attr, param in
                                 attrs.items()], frozen=True,
                          namespace={'from_values': classmethod(from_values), '__doc__': doc,
                                     '__module__': module})


Sensor = typed_view('Sensor', PARAMETERS, (
    'mocap.position_noise', 'mocap.yaw_noise', 'mocap.latency', 'mocap.drop_rate',
    'mocap.jitter', 'velocity.source', 'velocity.window', 'velocity.filter_hz'),
    strip=('mocap.',), doc='The mocap as simulated (noise std, faults) and where the '
    'velocities come from.')
Actuator = typed_view('Actuator', PARAMETERS, (
    'wheel_torque_limit', 'driver.output', 'driver.torque_constant', 'driver.current_limit',
    'driver.torque_limit', 'brake.damping', 'driver.max_speed', 'driver.max_yaw_rate',
    'driver.max_accel', 'driver.max_yaw_accel', 'base.bandwidth', 'base.torque_limit'),
    strip=('driver.',), doc='Between the controller\'s torques and the wheels: the limit at '
    'the wheel shaft, the motor drivers (model, brake) or the velocity-commanded base.')


_GAIN_PARAMETERS = (
    'restart_ratio', 'time_varying.omega_o', 'time_varying.heading0', 'time_varying.gamma',
    'switching.delta_m', 'switching.eps_v', 'switching.heading_tol', 'switching.rate_tol',
    'switching.min_dwell', 'switching.turn_time', 'robust.eta', 'robust.rho', 'robust.eps_r',
    'robust.eps_s', 'robust.leak_norm', 'robust.sliding')
"""The :class:`Gains` of every scheme named by their parameter's last part (and the family's
k_s, b_s, k_p, k_d, phi_stop, stop_speed)."""


@dataclass
class Config:
    """The validated configuration of one scenario (see :data:`PARAMETERS`).

    ``values``: the typed values (:func:`parse_parameters`), defaults filled in from
    ``schema`` (default: the core table; the nodes pass the whole one, whose defaults they
    read too). Built once from them, for code that runs often (no string look-ups): the
    ``fleet`` (true parameters), the ``formation``, :class:`Timing`, :class:`Sensor`,
    :class:`Actuator`, and the :class:`Gains` of each scheme (:meth:`gains`, on first use).
    ``cfg['name']`` is ``cfg.values['name']``."""

    values: dict
    schema: dict | None = None
    fleet: Fleet = field(init=False)
    formation: Formation = field(init=False)
    timing: Timing = field(init=False)
    sensor: Sensor = field(init=False)
    actuator: Actuator = field(init=False)

    def __post_init__(self):
        v = self.values
        for name, p in (PARAMETERS if self.schema is None else self.schema).items():
            if name not in v and p.default is not None:
                v[name] = p.default
        for name in REQUIRED:
            if name not in v:
                raise ConfigError(name, None, f'required: {PARAMETERS[name].allowed()}')
        n = len(v['robots'])
        check_fleet_size(n, v['graph'], v.get('edges'), len(v['switching.headings']))
        self.fleet = fleet_from_values(v)
        edges = edges_for(v['graph'], n, v.get('edges'))
        if v['graph'] != 'explicit' and 'edges' in v:
            raise ConfigError('edges', v['edges'], "only with graph: 'explicit'")
        lap = laplacian(n, edges)
        ox, oy = shape_offsets(v['shape'], n, v['shape_size'], v.get('shape_height'),
                               v.get('offsets_x'), v.get('offsets_y'))
        self.formation = Formation(lap, ox, oy, edges)
        if v['plant_rate'] < v['control_rate']:
            raise ConfigError('plant_rate', v['plant_rate'],
                              f">= control_rate ({v['control_rate']:g} Hz)")
        if v['wheel_friction'] > 0 and v['driver.output'] == 'velocity':
            raise ConfigError('wheel_friction', v['wheel_friction'],
                              '0 with driver.output velocity (modelled for torque drivers)')
        initial = ('initial_x', 'initial_y', 'initial_yaw')
        for name in initial:
            if name in v:
                as_robot_array(name, v[name], n)
        missing = [name for name in initial if name not in v]
        if 0 < len(missing) < len(initial):
            raise ConfigError(missing[0], None, 'initial_x, initial_y and initial_yaw together')
        jitter = v.get('initial_jitter')
        if jitter is not None and (len(jitter) != 2 or 'initial_x' not in v):
            raise ConfigError('initial_jitter', jitter, 'two standard deviations [m, rad], '
                              'with initial_x, initial_y and initial_yaw')
        if len(set(v['switching.headings'])) < 2:
            raise ConfigError('switching.headings', v['switching.headings'],
                              'at least two distinct headings')
        self.timing = Timing.from_values(v)
        self.sensor = Sensor.from_values(v)
        self.actuator = Actuator.from_values(v)
        self._gains = {}
        self.estimates()  # validates estimated_* lengths
        self.gains()

    def __getitem__(self, name: str):
        return self.values[name]

    # -- derived views ----------------------------------------------------------------------
    @property
    def scheme(self) -> str:
        """The configured scheme."""
        return self.values['scheme']

    @property
    def control_period(self) -> float:
        """Control period [s]."""
        return self.timing.control_period

    @property
    def substeps(self) -> int:
        """RK4 sub-steps per control period: ceil(plant_rate / control_rate)."""
        return self.timing.substeps

    def estimates(self, uncertainty: float | None = None) -> Estimates:
        """Nominal parameters for ``uncertainty`` (default: the configured U):
        :func:`estimates_from_values`."""
        return estimates_from_values(self.fleet, self.values, uncertainty)

    def gains(self, scheme: str | None = None) -> Gains:
        """The :class:`Gains` of ``scheme`` (default: the configured scheme), built once."""
        scheme = scheme or self.scheme
        if scheme not in self._gains:
            self._gains[scheme] = self._build_gains(scheme)
        return self._gains[scheme]

    def _build_gains(self, scheme: str) -> Gains:
        if scheme not in SCHEMES:
            raise ConfigError('scheme', scheme, ', '.join(SCHEMES))
        v = self.values
        fam = 'time_varying' if scheme in TIME_VARYING else 'switching'
        kw = {name.rsplit('.', 1)[-1]: v[name] for name in _GAIN_PARAMETERS +
              tuple(f'{fam}.{k}' for k in ('k_s', 'b_s', 'k_p', 'k_d', 'phi_stop', 'stop_speed'))}
        predict = v['supervisor.pose_predict']
        kw.update(headings=tuple(v['switching.headings']), predict=v['zoh_compensation'],
                  final_heading=v.get('final_heading', float('nan')),
                  pose_predict=(v['velocity.source'] != 'differentiate' if predict == 'auto'
                                else predict == 'twist'))
        if not v['noise_allowance']:
            return Gains(**kw)
        # the stop and switching tests see measured poses: allow for the declared noise
        return widen_for_noise(Gains(**kw), self.formation.lap, self.sensor.position_noise,
                               self.sensor.yaw_noise, self.control_period)

    def initial_poses(self, seed: int | None = None):
        """Initial (x, y, yaw), each (N,): from the file, else drawn from ``seed``.

        Positions uniform in an ``initial_box`` square centred on the origin, yaw uniform in
        [-pi, pi). Given poses with ``initial_jitter`` [s_p, s_th]: each robot's x, y and yaw
        moved by normal errors of standard deviations s_p, s_p, s_th drawn from ``seed`` (a
        hand placement on marked start poses).
        """
        v = self.values
        rng = np.random.default_rng(v['seed'] if seed is None else seed)
        n = self.fleet.n
        if 'initial_x' in v:
            x, y, th = (np.array(v[k], float) for k in ('initial_x', 'initial_y', 'initial_yaw'))
            jitter = v.get('initial_jitter')
            if jitter is not None:
                x, y = x + rng.normal(0.0, jitter[0], n), y + rng.normal(0.0, jitter[0], n)
                th = th + rng.normal(0.0, jitter[1], n)
            return x, y, th
        half = v['initial_box'] / 2
        x = rng.uniform(-half, half, n)
        y = rng.uniform(-half, half, n)
        th = rng.uniform(-np.pi, np.pi, n)
        return x, y, th

    def with_overrides(self, **overrides) -> 'Config':
        """A new Config with some values replaced (validated like the file)."""
        vals = dict(self.values)
        vals.update(parse_parameters({k: val for k, val in overrides.items()
                                      if val is not None}, self.schema))
        return Config(vals, self.schema)


def load_config(path, node: str | None = None, schema: dict | None = None,
                **overrides) -> Config:
    """Load and validate a parameter file; ``overrides`` (non-None) replace file values.
    ``schema``: see :func:`parse_parameters` (default: the core table)."""
    raw = parse_parameters(load_yaml_parameters(path, node), schema)
    raw.update(parse_parameters({k: val for k, val in overrides.items() if val is not None},
                                schema))
    return Config(raw, schema)

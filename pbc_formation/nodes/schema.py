"""The nodes' own parameters (:data:`NODE_PARAMETERS`: inputs, fault timeouts, lock-step,
input validation, topic choices, scheduling) and, with the core's, :data:`FILE_PARAMETERS`:
what a parameter file may hold, checked by :func:`~pbc_formation.core.config.parse_parameters`
everywhere; their typed view :class:`NodeSettings`, built once per (re)configuration; what
each node declares. No rclpy here: the face imports this module for ``simulate``.
"""

from __future__ import annotations

from pbc_formation.core.config import PARAMETERS, Param, typed_view

__all__ = ['NODE_PARAMETERS', 'FILE_PARAMETERS', 'NodeSettings', 'INPUT_PARAMETERS',
           'SCENARIO_PARAMETERS', 'SIMULATOR_PARAMETERS', 'CONTROLLER_PARAMETERS',
           'DRIVER_PARAMETERS', 'SIMULATOR_LIVE']

_p = Param
NODE_PARAMETERS = {p.name: p for p in [
    _p('pose_input', 'str', 'array', 'controller input: array (mocap/poses) or per_robot '
       '(<robot>/pose, frames assembled by stamp)', choices=('array', 'per_robot'),
       read_only=True),
    _p('sync_tolerance', 'float', 1e-3, 'stamps within this tolerance form one frame', 's',
       0.0, 1.0),
    _p('diagnostics_rate', 'float', 10.0, 'rate of formation/diagnostics and '
       'formation/markers (frame-stamp time)', 'Hz', 0.0, 1000.0, lo_open=True),
    _p('lockstep', 'bool', False, 'simulator advances only when the commands of the last '
       'frame arrived (sim time, deterministic)'),
    _p('lockstep_timeout', 'float', 1.0, 'lock-step: advance anyway after this wall time',
       's', 0.0, 60.0, lo_open=True),
    _p('cmd_timeout', 'float', 0.05, 'simulator applies zero torque to a robot whose last '
       'command is older than this (sim time)', 's', 0.0, 10.0, lo_open=True),
    _p('driver.watchdog_periods', 'float', 2.0, 'zero torque once the last valid input is '
       'older than this many control periods (checked every period)', '', 0.5, 100.0),
    _p('mocap.topic_pattern', 'str', '{robot}/pose', 'per-robot pose topic (controller '
       'pose_input per_robot; simulator output); {robot} and {body} are replaced, e.g. '
       '/vrpn_mocap/{body}/pose', read_only=True),
    _p('mocap.bodies', 'str_list', None, 'mocap rigid-body name of each robot, for {body} '
       '(absent: the robot names)', read_only=True),
    _p('velocity.odom_sync', 'str', 'stamp', 'velocity.source plant: stamp (odometry '
       'stamped like the pose frame, as the simulator sends it) or latest (each robot\'s '
       'newest odometry, e.g. a base\'s wheel odometry; older than 0.1 s: frame skipped)',
       choices=('stamp', 'latest')),
    # input validation of the message callbacks (docs/nodes.md, Input validation)
    _p('input.frame_id', 'str', 'world', 'frame_id every pose input must carry (others are '
       'rejected)'),
    _p('input.max_position', 'float', 1000.0, 'poses with |x| or |y| above this are '
       'rejected', 'm', 0, lo_open=True),
    _p('input.max_speed', 'float', 50.0, 'odometry with |v| above this is rejected', 'm/s',
       0, lo_open=True),
    _p('input.max_yaw_rate', 'float', 100.0, 'odometry with |w| above this is rejected',
       'rad/s', 0, lo_open=True),
    _p('input.quaternion_tolerance', 'float', 0.01, 'orientations with | |q| - 1 | up to '
       'this are normalised, others rejected', '', 0.0, 0.5),
    _p('input.max_future', 'float', 1.0, 'pose/odometry stamps later than the node clock '
       'plus this are rejected', 's', 0, 3600.0, lo_open=True),
    # fleet-level topics (controller output, driver input; scale for large fleets)
    _p('torque_output', 'str', 'auto', 'controller: wheel torques on <robot>/wheel_torques '
       '(per_robot), formation/wheel_torques (fleet), both, or auto (per_robot up to 8 '
       'robots, fleet above)', choices=('auto', 'per_robot', 'fleet', 'both'),
       read_only=True),
    _p('torque_input', 'str', 'auto', 'driver: read wheel_torques (per_robot) or its entry of '
       'formation/wheel_torques (fleet); auto: as the controller\'s auto',
       choices=('auto', 'per_robot', 'fleet'), read_only=True),
    _p('velocity.topic', 'str', 'auto', 'controller, with velocity.source plant: the '
       'velocities from <robot>/odom (per_robot) or from the fleet\'s wheel speeds on '
       'formation/wheel_states (fleet, JointState, converted with wheel_radius and '
       'half_track); auto: per_robot up to 8 robots, fleet above (as torque_output)',
       choices=('auto', 'per_robot', 'fleet'), read_only=True),
    # faults (docs/nodes.md: Faults and safe stop)
    _p('pose_timeout', 'float', 0.05, 'controller: zero torque and stale_input in '
       'formation/diagnostics once no new pose frame came for this long (node clock)', 's',
       0.0, 10.0, lo_open=True),
    _p('driver_timeout', 'float', 0.5, 'controller: a driver whose driver_status heartbeat '
       '(10 Hz) is older than this is missing; the fleet is held at rest', 's', 0.0, 60.0,
       lo_open=True),
    # scheduling of the controller process (pbc_formation.nodes.realtime): the stalls of a
    # 240 Hz Python loop on a busy machine are scheduling and garbage collection
    _p('realtime.priority', 'int', 0, 'controller: SCHED_FIFO priority of the controller '
       'process\'s threads at start-up (0: normal scheduling; needs CAP_SYS_NICE or an '
       'rtprio limit, else a warning and normal scheduling; children do not inherit it)',
       '', 0, 99, read_only=True),
    _p('realtime.gc', 'str', 'freeze', 'controller: Python garbage collection; freeze: '
       'gc.freeze() after start-up (the start-up heap is never traversed again); frame: '
       'also automatic collection off, the young generation collected right after a '
       "frame's torques are published (and by the fault check while no frame comes); "
       'auto: Python\'s default', choices=('freeze', 'frame', 'auto'), read_only=True),
]}
FILE_PARAMETERS = {**PARAMETERS, **NODE_PARAMETERS}


NodeSettings = typed_view(
    'NodeSettings', NODE_PARAMETERS, [n for n in NODE_PARAMETERS if not n.startswith('input.')],
    strip=('driver.',), module=__name__, doc='The node-only values, typed (see '
    ':data:`NODE_PARAMETERS`; dots become underscores, ``driver.watchdog_periods`` is '
    '``watchdog_periods``).')
INPUT_PARAMETERS = tuple(n for n in NODE_PARAMETERS if n.startswith('input.'))
# the scenario every process of the suite shares (the controller and the simulator declare
# it); the simulated world's faults and drivers apart
_WORLD = ('mocap.latency', 'mocap.drop_rate', 'mocap.jitter', 'brake.damping')
SCENARIO_PARAMETERS = tuple(n for n in PARAMETERS if n not in _WORLD and
                            not n.startswith(('driver.', 'base.'))) + \
    ('mocap.topic_pattern', 'mocap.bodies', 'velocity.odom_sync')
SIMULATOR_PARAMETERS = SCENARIO_PARAMETERS + (
    'mocap.latency', 'mocap.drop_rate', 'lockstep', 'lockstep_timeout', 'cmd_timeout',
    'driver.output', 'base.bandwidth', 'base.torque_limit', 'mocap.jitter', 'brake.damping')
SIMULATOR_LIVE = frozenset({'mocap.position_noise', 'mocap.yaw_noise', 'cmd_timeout',
                            'lockstep_timeout', 'brake.damping'})   # applied at once
CONTROLLER_PARAMETERS = SCENARIO_PARAMETERS + (
    'pose_input', 'sync_tolerance', 'diagnostics_rate', 'torque_output', 'velocity.topic') + \
    INPUT_PARAMETERS + ('pose_timeout', 'driver_timeout', 'realtime.priority', 'realtime.gc')
# the driver: its motor model; velocity mode (issue 7): the limits and the nominal model
DRIVER_PARAMETERS = (
    'robots', 'gear_ratio', 'control_rate', 'wheel_torque_limit', 'driver.torque_constant',
    'driver.current_limit', 'driver.torque_limit', 'driver.watchdog_periods', 'torque_input',
    'driver.output', 'driver.max_speed', 'driver.max_yaw_rate', 'driver.max_accel',
    'driver.max_yaw_accel', 'mass', 'inertia', 'com_offset', 'wheel_radius', 'half_track',
    'uncertainty', 'uncertainty_scope', 'estimated_mass', 'estimated_inertia',
    'estimated_theta')

"""The topic contract of the node suite: relative names, message types and QoS.

The table of topics (types, QoS, rates, who publishes and who reads) is in docs/nodes.md,
Topics. All names are relative, so the whole suite runs under a namespace
(``-r __ns:=/fleet``); per-robot names are ``<robot>/<topic>`` for the simulator and
controller and plain ``<topic>`` for a driver (which lives in ``<suite ns>/<robot>``). Which
torque and velocity topics are used, per robot or the fleet's one message: :func:`torque_mode`.
The reliable mocap/command topics keep lock-step runs lossless; the per-robot pose topics use
the sensor-data profile that ROS 2 mocap drivers use (best effort, depth 5). ``driver_status``
is the drivers' heartbeat (why not DDS liveliness: docs/nodes.md, Faults and safe stop).
"""

from __future__ import annotations

from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy,
                       qos_profile_sensor_data)

__all__ = ['POSE', 'POSE_ARRAY', 'ODOM', 'CLOCK', 'SIM_ENERGY', 'WHEEL_CMD', 'WHEEL_TORQUES',
           'FLEET_TORQUES', 'WHEEL_STATES', 'PER_ROBOT_TORQUES_MAX', 'torque_mode',
           'suite_topic', 'ENERGY',
           'THETA_HAT', 'DIAGNOSTICS', 'MARKERS', 'ESTOP', 'RELIABLE', 'SENSOR', 'LATCHED',
           'robot_topic', 'CMD_VEL', 'QUIET_PUB', 'QUIET_SUB', 'quiet_publisher', 'RawPublisher',
           'FastPublishers', 'DRIVER_STATUS', 'HEARTBEAT', 'HEARTBEAT_PERIOD_S',
           'COMMAND_TOPICS', 'is_command_topic', 'VIEWER_NODES', 'type_name', 'tap_publisher']

POSE = 'pose'
POSE_ARRAY = 'mocap/poses'
ODOM = 'odom'
CLOCK = '/clock'
SIM_ENERGY = 'sim/energy'
WHEEL_CMD = 'wheel_cmd'
WHEEL_TORQUES = 'wheel_torques'
CMD_VEL = 'cmd_vel'     # a velocity base's input, geometry_msgs/TwistStamped (issue 7)
FLEET_TORQUES = 'formation/wheel_torques'
WHEEL_STATES = 'formation/wheel_states'
ENERGY = 'formation/energy'
THETA_HAT = 'formation/theta_hat'
DIAGNOSTICS = 'formation/diagnostics'
MARKERS = 'formation/markers'
ESTOP = 'formation/estop'
DRIVER_STATUS = 'driver_status'

#: The topics that act on robots or on the safety chain: what a driver, the simulator's plant
#: or the controller's wheel-speed input takes as a command or state (torques, wheel
#: commands, wheel states, the e-stop) and the drivers' heartbeat (a replayed one would hide a
#: dead driver). ``replay`` leaves them out unless asked (``--include-commands``); a test
#: checks that every topic a driver subscribes to is here.
COMMAND_TOPICS = (WHEEL_CMD, WHEEL_TORQUES, FLEET_TORQUES, WHEEL_STATES, ESTOP, DRIVER_STATUS)

#: Node names of the suite's viewers (the Foxglove bridge, a recorder's reader, ``status``)
#: and of the ROS tools doing the same jobs: readers that no control step waits for. A real-time
#: simulator sends an output that only these read after the frame's commands came back
#: (nodes/simulator.py); any other reader gets it with the frame.
VIEWER_NODES = frozenset({'foxglove_bridge', 'recorder', 'recorder_take', 'status',
                          'rosbag2_recorder'})

RELIABLE = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)
SENSOR = qos_profile_sensor_data
LATCHED = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                     reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
HEARTBEAT_PERIOD_S = 0.1    # drivers' driver_status period (node clock)
HEARTBEAT = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                       reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.VOLATILE)

# Links inside the suite (both ends are ours, QoS fixed above) are created without rclpy's
# default QoS-event handlers: each handler is one more waitable that the single-threaded
# executor scans on every wait, ~100 of them for 4 robots. The inputs from outside (mocap,
# odometry, e-stop) keep them, so an incompatible QoS offer is still reported.
QUIET_PUB = {'event_callbacks': PublisherEventCallbacks(use_default_callbacks=False)}
QUIET_SUB = {'event_callbacks': SubscriptionEventCallbacks(use_default_callbacks=False)}


def quiet_publisher(node, msg_type, name: str, qos=RELIABLE):
    """``node``'s publisher of a link inside the suite: ``qos``, no QoS-event handlers."""
    return node.create_publisher(msg_type, name, qos, **QUIET_PUB)


class RawPublisher:
    """The per-frame publish path of an rclpy ``Publisher``: ``publish(raw)`` of CDR bytes and
    ``subscription_count()``, bound to the publisher's C handle.

    ``Publisher.publish`` enters the handle as a context manager and runs ``isinstance``
    against the message metaclass on every call (~5 us of 15 us per publish here, 2-3 us of
    a subscription count); per frame the suite publishes 10-15 messages. Use only from the
    node's own callbacks (one executor thread) with bytes of the publisher's type; after the
    publisher is destroyed a call raises ``RCLError`` (no crash).
    """

    __slots__ = ('publisher', 'publish', 'subscription_count')

    def __init__(self, publisher):
        self.publisher = publisher
        handle = getattr(publisher, 'handle', None)
        tap = None if handle is None else vars(publisher).get('tap')
        if handle is None:      # not an rclpy Publisher (a test's stand-in): its own methods
            self.publish = publisher.publish
            self.subscription_count = publisher.get_subscription_count
        elif tap is not None:   # (publish, count) of a tap: tap_publisher
            self.publish, self.subscription_count = tap
        else:
            self.publish = handle.publish_raw
            self.subscription_count = handle.get_subscription_count


def type_name(cls) -> str:
    """'pkg/msg/Type' of a generated rclpy message class."""
    return f'{cls.__module__.split(".")[0]}/msg/{cls.__name__}'


def tap_publisher(pub, publish_raw, subscription_count) -> None:
    """Route an rclpy publisher through ``publish_raw(cdr_bytes)`` (an in-process recorder's
    or viewer feed's tap, which forwards to DDS itself): its ``publish`` serializes a
    message once, and its ``tap`` attribute (``publish_raw``, ``subscription_count``) is
    what :class:`RawPublisher` takes, so nodes that publish only while someone listens
    count the tap as a listener."""
    from rclpy.serialization import serialize_message

    def publish(msg) -> None:
        publish_raw(msg if msg.__class__ is bytes else serialize_message(msg))

    pub.publish = publish
    pub.tap = (publish_raw, subscription_count)


class FastPublishers:
    """The :class:`RawPublisher` of a node's publisher attribute (or list of them), by
    attribute name, rebuilt when the attribute is replaced (tests swap publishers for
    recorders); ``None`` stays ``None``. One dict lookup and identity test per use."""

    def __init__(self, owner):
        self._owner = owner
        self._cache = {}

    def reset(self) -> None:
        """Forget every RawPublisher (a publisher tapped after the node published)."""
        self._cache = {}

    def __call__(self, name: str):
        pub = getattr(self._owner, name)
        hit = self._cache.get(name)
        if hit is None or hit[0] is not pub:
            if pub is None:
                raw = None
            elif isinstance(pub, (list, tuple)):
                raw = [RawPublisher(p) for p in pub]
            else:
                raw = RawPublisher(pub)
            hit = self._cache[name] = (pub, raw)
        return hit[1]


def robot_topic(robot: str, topic: str) -> str:
    """Relative per-robot name ``<robot>/<topic>``."""
    return f'{robot}/{topic}'


def suite_topic(node_namespace: str, topic: str) -> str:
    """Absolute name of the suite topic ``topic`` for a node in ``<suite ns>/<robot>``: the
    relative name resolved in the suite namespace (the parent of the node's namespace): one
    e-stop topic (``<suite ns>/formation/estop``) reaches every robot of the suite."""
    parent = node_namespace.rstrip('/').rsplit('/', 1)[0]
    return f'{parent}/{topic}' if parent else f'/{topic}'


# ``auto``: per-robot torque topics up to this many robots, the fleet topic above: per-robot
# topics cost the controller ~0.035 ms of CPU per robot per cycle, the fleet message a flat
# ~0.6 ms (bench_nodes; docs/nodes.md, Large fleets, and docs/performance.md); the controller
# warns when per-robot topics are asked for more than this many robots.
PER_ROBOT_TORQUES_MAX = 8


def torque_mode(setting: str, n_robots: int) -> tuple[bool, bool]:
    """(per_robot, fleet): which torque topics ``torque_output`` / ``torque_input`` =
    ``setting`` (auto, per_robot, fleet, both) means for a fleet of ``n_robots``."""
    if setting == 'auto':
        setting = 'per_robot' if n_robots <= PER_ROBOT_TORQUES_MAX else 'fleet'
    return setting in ('per_robot', 'both'), setting in ('fleet', 'both')


def is_command_topic(name: str) -> bool:
    """True if the (relative or absolute, possibly namespaced) topic ``name`` is one of
    :data:`COMMAND_TOPICS`: equal to it or ending in ``/<it>``."""
    name = name.strip('/')
    return any(name == t or name.endswith('/' + t) for t in COMMAND_TOPICS)

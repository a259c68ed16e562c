"""The topic contract of the node suite: relative names, message types and QoS.

All names are relative, so the whole suite runs under a namespace (``-r __ns:=/fleet``);
per-robot names are ``<robot>/<topic>`` for the simulator and controller (which live in the
suite namespace) and plain ``<topic>`` for a driver (which lives in ``<suite ns>/<robot>``).

==========================  ==================================  =================  =========
topic                       type                                QoS                rate
==========================  ==================================  =================  =========
``<robot>/pose``            geometry_msgs/PoseStamped           sensor data        mocap
``mocap/poses``             geometry_msgs/PoseArray             reliable, 10       mocap
``<robot>/odom``            nav_msgs/Odometry                   reliable, 10       mocap
``/clock``                  rosgraph_msgs/Clock                 reliable, 10       mocap
``sim/energy``              std_msgs/Float64MultiArray          reliable, 10       mocap
``<robot>/wheel_cmd``       sensor_msgs/JointState              reliable, 10       control
``<robot>/wheel_torques``   sensor_msgs/JointState              reliable, 10       control
``formation/energy``        std_msgs/Float64MultiArray          reliable, 10       control
``formation/theta_hat``     std_msgs/Float64MultiArray          reliable, 10       control
``formation/diagnostics``   diagnostic_msgs/DiagnosticArray     reliable, 10       10 Hz
``formation/markers``       visualization_msgs/MarkerArray      reliable, 10       10 Hz
``formation/estop``         std_msgs/Bool                       reliable, 1, TL    on event
``<robot>/driver_status``   diagnostic_msgs/DiagnosticArray     reliable, 1        10 Hz
==========================  ==================================  =================  =========

(TL: transient local, so a driver that starts after the e-stop was pressed still sees it.)
``driver_status`` is the drivers' heartbeat: the controller learns within ``driver_timeout``
that a driver process died, where the graph (the DDS participant lease) takes 20 s. DDS
liveliness QoS would do it without messages across processes, but Fast DDS does not assert
it for a reader in the same participant (in-process bring-up): alive_count drops to 0 after
one lease and stays there.
The reliable mocap/command topics keep lock-step runs lossless; the per-robot pose topics use
the sensor-data profile that ROS 2 mocap drivers use (best effort, depth 5).
"""

from __future__ import annotations

from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy,
                       qos_profile_sensor_data)

__all__ = ['POSE', 'POSE_ARRAY', 'ODOM', 'CLOCK', 'SIM_ENERGY', 'WHEEL_CMD', 'WHEEL_TORQUES',
           'ENERGY', 'THETA_HAT', 'DIAGNOSTICS', 'MARKERS', 'ESTOP', 'RELIABLE', 'SENSOR',
           'LATCHED', 'robot_topic', 'estop_topic', 'QUIET_PUB', 'QUIET_SUB', 'DRIVER_STATUS',
           'HEARTBEAT', 'HEARTBEAT_PERIOD_S']

POSE = 'pose'
POSE_ARRAY = 'mocap/poses'
ODOM = 'odom'
CLOCK = '/clock'
SIM_ENERGY = 'sim/energy'
WHEEL_CMD = 'wheel_cmd'
WHEEL_TORQUES = 'wheel_torques'
ENERGY = 'formation/energy'
THETA_HAT = 'formation/theta_hat'
DIAGNOSTICS = 'formation/diagnostics'
MARKERS = 'formation/markers'
ESTOP = 'formation/estop'
DRIVER_STATUS = 'driver_status'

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


def robot_topic(robot: str, topic: str) -> str:
    """Relative per-robot name ``<robot>/<topic>``."""
    return f'{robot}/{topic}'


def estop_topic(node_namespace: str) -> str:
    """Absolute e-stop name for a driver in ``<suite ns>/<robot>``: ``<suite ns>/formation/estop``.

    The relative name ``formation/estop`` resolved in the suite namespace (the parent of the
    driver's namespace), so one e-stop topic reaches every robot of the suite.
    """
    parent = node_namespace.rstrip('/').rsplit('/', 1)[0]
    return f'{parent}/{ESTOP}' if parent else f'/{ESTOP}'

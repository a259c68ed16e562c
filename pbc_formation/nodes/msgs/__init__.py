"""The one conversion layer between ROS 2 messages and numpy arrays or floats.

Every node converts through this package; nothing else in :mod:`pbc_formation.nodes` builds
or reads message fields by hand. Conventions (REP 103 / REP 105):

* poses are planar: position (x, y) [m] with z = 0, orientation a yaw-only quaternion
  (x = y = 0, z = sin(th/2), w = cos(th/2)); reading takes the yaw of any quaternion;
* time stamps are integer nanoseconds (``builtin_interfaces/Time`` <-> ``int``);
* wheel commands are ``sensor_msgs/JointState`` with ``name = ['left_wheel', 'right_wheel']``
  and ``effort = [tau_L, tau_R]`` [N m]; reading looks the wheels up by name;
* labelled vectors are ``std_msgs/Float64MultiArray`` with one layout dimension whose label
  is the comma-joined field names (``'V,kappa_s,phi,dissipated'``).

One API per message: a per-frame topic has a codec (``encode`` -> CDR bytes, ``decode`` of
bytes -> stamp and values, validated); beside it the reference functions on rclpy messages
(``*_msg`` builds, the reader validates). A codec is the reference's fast path: its bytes
are rclpy's serialization (test/test_interop.py), and any message that is not of its exact
layout is deserialized and read by the reference. Files:

* :mod:`.limits`: :class:`~.limits.MessageError`, :class:`~.limits.InputLimits` (the
  ``input.*`` parameters), the checked stamp, pose, twist and finite values;
* :mod:`.fields`: stamps and planar poses in headers and messages, ``rosgraph_msgs/Clock``;
* :mod:`.cdr`: :class:`~.cdr.CdrLayout`, the fixed CDR layout the codecs patch and read;
* :mod:`.poses`, :mod:`.odometry`, :mod:`.wheels`, :mod:`.arrays`: per message (PoseArray and
  PoseStamped; Odometry and TwistStamped; JointState of one robot or the fleet;
  Float64MultiArray);
* :mod:`.display`: diagnostics and RViz markers (rclpy messages, no fast path).

Readers raise :class:`~.limits.MessageError` (a :class:`~pbc_formation.PbcError`) for a
message that cannot be used; the nodes count those as rejected inputs.
"""

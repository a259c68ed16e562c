"""The one conversion layer between ROS 2 messages and numpy arrays or floats.

Every node converts through this package; nothing else in :mod:`pbc_formation.nodes` builds
or reads message fields by hand. Conventions (REP 103 / REP 105): poses are planar, (x, y)
[m] with z = 0 and a yaw-only quaternion (reading takes the yaw of any quaternion); stamps
are integer nanoseconds; wheel commands are ``sensor_msgs/JointState`` ``effort`` looked up
by joint name; labelled vectors are ``std_msgs/Float64MultiArray`` whose one dimension is
labelled with the comma-joined field names (``'V,kappa_s,phi,dissipated'``).

One API per message: a per-frame topic has a codec (``encode`` -> CDR bytes, ``decode`` of
bytes -> stamp and values, validated) beside its rclpy-message builder (``*_msg``, the
codec's template). The codec is the fast path: its bytes are rclpy's serialization
(test/test_interop.py), and a message not of its exact layout is deserialized and read from
the message (joint names looked up by name). Decoders raise :class:`~.limits.MessageError`
for a message that cannot be used; the nodes count those as rejected inputs. Files:
:mod:`.limits` (errors, ``input.*`` limits, checked values), :mod:`.fields` (stamps, planar
poses, Clock), :mod:`.cdr` (the fixed CDR layout), per message :mod:`.poses`,
:mod:`.odometry`, :mod:`.wheels`, :mod:`.arrays`, and :mod:`.display` (diagnostics as CDR
bytes, markers: builder and codec).
"""

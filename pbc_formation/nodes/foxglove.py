"""Foxglove WebSocket server of the suite: ``pbc-formation run --foxglove`` and ``bridge``.

``pbc-formation run ... --foxglove [HOST:]PORT`` serves the running suite;
``pbc-formation bridge [--foxglove [HOST:]PORT] [--topics TOPIC ...] [--duration S]`` serves a
suite running in other processes. Both are one :class:`FoxgloveBridge` node on the
``foxglove-sdk`` server (Foxglove WebSocket protocol, subprotocol ``foxglove.sdk.v1``).

State: one Foxglove channel per suite topic found in the ROS graph (a topic with a publisher
and one type: the recorder's suite topics, ``formation/wheel_states`` and every
``driver_status`` (:func:`served_topics`), or the ``topics`` given),
advertised with the topic's fully qualified name, encoding ``cdr`` and its ROS 2 message
definition (schema encoding ``ros2msg``, the text rosbag2 embeds in a bag:
:func:`pbc_formation.bag.schema.message_definition`); one raw DDS subscription per channel
that a client subscribed to (``raw=True``: the CDR bytes the publisher sent go to the client
undecoded; none while no client listens, so the controller's listener-only outputs stay off),
except for ``run --foxglove``'s own topics, which its process sends at the publishers
(:class:`Feed`: no DDS reader in the bridge); one rclpy parameter client per ``controller``
and ``driver`` node of the graph.

Parameters capability: a client lists (empty name list), reads and sets the parameters of
those nodes, named ``<node's fully qualified name>.<parameter>`` (``/controller.
time_varying.gamma``, ``/robot1/driver.driver.torque_limit``), over the nodes' standard
``rcl_interfaces`` services: a set is the node's own ``set_parameters``, run on the node's
executor between its callbacks, so it passes the node's validation (the YAML file's checks and
the on-set callback); a refusal is a status message (level error) with the node's one-line
reason, and the reply carries the value still in force.

Binds 127.0.0.1 unless an address is given (``0.0.0.0``: every interface; anyone who reaches
the port reads every topic and sets gains, the protocol has no authentication).
"""

from __future__ import annotations

import json
import os
import socket
import struct
import sys
import threading
import time

from rclpy.node import Node
from rclpy.parameter import Parameter, parameter_value_to_python
from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

from pbc_formation import FOXGLOVE_PORT, LOCALHOST, PbcError, parse_address
from pbc_formation.nodes.param import remote_parameters, SERVICE_TIMEOUT_S, wait_future
from pbc_formation.nodes.parameters import close_ros

__all__ = ['FoxgloveBridge', 'BridgeProcess', 'Feed', 'parse_address', 'serve',
           'DEFAULT_HOST', 'DEFAULT_PORT', 'PARAMETER_NODES', 'SUBPROTOCOL']

DEFAULT_HOST = LOCALHOST
DEFAULT_PORT = FOXGLOVE_PORT
PARAMETER_NODES = ('controller', 'driver')
SUBPROTOCOL = 'foxglove.sdk.v1'
MESSAGE_ENCODING = 'cdr'
SCHEMA_ENCODING = 'ros2msg'
QUEUE_DEPTH = 10             # of each forwarding subscription: a live view keeps the newest
BRIDGE_NICE = 10             # run --foxglove: the bridge process's nice value
# run --foxglove: the run's pid; the bridge ends when its parent is gone (even SIGKILL-ed)
PARENT_ENV = 'PBC_FORMATION_FOXGLOVE_PARENT'
# run --foxglove: the bridge's end (file descriptor) of the feed socket (:class:`Feed`)
FEED_ENV = 'PBC_FORMATION_FOXGLOVE_FEED'
FEED_DATAGRAM = 60_000       # bytes: a frame's batch is cut into datagrams of about this size
FEED_RECEIVE = 1 << 20       # the largest datagram the bridge takes (larger: never sent)
FEED_MAX_BATCH = 2_000       # messages queued before a batch goes without waiting for a frame
_RECORD = struct.Struct('<HI')   # a fed message: channel id, length; then the CDR bytes
_PAD = (b'', b'\0\0\0', b'\0\0', b'\0')   # by length % 4


def served_topics():
    """(name suffix, type) of the topics served by default: the recorded suite topics plus
    the fleet's wheel speeds and the drivers' heartbeats (live state, not recorded)."""
    from pbc_formation.nodes.recorder import SUITE_TOPICS
    return SUITE_TOPICS + (('/formation/wheel_states', 'sensor_msgs/msg/JointState'),
                           ('/driver_status', 'diagnostic_msgs/msg/DiagnosticArray'))


class FoxgloveError(PbcError):
    """The server cannot start (address, port) or the SDK is missing."""


def url(host: str, port: int) -> str:
    """``ws://host:port`` (IPv6 in brackets)."""
    return f'ws://[{host}]:{port}' if ':' in host else f'ws://{host}:{port}'


def _to_foxglove(foxglove, name: str, msg):
    """A Foxglove parameter from an rcl_interfaces ParameterValue (floats keep their type)."""
    from rcl_interfaces.msg import ParameterType as T
    kind = msg.type
    if kind == T.PARAMETER_NOT_SET:
        return foxglove.Parameter(name)
    value = parameter_value_to_python(msg)
    if kind == T.PARAMETER_DOUBLE:
        return foxglove.Parameter(name, value=float(value),
                                  type=foxglove.ParameterType.Float64)
    if kind == T.PARAMETER_DOUBLE_ARRAY:
        return foxglove.Parameter(name, value=[float(v) for v in value],
                                  type=foxglove.ParameterType.Float64Array)
    if kind == T.PARAMETER_BYTE_ARRAY:
        return foxglove.Parameter(name, value=bytes(value),
                                  type=foxglove.ParameterType.ByteArray)
    if isinstance(value, (list, tuple)) or hasattr(value, 'tolist'):
        value = list(value)
    return foxglove.Parameter(name, value=value)


def _to_ros(name: str, value) -> Parameter:
    """An rclpy Parameter from a Foxglove value; the node's checks judge it (an int for a
    float parameter is converted there, as in files). TypeError: no ROS type holds it."""
    if value is None:
        return Parameter(name, Parameter.Type.NOT_SET)
    if isinstance(value, list) and value and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in value) and \
            any(isinstance(v, float) for v in value):
        value = [float(v) for v in value]      # [1, 2.5] from JSON: a float array
    return Parameter(name, value=value)


class _Listener:
    """The foxglove-sdk ServerListener (its callbacks run on the SDK's threads)."""

    def __init__(self, bridge):
        self.bridge = bridge

    def on_subscribe(self, client, channel):
        self.bridge._client_subscribed(channel.topic, +1)

    def on_unsubscribe(self, client, channel):
        self.bridge._client_subscribed(channel.topic, -1)

    def on_get_parameters(self, client, param_names, request_id=None):
        return self.bridge.get_parameters(list(param_names))

    def on_set_parameters(self, client, parameters, request_id=None):
        return self.bridge.set_parameters(list(parameters))


class FoxgloveBridge(Node):
    """See the module docstring. ``topics``: names to serve (relative ones resolve in the
    node's namespace; None: every suite topic); ``**kwargs`` go to :class:`rclpy.node.Node`.
    The server listens once the constructor returns (:attr:`port`); :meth:`close` stops it.
    """

    def __init__(self, *, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, topics=None,
                 node_name: str = 'foxglove_bridge', discovery_period: float = 0.5,
                 parameter_nodes=PARAMETER_NODES, feed: socket.socket | None = None,
                 **kwargs):
        try:
            import foxglove
            from foxglove.websocket import Capability
        except ImportError:
            raise FoxgloveError('--foxglove: the foxglove-sdk package is not installed '
                                '(pip install -r requirements.txt)') from None
        super().__init__(node_name, **kwargs)
        self._fg = foxglove
        self._wanted = {self.resolve_topic_name(t) for t in topics} if topics else None
        self._parameter_nodes = tuple(parameter_nodes)
        self._lock = threading.Lock()
        self._channels = {}           # topic -> foxglove Channel
        self._types = {}              # topic -> ROS type
        self._listeners = {}          # topic -> number of client subscriptions
        self._subs = {}               # topic -> raw rclpy subscription
        self._dirty = False
        self._param_clients = {}      # node fully qualified name -> AsyncParameterClient
        self._closed = False
        self._feed = feed             # run --foxglove: the parent's messages (Feed)
        self._fed = {}                # topic -> channel id of the feed
        self._fed_ids = {}            # channel id -> topic
        self._fed_wanted = None       # the channel ids last asked of the parent
        self._fg_context = foxglove.Context()
        self.host = host
        try:
            self.server = foxglove.start_server(
                name='pbc_formation', host=host, port=int(port),
                capabilities=[Capability.Parameters], server_listener=_Listener(self),
                supported_encodings=[MESSAGE_ENCODING], context=self._fg_context)
        except Exception as exc:  # noqa: BLE001 -- the SDK's bind errors: one line
            super().destroy_node()
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise FoxgloveError(f'--foxglove {host}:{port}: cannot listen ({first})') from None
        self.port = int(self.server.port)
        self.url = url(host, self.port)
        # the parameter clients on a node and executor thread of their own: their answers
        # never queue behind thousands of forwarded messages
        from pbc_formation.nodes.bringup import make_executor
        self._param_node = Node(f'{node_name}_parameters', context=self.context)
        self._param_executor = make_executor('single', self.context)
        self._param_executor.add_node(self._param_node)
        self._param_thread = threading.Thread(target=self._spin_parameters, daemon=True,
                                              name='foxglove-parameters')
        self._param_thread.start()
        if feed is not None:
            self._feed_thread = threading.Thread(target=self._take_feed, daemon=True,
                                                 name='foxglove-feed')
            self._feed_thread.start()
        self._discover()
        self._discovery_timer = self.create_timer(float(discovery_period), self._discover)
        self._sync_timer = self.create_timer(0.05, self._sync_subscriptions)

    # -- topics ------------------------------------------------------------------------------

    @property
    def advertised(self) -> dict:
        """{topic: ROS type} of the channels advertised so far."""
        with self._lock:
            return dict(self._types)

    def _discover(self) -> None:
        """New suite topics (with a publisher) become channels; new nodes get clients."""
        from pbc_formation.bag.schema import message_definition
        from pbc_formation.nodes.recorder import is_suite_topic
        if self._closed:
            return
        table = served_topics()
        for name, types in self.get_topic_names_and_types():
            if name in self._channels or len(types) != 1:
                continue
            msgtype = types[0]
            if not (name in self._wanted if self._wanted is not None else
                    is_suite_topic(name, msgtype, table)):
                continue
            if not self.get_publishers_info_by_topic(name):
                continue
            try:
                text = message_definition(msgtype)
            except PbcError as exc:
                self.get_logger().warning(f'{name}: not served ({exc})',
                                          throttle_duration_sec=10.0)
                continue
            schema = self._fg.Schema(name=msgtype, encoding=SCHEMA_ENCODING,
                                     data=text.encode())
            channel = self._fg.Channel(name, schema=schema, message_encoding=MESSAGE_ENCODING,
                                       context=self._fg_context)
            with self._lock:
                self._channels[name] = channel
                self._types[name] = msgtype
        self._discover_nodes()

    def _client_subscribed(self, topic: str, delta: int) -> None:
        with self._lock:
            self._listeners[topic] = max(0, self._listeners.get(topic, 0) + delta)
            self._dirty = True

    def _sync_subscriptions(self) -> None:
        """Subscribe to the topics clients listen to, drop the others (executor thread)."""
        from pbc_formation.bag.schema import message_class
        from pbc_formation.nodes.recorder import subscription_qos
        if not self._dirty or self._closed:
            return
        with self._lock:
            self._dirty = False
            wanted = {t for t, n in self._listeners.items() if n > 0 and t in self._channels}
            fed = {t for t in wanted if t in self._fed}
            wanted -= fed
            ids = sorted(self._fed[t] for t in fed)
        if self._feed is not None and ids != self._fed_wanted:
            try:        # the parent sends what a client listens to, at its publishers
                self._feed.send(b'W' + json.dumps(ids).encode())
                self._fed_wanted = ids
            except OSError:
                pass    # the parent is gone: the bridge ends with it
        for topic in list(self._subs):
            if topic not in wanted:
                self.destroy_subscription(self._subs.pop(topic))
        for topic in wanted - set(self._subs):
            offered = [p.qos_profile for p in self.get_publishers_info_by_topic(topic)]
            qos = subscription_qos(offered, QUEUE_DEPTH)
            if qos.durability != DurabilityPolicy.TRANSIENT_LOCAL:
                # a viewer: best effort, so the publishers (the control loop) never wait
                # on it or resend to it; a latched topic (e-stop) stays reliable
                qos.reliability = ReliabilityPolicy.BEST_EFFORT
            log = self._channels[topic].log

            def forward(data: bytes, log=log):
                log(data)

            self._subs[topic] = self.create_subscription(
                message_class(self._types[topic]), topic, forward, qos, raw=True)

    def _take_feed(self) -> None:
        """The feed's thread: the parent's channel ids (``T``) and batches of messages
        (``D``: id, length, CDR bytes each), logged to the channels (no DDS hop)."""
        feed, record = self._feed, _RECORD
        while not self._closed:
            try:
                data = feed.recv(FEED_RECEIVE)
            except OSError:
                return
            if not data:
                return          # the parent closed its end
            kind, body = data[:1], memoryview(data)[1:]
            if kind == b'T':
                ids = json.loads(bytes(body))
                with self._lock:
                    self._fed.update(ids)
                    self._fed_ids.update({cid: topic for topic, cid in ids.items()})
                    self._dirty = True
                continue
            if kind != b'D':
                continue
            with self._lock:
                logs = {cid: self._channels[t].log for cid, t in self._fed_ids.items()
                        if t in self._channels}
            at, end = 0, len(body)
            while at + record.size <= end:
                cid, n = record.unpack_from(body, at)
                at += record.size
                log = logs.get(cid)
                if log is not None:     # zero-padded to 4 bytes, as DDS delivers it between
                    log(bytes(body[at:at + n]) + _PAD[n % 4])    # processes (same bytes)
                at += n

    # -- parameters --------------------------------------------------------------------------

    def _discover_nodes(self) -> None:
        from rclpy.parameter_client import AsyncParameterClient
        for name, namespace in self.get_node_names_and_namespaces():
            if name not in self._parameter_nodes:
                continue
            fqn = f'{namespace.rstrip("/")}/{name}'
            if fqn not in self._param_clients:
                client = AsyncParameterClient(self._param_node, fqn)
                with self._lock:
                    self._param_clients[fqn] = client

    def _spin_parameters(self) -> None:
        while not self._closed and self.context.ok():
            try:
                self._param_executor.spin_once(timeout_sec=0.1)
            except Exception:  # noqa: BLE001 -- the context shut down under us
                if self._closed or not self.context.ok():
                    return
                raise

    def parameter_nodes(self) -> list[str]:
        """Fully qualified names of the nodes whose parameters are served."""
        with self._lock:
            return sorted(self._param_clients)

    def _client(self, node: str):
        with self._lock:
            return self._param_clients.get(node)

    def _split(self, names) -> dict:
        """{node: [parameter, ...]} of Foxglove names ``<node>.<parameter>`` (node names
        have no dots); empty ``names``: every parameter of every node."""
        out = {}
        if not names:
            for node in self.parameter_nodes():
                client = self._client(node)
                # a node just discovered: its services may match a moment later
                if client is None or not client.wait_for_services(timeout_sec=2.0):
                    continue
                res = wait_future(client.list_parameters())
                if res is not None:
                    out[node] = sorted(res.result.names)
            return out
        for full in names:
            node, sep, param = full.partition('.')
            if sep and param:
                out.setdefault(node, []).append(param)
        return out

    def get_parameters(self, names) -> list:
        """Foxglove parameters of ``names`` (empty: all), read over the services (SDK
        thread; blocks up to the service timeout per node)."""
        out = []
        for node, params in self._split(names).items():
            client = self._client(node)
            if client is None or not params:
                continue
            values = remote_parameters(client, params)
            if values is None:
                continue
            for p in params:
                if p in values:
                    out.append(_to_foxglove(self._fg, f'{node}.{p}', values[p]))
        return out

    def set_parameters(self, parameters) -> list:
        """Set each parameter through its node's ``set_parameters`` service; a refusal is a
        status message with the node's reason. Returns the values in force afterwards."""
        names = []
        for prm in parameters:
            full = prm.name
            names.append(full)
            node, sep, param = full.partition('.')
            client = self._client(node) if sep and param else None
            if client is None:
                self._refuse(f'{full}: no such parameter (served nodes: '
                             f'{", ".join(self.parameter_nodes()) or "none yet"})')
                continue
            try:
                ros = _to_ros(param, prm.get_value())
            except (TypeError, ValueError):
                self._refuse(f'{node}: {param}: invalid value {prm.get_value()!r}; allowed: '
                             'a bool, integer, float, string or a list of one of them')
                continue
            res = wait_future(client.set_parameters([ros]))
            if res is None or not res.results:
                self._refuse(f'{node}: {param}: no answer from the node within '
                             f'{SERVICE_TIMEOUT_S:g} s')
                continue
            result = res.results[0]
            if not result.successful:
                reason = (result.reason or 'refused').strip().splitlines()[0]
                self._refuse(f'{node}: {reason}')
        current = self.get_parameters(names)
        if current:
            self.server.publish_parameter_values(current)
        return current

    def _refuse(self, message: str) -> None:
        self.get_logger().warning(f'parameter refused: {message}')
        self.server.publish_status(message, self._fg.StatusLevel.Error)

    # -- shutdown ----------------------------------------------------------------------------

    def close(self) -> None:
        """Stop the server (clients are disconnected) and drop the subscriptions
        (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self.server.stop()
        if self._feed is not None:
            try:
                self._feed.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            self._feed.close()
        for sub in self._subs.values():
            self.destroy_subscription(sub)
        self._subs.clear()
        for channel in self._channels.values():
            channel.close()
        self._param_thread.join(timeout=5.0)
        self._param_executor.shutdown()
        self._param_node.destroy_node()

    def destroy_node(self):
        self.close()
        return super().destroy_node()


class Feed:
    """``run --foxglove``: this process's suite messages to its bridge child at the
    publishers, through a Unix socket, instead of a DDS write to the bridge's reader for each
    (measured ~15-25 us on the publishing executor thread per message and reader, ~10 of
    them before the torques go out). A tapped publisher's message, while a client listens
    to its topic (the bridge says which, ``W``), is queued as CDR bytes (~1 us); the queue
    goes as one batch (``D``) per frame once the frame is answered (the simulator's
    ``answered_listeners``, real time; before the next frame, lock-step), without blocking
    (a full socket: the batch is dropped, as a best-effort reader's messages are; counted in
    :attr:`dropped`). A tapped publisher reports a subscriber to its node while a client
    listens (so the listener-only outputs are built) or DDS (or a recorder's tap) counts
    one. :meth:`close` gives the publishers back their own paths."""

    def __init__(self, sock: socket.socket):
        self.sock = sock
        self.wants = []         # by channel id: a client listens (the reader thread sets it)
        self.batch = []         # (channel id, CDR bytes) since the last send
        self.ids = {}           # topic -> channel id
        self.sent = 0           # messages sent
        self.dropped = 0        # datagrams dropped (the socket full)
        self._open = True
        self._tapped = []       # (publisher, its own publish and tap attributes or None)
        self._hooks = []        # (listener list, the listener added)
        self._nodes = []
        self._reader = threading.Thread(target=self._read, daemon=True,
                                        name='foxglove-feed-wants')
        self._reader.start()

    def listening(self, topic: str) -> bool:
        """True while a client of the bridge listens to ``topic`` (fully qualified)."""
        cid = self.ids.get(topic)
        return cid is not None and self.wants[cid]

    def tap(self, nodes) -> list[str]:
        """Feed the served topics (:func:`served_topics`) of these nodes' publishers (after a
        recorder's tap, which stays in the chain); returns the topics tapped."""
        from pbc_formation.nodes.recorder import is_suite_topic
        from pbc_formation.nodes.topics import type_name
        table, tapped = served_topics(), []
        for node in nodes:
            for pub in list(node.publishers):
                name, msgtype = pub.topic_name, type_name(pub.msg_type)
                if 'feed' in vars(pub) or not is_suite_topic(name, msgtype, table):
                    continue
                cid = self.ids.get(name)
                if cid is None:
                    cid = self.ids[name] = len(self.wants)
                    self.wants.append(False)
                self._install(pub, cid)
                tapped.append(name)
            hook = getattr(node, 'answered_listeners', None)
            if hook is not None:        # the simulator: a batch per answered frame
                if node.lockstep:
                    hook, listener = node.time_listeners, lambda _stamp: self.send()
                else:
                    listener = self.send
                hook.append(listener)
                self._hooks.append((hook, listener))
            self._nodes.append(node)
            self._reset(node)
        self._send(b'T' + json.dumps(self.ids).encode())
        return tapped

    @staticmethod
    def _reset(node) -> None:
        fast = getattr(node, '_fast', None)
        if fast is not None:        # a node that published already: its fast path anew
            fast.reset()

    def _install(self, pub, cid: int) -> None:
        from pbc_formation.nodes.topics import tap_publisher
        own = vars(pub)
        self._tapped.append((pub, own.get('publish'), own.get('tap')))
        tap = own.get('tap')
        if tap is None:
            tap = (pub.handle.publish_raw, pub.handle.get_subscription_count)
        raw, count = tap
        feed, wants = self, self.wants

        def publish_raw(data: bytes) -> None:
            if wants[cid]:
                batch = feed.batch
                batch.append((cid, data))
                if len(batch) >= FEED_MAX_BATCH:
                    feed.send()
            if count():         # DDS readers, a recorder's tap: as without the feed
                raw(data)

        def subscribers() -> int:
            return 1 if wants[cid] else count()

        tap_publisher(pub, publish_raw, subscribers)
        pub.feed = cid

    def _uninstall(self) -> None:
        for hook, listener in self._hooks:
            if listener in hook:
                hook.remove(listener)
        for pub, publish, tap in reversed(self._tapped):
            for attr, value in (('publish', publish), ('tap', tap)):
                if value is None:
                    vars(pub).pop(attr, None)
                else:
                    setattr(pub, attr, value)
            vars(pub).pop('feed', None)
        for node in self._nodes:
            self._reset(node)
        self._hooks, self._tapped, self._nodes = [], [], []

    def send(self) -> None:
        """The queued messages to the bridge, in datagrams of about :data:`FEED_DATAGRAM`
        bytes (a larger message alone), never blocking."""
        batch = self.batch
        if not batch:
            return
        self.batch = []
        record, parts, size = _RECORD.pack, [b'D'], 1
        for cid, data in batch:
            if size + len(data) > FEED_DATAGRAM and size > 1:
                self._send(b''.join(parts))
                parts, size = [b'D'], 1
            parts.append(record(cid, len(data)))
            parts.append(data)
            size += _RECORD.size + len(data)
        self._send(b''.join(parts))
        self.sent += len(batch)

    def _send(self, payload: bytes) -> None:
        if not self._open:
            return
        try:
            self.sock.send(payload, socket.MSG_DONTWAIT)
        except BlockingIOError:
            self.dropped += 1
        except OSError:
            if len(payload) > FEED_RECEIVE:
                self.dropped += 1       # one message too large for a datagram
            else:
                self._stop()            # the bridge is gone

    def _read(self) -> None:
        """The bridge's ``W`` datagrams: the channel ids a client listens to."""
        while True:
            try:
                data = self.sock.recv(65536)
            except OSError:
                data = b''
            if not data:
                self._stop()
                return
            if data[:1] == b'W':
                try:
                    wanted = set(json.loads(data[1:]))
                except ValueError:
                    continue
                for cid in range(len(self.wants)):
                    self.wants[cid] = cid in wanted

    def _stop(self) -> None:
        self._open = False
        for cid in range(len(self.wants)):
            self.wants[cid] = False
        self.batch = []

    def close(self) -> None:
        """Send what is queued, stop feeding, give the publishers back (idempotent)."""
        self.send()
        self._stop()
        self._uninstall()
        try:
            self.sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self._reader.join(timeout=5.0)
        self.sock.close()


class BridgeProcess:
    """``pbc-formation bridge`` in a child process, serving this process's suite over DDS
    (``run --foxglove``). Forwarding ~5,000 messages/s through Python callbacks in the
    control process would share its interpreter lock with the control loop (measured: p50
    pose-to-torque latency 0.6 -> 1.6 ms with a thread; the SDK's ``Channel.log`` called at
    the publishers, no DDS hop: CPU per frame +0.63 ms, p50 x2); in a process of its own
    (nice ``BRIDGE_NICE``), subscribing over DDS, the suite paid the DDS write to one more
    best-effort reader in another process for each message of a topic a client subscribed
    to: ~15-25 us on the publishing (executor) thread against ~4 us to in-process readers
    only, about ten of those writes before the torques go out. :meth:`tap` feeds it this
    process's publishers instead (:attr:`feed`, :class:`Feed`: a queued reference per
    message, one batch per frame after the torques; benchmarks/bench_foxglove.py,
    docs/foxglove.md); an untapped topic it serves over DDS. The child's stderr is copied to
    ours;
    the constructor returns once the server listens (:attr:`url`), or raises
    :class:`FoxgloveError` with the child's one-line reason."""

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT,
                 timeout_s: float = 30.0):
        import subprocess
        address = f'[{host}]:{port}' if ':' in host else f'{host}:{port}'
        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            self.proc = subprocess.Popen(
                [sys.executable, '-m', 'pbc_formation.cli', 'bridge', '--foxglove', address],
                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                text=True, errors='replace', pass_fds=(theirs.fileno(),),
                env=dict(os.environ, **{PARENT_ENV: str(os.getpid()),
                                        FEED_ENV: str(theirs.fileno())}))
        except BaseException:
            ours.close()
            raise
        finally:
            theirs.close()
        #: this process's publishers to the bridge (:meth:`tap`); until then, DDS only
        self.feed = Feed(ours)
        try:        # a viewer yields the CPU to the control loop
            os.setpriority(os.PRIO_PROCESS, self.proc.pid, BRIDGE_NICE)
        except OSError:
            pass
        self.url = None
        self._early = []             # the child's lines before it listens
        self._ready = threading.Event()
        self._copier = threading.Thread(target=self._copy, name='foxglove-stderr',
                                        daemon=True)
        self._copier.start()
        if not self._ready.wait(timeout_s):
            self.close()
            raise FoxgloveError(f'--foxglove {address}: the server did not start within '
                                f'{timeout_s:g} s')
        if self.url is None:         # the child ended first: its one-line reason
            self.proc.wait()
            self.feed.close()
            last = next((ln.strip() for ln in reversed(self._early) if ln.strip()), '')
            raise FoxgloveError(last.split('error: ', 1)[-1] or
                                f'--foxglove {address}: exit status {self.proc.returncode}')

    def _copy(self) -> None:
        """Copy the child's stderr to ours from the ``foxglove: serving`` line on (the lines
        before it too, once it came; on a failed start they make the reason)."""
        for line in self.proc.stderr:
            if self.url is None:
                if line.startswith(ANNOUNCE):
                    sys.stderr.writelines(self._early + [line])
                    sys.stderr.flush()
                    self.url = line[len(ANNOUNCE):].strip()
                    self._ready.set()
                else:
                    self._early = (self._early + [line])[-100:]
                continue
            sys.stderr.write(line)
        self._ready.set()

    def tap(self, nodes) -> list[str]:
        """Serve these nodes' (this process's) topics through :attr:`feed` instead of
        DDS (:meth:`Feed.tap`; call before they publish)."""
        return self.feed.tap(nodes)

    def close(self, timeout_s: float = 10.0) -> None:
        """SIGTERM (the bridge stops its server and exits), then wait; kill if it hangs."""
        import subprocess
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=timeout_s)
        self._copier.join(timeout=timeout_s)
        self.feed.close()


ANNOUNCE = 'foxglove: serving '


def announce(bridge_url: str) -> None:
    """The one parseable line on stderr: ``foxglove: serving ws://HOST:PORT``."""
    print(f'{ANNOUNCE}{bridge_url}', file=sys.stderr, flush=True)


def serve(address, topics=None, duration_s=None) -> int:
    """``pbc-formation bridge``: serve the suite at ``address`` (host, port) until SIGINT,
    SIGTERM, ``duration_s`` seconds of wall time, or the end of the parent run
    (:data:`PARENT_ENV`); the exit status."""
    import signal

    import rclpy
    from rclpy.context import Context

    from pbc_formation.nodes.bringup import default_executor, make_executor
    host, port = address
    context = Context()
    rclpy.init(context=context, args=[])
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set())
                for sig in (signal.SIGINT, signal.SIGTERM)}
    node = executor = None
    feed = None
    try:            # run --foxglove's feed (else, or unusable: every topic over DDS)
        fd = os.environ.pop(FEED_ENV, None)
        feed = None if fd is None else socket.socket(fileno=int(fd))
    except (ValueError, OSError):
        feed = None
    try:
        node = FoxgloveBridge(context=context, host=host, port=port, topics=topics, feed=feed)
        executor = make_executor(default_executor(), context)
        executor.add_node(node)
        announce(node.url)
        deadline = None if duration_s is None else time.monotonic() + duration_s
        parent = os.environ.get(PARENT_ENV)
        while context.ok() and not stop.is_set() and (
                deadline is None or time.monotonic() < deadline):
            executor.spin_once(timeout_sec=0.1)
            if parent is not None and str(os.getppid()) != parent:
                break           # the run that started this bridge is gone
    finally:
        close_ros(node, executor, context)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0

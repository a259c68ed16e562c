"""One-command bring-up: ``pbc-formation run``.

``pbc-formation run --config FILE [--scheme S] [--uncertainty U] [--seed K] [--duration S]
[--lockstep | --realtime] [--record DIR] [--json] [--executor events|single|multi]
[--torques auto|per_robot|fleet] [--velocities auto|per_robot|fleet] [--foxglove [HOST:]PORT]``
starts the simulator, the controller and one driver per robot (namespace = robot name) in
one process, on one executor, in a private rclpy context; runs for ``duration``; prints
the summary of ``simulate`` (same text and JSON fields, plus ``mode``, ``real_time_factor``
and the node counters).

``--lockstep`` (default): the simulator advances on commands (sim time on ``/clock``; the
controller takes its time from the frame stamps, the drivers' watchdogs get the sim time
from the simulator in process), deterministic and faster than real time.
``--realtime``: wall-clock pacing, stamps from the system clock.
``--executor``: see :func:`default_executor`. ``--torques``: the wheel-torque topics between
controller and drivers (``torque_output`` / ``torque_input``; auto: per-robot topics up to
8 robots, the fleet message ``formation/wheel_torques`` above). ``--velocities``: the
controller's velocity input (``velocity.topic``: ``<robot>/odom`` or the fleet's wheel
speeds ``formation/wheel_states``).

The nodes read the same file through their ``config_file`` parameter; the command-line
overrides are passed as parameter overrides. :func:`run_suite` is the library entry point
(used by the tests and the benchmark).
"""

from __future__ import annotations

import contextlib
import signal
import threading
import time

from pbc_formation import PbcError
from pbc_formation.core.textfmt import number, Progress

__all__ = ['run_suite', 'Suite', 'make_executor', 'default_executor']


def default_executor() -> str:
    """'events' (rclpy's C++ EventsExecutor, Jazzy: rclpy.experimental) when available.

    The node suite moves ~35 messages per 240 Hz frame; the Python SingleThreadedExecutor
    rebuilds its wait set (every subscription, timer, parameter service and QoS-event
    handler of all nodes) for each wake-up, which makes a lock-step run 2-3x slower than
    with the EventsExecutor (figures in docs/performance.md).
    ``--executor single|multi`` selects the classic executors.
    """
    try:
        from rclpy.experimental import EventsExecutor  # noqa: F401
    except ImportError:
        return 'single'
    return 'events'


class Suite:
    """The nodes of one bring-up in a context: ``simulator``, ``controller``, ``drivers``."""

    def __init__(self, config: str, context, *, lockstep: bool = True, overrides=None,
                 controller_overrides=None, namespace: str = '', executor: str | None = None):
        from rclpy.parameter import Parameter

        from pbc_formation.nodes.controller import ControllerNode
        from pbc_formation.nodes.driver import DriverNode
        from pbc_formation.nodes.simulator import SimulatorNode
        self.context = context
        #: set by SIGINT / SIGTERM in a ``run_suite`` that owns its context: :meth:`run`
        #: stops between callbacks (a KeyboardInterrupt raised inside one was logged FATAL)
        self.stop = threading.Event()
        common = [Parameter('config_file', value=str(config))]
        for name, value in (overrides or {}).items():
            if value is not None:
                common.append(Parameter(name, value=value))
        ns = namespace.rstrip('/')
        self.simulator = SimulatorNode(
            context=context, namespace=ns or '/', autostart=False,
            parameter_overrides=common + [Parameter('lockstep', value=bool(lockstep))])
        ctrl_extra = [Parameter(k, value=v) for k, v in (controller_overrides or {}).items()]
        # the controller takes its time from the frame stamps: no /clock subscription
        self.controller = ControllerNode(context=context, namespace=ns or '/',
                                         external_clock=bool(lockstep),
                                         parameter_overrides=common + ctrl_extra)
        # lock-step: the drivers' watchdogs run on the simulator's clock, handed to them in
        # process (DriverNode.tick) instead of four /clock subscriptions and timers; this is
        # what use_sim_time gives separate processes (3.25x instead of 2.5x real time)
        self.drivers = [DriverNode(context=context, namespace=f'{ns}/{robot}',
                                   external_clock=bool(lockstep), parameter_overrides=common)
                        for robot in self.simulator.robots]
        if lockstep:
            self.simulator.time_listeners.extend(d.tick for d in self.drivers)
            # and the controller's stale-input check (faults) on the same clock
            self.simulator.time_listeners.append(self.controller.tick)
        self.nodes = [self.simulator, self.controller] + self.drivers
        self.executor_kind = executor or default_executor()
        self.executor = make_executor(self.executor_kind, context)
        for node in self.nodes:
            self.executor.add_node(node)
        self.recorder = None
        self.foxglove = None     # run --foxglove: the BridgeProcess serving this suite
        self.cpu_s = None

    def ready(self) -> bool:
        """Every publisher of the command chain is matched with its subscriber."""
        sim, ctrl = self.simulator, self.controller
        if ctrl.per_robot:
            poses = all(p.get_subscription_count() > 0 for p in sim.pub_pose)
        else:
            poses = sim.pub_array.get_subscription_count() > 0
        odom = not ctrl.sub_odom or all(p.get_subscription_count() > 0 for p in sim.pub_odom)
        odom = odom and (ctrl.sub_wheel_states is None or
                         sim.pub_wheel_states.get_subscription_count() > 0)
        torques = all(p.get_subscription_count() > 0 for p in ctrl.pub_torque) and (
            ctrl.pub_fleet is None or ctrl.pub_fleet.get_subscription_count() >=
            sum(d.fleet_input for d in self.drivers))
        cmds = all((d.pub_vel or d.pub_cmd).get_subscription_count() > 0 for d in self.drivers)
        theta = ctrl.pub_theta.get_subscription_count() > 0
        return poses and odom and torques and cmds and theta

    def spin_until(self, predicate, timeout_s: float) -> bool:
        """Spin until ``predicate()`` or the wall-clock deadline; returns predicate()."""
        deadline = time.monotonic() + timeout_s
        while not predicate():
            if time.monotonic() > deadline:
                return bool(predicate())
            if self.stop.is_set():
                raise KeyboardInterrupt
            self.executor.spin_once(timeout_sec=0.05)
        return True

    def start(self, discovery_timeout_s: float = 20.0) -> None:
        """Wait for discovery of the whole chain, then start the simulator."""
        if not self.spin_until(self.ready, discovery_timeout_s):
            raise PbcError(f'bring-up: the nodes did not discover each other within '
                           f'{discovery_timeout_s:g} s (ROS_DOMAIN_ID / discovery range?)')
        # one more short spin so that the reader side of every match has settled too
        end = time.monotonic() + 0.2
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.02)
        self.simulator.start()

    def run(self, timeout_s: float | None = None) -> dict:
        """Start, spin until the simulator is done, and return the summary."""
        sim = self.simulator
        duration = sim.backend.duration
        if timeout_s is None:
            timeout_s = 60.0 + (20.0 if sim.lockstep else 1.5) * duration
        if self.recorder is not None:
            self._wait_for_recorder()
        self.start()
        wall0 = time.perf_counter()
        cpu0 = time.process_time()
        # one future for the end, the wall-clock limit and a signal: rclpy's EventsExecutor
        # returns from a timeout only when idle, never in a busy lock-step run
        from rclpy.task import Future
        halt = self._halt = Future()
        sim.done.add_done_callback(lambda _: self.interrupt(stop=False))
        limit = threading.Timer(timeout_s, self.interrupt, kwargs={'stop': False})
        limit.daemon = True
        limit.start()
        try:
            with self.progress.ticking(lambda: _progress_text(sim.backend, wall0)):
                if not (sim.done.done() or self.stop.is_set()):
                    self.executor.spin_until_future_complete(halt, timeout_sec=timeout_s)
        finally:
            limit.cancel()
        self.cpu_s = time.process_time() - cpu0
        if self.stop.is_set() and not sim.done.done():
            raise KeyboardInterrupt     # here, not inside a callback: the finally blocks close
        if not sim.done.done():
            raise PbcError(f'bring-up: run did not finish within {timeout_s:g} s wall '
                           f'(t = {sim.backend.t:.3f} s)')
        wall = time.perf_counter() - wall0
        return self.summary(wall)

    _halt = None

    def interrupt(self, stop: bool = True) -> None:
        """End :meth:`run`'s spin at the next callback (a signal handler's call: ``stop``)."""
        if stop:
            self.stop.set()
        halt = self._halt
        if halt is not None and not halt.done():
            halt.set_result(None)

    #: the progress line of :meth:`run` (off unless ``run_suite(progress=True)``)
    progress = Progress(enabled=False)

    def _wait_for_recorder(self, timeout_s: float = 15.0) -> None:
        """Spin until the recorder subscribed to the suite's main topics (no lost frames)."""
        from pbc_formation.nodes import topics as tp
        ctrl = self.controller
        wanted = {ctrl.resolve_topic_name(t) for t in (tp.POSE_ARRAY, tp.THETA_HAT, tp.ENERGY)}
        wanted.add(self.simulator.resolve_topic_name(tp.SIM_ENERGY))
        # a driver commands its base on cmd_vel in velocity mode (issue 7), else wheel_cmd
        wanted.update((d.pub_vel or d.pub_cmd).topic_name for d in self.drivers)

        def subscribed():
            return wanted <= set(self.recorder.recorded_topics)
        if not self.spin_until(subscribed, timeout_s):
            missing = sorted(wanted - set(self.recorder.recorded_topics))
            raise PbcError(f'--record: the recorder did not subscribe to {missing} within '
                           f'{timeout_s:g} s')

    def summary(self, wall: float) -> dict:
        """The ``simulate`` summary plus the node suite's counters."""
        ctrl = self.controller
        st = ctrl.backend.status()
        s = self.simulator.backend.summary({'switches': st['switches'],
                                            'stopped': st['stopped'], 't_stop': st['t_stop'],
                                            'theta_hat': st['theta_hat']})
        s['wall_s'] = wall
        s['mode'] = 'lockstep' if self.simulator.lockstep else 'realtime'
        s['executor'] = self.executor_kind
        s['real_time_factor'] = s['duration'] / wall if wall > 0 else None
        s['cpu_s'] = self.cpu_s      # process CPU time of the run (all threads)
        s['lockstep_timeouts'] = self.simulator.lockstep_timeouts
        s['rejected_inputs'] = ctrl.rejected + self.simulator.rejected + sum(
            d.rejected for d in self.drivers)
        s['stale_inputs'] = ctrl.assembler.stale
        s['controller_steps'] = ctrl.backend.steps
        return s

    def phi_series(self):
        """(t, phi) of the true audit, numpy arrays."""
        import numpy as np
        rec = self.simulator.backend.records
        return np.asarray(rec['t']), np.asarray(rec['phi'])

    def close(self) -> None:
        """Close the Foxglove server and the recorder, destroy the nodes and shut the
        executor down."""
        if self.foxglove is not None:
            self.foxglove.close()
            self.foxglove = None
        if self.recorder is not None:
            self.recorder.close()
            self.recorder = None
        for node in self.nodes:
            self.executor.remove_node(node)
            node.destroy_node()
        self.executor.shutdown()


def make_executor(kind: str, context):
    """An rclpy executor of ``kind`` (single, multi, events) bound to ``context``."""
    from rclpy.executors import MultiThreadedExecutor, SingleThreadedExecutor
    if kind == 'single':
        return SingleThreadedExecutor(context=context)
    if kind == 'multi':
        return MultiThreadedExecutor(num_threads=2, context=context)
    if kind == 'events':
        from rclpy.experimental import EventsExecutor
        return EventsExecutor(context=context)
    from pbc_formation.core.errors import ConfigError
    raise ConfigError('--executor', kind, 'events, single, multi')


def _progress_text(backend, wall0: float) -> str:
    """The ``run`` progress line: sim time, real-time factor, phi (read from the spinning
    thread's backend; floats and a tuple, replaced whole)."""
    t = backend.t
    wall = max(time.perf_counter() - wall0, 1e-9)
    phi = backend.energy[2]
    return (f'run: t = {t:.2f} / {backend.duration:g} s sim, {t / wall:.2f}x real time, '
            f'phi = {number(phi, ".3e", "J")}')


def run_suite(config, *, context=None, lockstep: bool = True, scheme=None, uncertainty=None,
              seed=None, duration=None, executor: str | None = None, record: str | None = None,
              controller_overrides=None, keep_suite: bool = False, driver_output=None,
              torques: str | None = None, velocities: str | None = None, foxglove=None,
              progress: bool = False):
    """Bring the suite up, run it, return ``(summary, (t, phi))`` (and the suite if kept).

    With ``context=None`` a private context is initialised and shut down here; a given
    context is left running (the caller owns it). ``driver_output='velocity'`` runs the
    velocity chain (drivers publish ``cmd_vel``, the simulator's base tracks it; issue 7).
    ``torques`` (auto, per_robot, fleet) sets the controller's ``torque_output`` and the
    drivers' ``torque_input`` together, ``velocities`` (auto, per_robot, fleet) the
    controller's ``velocity.topic``; None: the config file's values, where ``auto`` (the
    default) means the fleet messages in a lock-step run, recorded or not (nothing outside
    the process reads the per-robot topics) and the per-robot topics up to 8 robots else.
    ``foxglove=(host, port)`` serves the run to the Foxglove app while it runs (a bridge
    process, :class:`~pbc_formation.nodes.foxglove.BridgeProcess`, kept as ``suite.foxglove``).
    ``progress``: a progress line on stderr while it runs, when stderr is a terminal.
    """
    import rclpy
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions

    from pbc_formation.core.config import load_config
    from pbc_formation.nodes.schema import FILE_PARAMETERS
    cfg = load_config(config, schema=FILE_PARAMETERS, scheme=scheme, uncertainty=uncertainty,
                      seed=seed, duration=duration, **{'driver.output': driver_output})
    # (validates the file and the overrides up front)
    # the one-process lock-step run: nothing outside this process reads the per-robot torque
    # and odometry topics, so `auto` means the fleet messages (2 x (N - 1) fewer messages
    # per frame: CPU per cycle 1.02 -> 0.90 ms at 4 robots), recorded or not (the bag then
    # holds formation/wheel_torques and formation/wheel_states); real time keeps the file's
    # rule (per-robot topics up to 8 robots, as the robots show them)
    if torques is None and lockstep and cfg.values['torque_output'] == 'auto' and \
            cfg.values['torque_input'] == 'auto':
        torques = 'fleet'
    if velocities is None and lockstep and cfg.values['velocity.topic'] == 'auto':
        velocities = 'fleet'
    bridge = None
    if foxglove is not None:    # first: a bad address fails before any node starts
        from pbc_formation.nodes.foxglove import BridgeProcess
        bridge = BridgeProcess(*foxglove)
    own = context is None
    stop = threading.Event()
    signals = contextlib.ExitStack()
    if own:
        if threading.current_thread() is threading.main_thread():
            # rclpy's handlers would raise KeyboardInterrupt inside whichever callback runs
            # (a FATAL log line and its location) and shut the context down under it
            def on_signal(*_):
                stop.set()
                if suite is not None:
                    suite.interrupt()
            for sig in (signal.SIGINT, signal.SIGTERM):
                previous = signal.signal(sig, on_signal)
                signals.callback(signal.signal, sig, previous)
        context = Context()
        rclpy.init(context=context, args=[], signal_handler_options=SignalHandlerOptions.NO)
    suite = None
    try:
        suite = Suite(config, context, lockstep=lockstep, executor=executor,
                      controller_overrides=controller_overrides,
                      overrides={'scheme': scheme, 'uncertainty': uncertainty, 'seed': seed,
                                 'duration': duration, 'driver.output': driver_output,
                                 'torque_output': torques, 'torque_input': torques,
                                 'velocity.topic': velocities})
        suite.foxglove = bridge
        suite.stop = stop
        if progress:
            suite.progress = Progress()
        if record:
            from pbc_formation.nodes.recorder import Recorder
            suite.recorder = Recorder(
                context=context, output=str(record),
                run_info={'config': str(config), 'scheme': cfg.scheme,
                          'uncertainty': cfg.values['uncertainty'], 'seed': cfg.values['seed'],
                          'mode': 'lockstep' if lockstep else 'realtime',
                          'driver_output': cfg.values['driver.output']},
                tap=suite.nodes)    # at the publishers: no DDS hop in the process
            suite.executor.add_node(suite.recorder)
            suite.nodes.append(suite.recorder)
        if bridge is not None:
            bridge.tap(suite.nodes)   # after the recorder's tap: the bridge fed in process
        summary = suite.run()
        series = suite.phi_series()
        if keep_suite:
            return summary, series, suite
        return summary, series
    finally:
        if suite is None and bridge is not None:
            bridge.close()
        if suite is not None and not keep_suite:
            suite.close()
        if own and not keep_suite:
            rclpy.try_shutdown(context=context)
        signals.close()

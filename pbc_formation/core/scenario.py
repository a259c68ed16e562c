"""Headless runs of the closed loop (:class:`~pbc_formation.core.loop.Loop`), batched.

Per control period (``1 / control_rate``): measure the pose (optionally with mocap noise),
estimate velocities (ground truth or differentiated), run the controller, hold its output
(zero-order hold) over ``substeps`` RK4 steps of the plant, and audit the energy with the
true parameters. A leading batch axis B runs several scenarios (seeds, uncertainties) of one
scheme together; every scenario keeps its own supervisor, stop flag and energy ledger.
"""

from __future__ import annotations

import time

from pbc_formation.core.config import Config
from pbc_formation.core.loop import (MEAN_ERROR_WINDOW, Loop, SimResult, mean_error_first,
                                     mean_error_start, run_metrics)

__all__ = ['SimResult', 'simulate', 'simulate_batch', 'simulate_velocity_batch',
           'MEAN_ERROR_WINDOW', 'mean_error_start', 'mean_error_first', 'run_metrics']


def simulate_batch(cfg: Config, scheme: str | None = None, uncertainties=None, seeds=None,
                   duration: float | None = None, record: bool = True,
                   impl: str = 'auto', actuator: str = 'torque', latency_frames: int = 0,
                   drop_rate: float = 0.0, jitter: float = 0.0) -> SimResult:
    """Simulate B = len(seeds) scenarios of one scheme (uncertainty per scenario).

    ``record=False`` keeps no time series (``series`` is empty; the summaries are complete),
    which is what sweeps need. ``impl`` is passed to
    :func:`~pbc_formation.core.controllers.make_controller` (one scenario of a small fleet:
    the scalar controller). ``actuator``: ``'torque'`` (the drivers' wheel-torque
    saturation) or ``'velocity'`` (:func:`simulate_velocity_batch`). ``meta['plant']`` names
    the plant kernel (:data:`~pbc_formation.core.dynamics.PLANT_KERNEL`). The radio link
    (one scenario): ``latency_frames``, ``drop_rate``, ``jitter`` [s] of the mocap frames
    (:class:`~pbc_formation.core.loop.Sensor`, :meth:`~pbc_formation.core.loop.Loop.run`).
    """
    loop = Loop(cfg, scheme, uncertainties, seeds, duration, record, impl, actuator,
                latency_frames, drop_rate, jitter)
    wall0 = time.perf_counter()
    ctrl = loop.run()
    return loop.result(ctrl, time.perf_counter() - wall0)


def simulate_velocity_batch(cfg, scheme: str | None = None, uncertainties=None, seeds=None,
                            duration: float | None = None, record: bool = True):
    """:func:`simulate_batch` with a velocity-controlled base: controller -> (wheel torque
    limit) -> nominal integrator -> held twist -> base wheel-speed loop -> true plant
    (:class:`~pbc_formation.core.velocity_base.VelocityActuator`).

    Same :class:`SimResult` (series and summary keys, the energy audit with the true
    parameters), plus per run ``base`` = {``tracking_error_max`` (max |v_c - v| [m/s]),
    ``yaw_tracking_error_max`` [rad/s], ``saturated_fraction`` (share of plant sub-steps
    with a saturated wheel), ``limited_fraction`` (share of periods with a driver limit
    active)} and series ``v_cmd``, ``w_cmd`` (K, B, N).
    """
    return simulate_batch(cfg, scheme, uncertainties, seeds, duration, record,
                          actuator='velocity')


def simulate(cfg: Config, scheme: str | None = None, uncertainty: float | None = None,
             seed: int | None = None, duration: float | None = None, latency_frames: int = 0,
             drop_rate: float = 0.0, jitter: float = 0.0) -> SimResult:
    """One scenario (batch of one); ``latency_frames``, ``drop_rate``, ``jitter`` [s]: the
    radio link of the mocap frames (:func:`simulate_batch`)."""
    u = cfg.values['uncertainty'] if uncertainty is None else uncertainty
    s = cfg.values['seed'] if seed is None else seed
    return simulate_batch(cfg, scheme, [u], [s], duration, latency_frames=latency_frames,
                          drop_rate=drop_rate, jitter=jitter)

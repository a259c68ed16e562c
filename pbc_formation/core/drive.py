"""Wheel and motor maps of a differential-drive robot (Fig. 5.1, docs/theory.md).

    u_s = (tau_R + tau_L) / r_w,   u_r = c (tau_R - tau_L) / r_w
    tau_R = r_w (u_s + u_r / c) / 2,   tau_L = r_w (u_s - u_r / c) / 2

``u_s`` [N] force along the heading, ``u_r`` [N m] yaw torque, ``tau_*`` wheel torques
[N m], ``r_w`` wheel radius [m], ``c`` half track [m]. A gearbox of ratio G gives
tau_wheel = G tau_motor; the motor current is i = tau_motor / k_t [A].
Arrays shaped (..., N).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ['wheel_torques', 'wheel_torques_floats', 'body_wrench', 'motor_torques',
           'saturate_pair', 'wheel_speeds', 'body_velocity', 'brake_torques', 'MotorModel']


def wheel_torques(u_s, u_r, wheel_radius, half_track):
    """(tau_L, tau_R) [N m] that produce (u_s, u_r)."""
    u_s = np.asarray(u_s, dtype=float)
    u_r = np.asarray(u_r, dtype=float)
    tau_r = 0.5 * wheel_radius * (u_s + u_r / half_track)
    tau_l = 0.5 * wheel_radius * (u_s - u_r / half_track)
    return tau_l, tau_r


def wheel_torques_floats(u_s, u_r, wheel_radius, half_track):
    """:func:`wheel_torques` on Python floats (sequences of N values; the same operations
    in the same order, so the same bits): lists (tau_L, tau_R) [N m]. For small fleets,
    where numpy's per-call overhead dominates (the controller node's per-frame path)."""
    tau_l, tau_r = [], []
    for us, ur, r, c in zip(u_s, u_r, wheel_radius, half_track):
        h = 0.5 * r
        q = ur / c
        tau_r.append(h * (us + q))
        tau_l.append(h * (us - q))
    return tau_l, tau_r


def body_wrench(tau_l, tau_r, wheel_radius, half_track):
    """(u_s, u_r) produced by wheel torques (tau_L, tau_R)."""
    tau_l = np.asarray(tau_l, dtype=float)
    tau_r = np.asarray(tau_r, dtype=float)
    return (tau_r + tau_l) / wheel_radius, half_track * (tau_r - tau_l) / wheel_radius


def motor_torques(tau_l, tau_r, gear_ratio):
    """Motor torques [N m] behind a gearbox of ratio G: tau_motor = tau_wheel / G."""
    return np.asarray(tau_l) / gear_ratio, np.asarray(tau_r) / gear_ratio


def saturate_pair(a, b, limit):
    """Scale (a, b) together so that max(|a|, |b|) <= limit, keeping their ratio.

    Returns (a, b, saturated) where ``saturated`` flags the scaled entries.
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    peak = np.maximum(np.abs(a), np.abs(b))
    scale = np.where(peak > limit, limit / np.where(peak > 0, peak, 1.0), 1.0)
    return a * scale, b * scale, peak > limit


def wheel_speeds(v, w, wheel_radius, half_track):
    """Wheel angular speeds (omega_L, omega_R) [rad/s] for body velocity (v, w)."""
    return (np.asarray(v) - half_track * np.asarray(w)) / wheel_radius, \
        (np.asarray(v) + half_track * np.asarray(w)) / wheel_radius


def body_velocity(omega_l, omega_r, wheel_radius, half_track):
    """Body velocity (v [m/s], w [rad/s]) from wheel speeds."""
    omega_l = np.asarray(omega_l)
    omega_r = np.asarray(omega_r)
    return wheel_radius * (omega_r + omega_l) / 2, \
        wheel_radius * (omega_r - omega_l) / (2 * half_track)


def brake_torques(v, w, wheel_radius, half_track, damping, limit=None):
    """Wheel torques (tau_L, tau_R) [N m] of the motor drivers' brake: a wheel-speed loop
    to zero, tau = -damping * omega_wheel on each wheel, both wheels scaled together to
    max |tau| <= ``limit`` [N m] (None or 0: no limit).

    ``damping`` [N m s/rad] at the wheel shaft. On the body this is viscous in both
    coordinates: u_s = -2 damping v / r_w^2, u_r = -2 damping c^2 w / r_w^2, so a robot
    comes to rest with the time constants m r_w^2 / (2 damping) and
    I r_w^2 / (2 damping c^2) (held over a control period dt, stable while
    2 damping dt / (m r_w^2) < 1).
    """
    om_l, om_r = wheel_speeds(v, w, wheel_radius, half_track)
    tau_l = -damping * np.asarray(om_l, dtype=float)
    tau_r = -damping * np.asarray(om_r, dtype=float)
    if limit:
        tau_l, tau_r, _ = saturate_pair(tau_l, tau_r, limit)
    return tau_l, tau_r


class MotorModel:
    """Wheel torque request -> commanded wheel torque through gearbox and limits.

    Parameters: gear ratio ``G`` (motor turns per wheel turn), torque constant ``k_t``
    [N m/A], ``current_limit`` [A], motor ``torque_limit`` [N m] and ``wheel_limit``
    [N m] at the wheel shaft (the scenario's ``wheel_torque_limit``); 0 or None: no limit.
    Map: tau_motor = tau_wheel / G, i = tau_motor / k_t. When a limit is exceeded both
    wheels are scaled by the same factor (the smallest over the limits), so their ratio is
    kept (as :func:`saturate_pair`); otherwise the request passes
    unchanged, bit for bit. Stateless.
    """

    def __init__(self, gear_ratio: float, torque_constant: float, current_limit: float = 0.0,
                 torque_limit: float = 0.0, wheel_limit: float | None = None):
        if not gear_ratio > 0 or not torque_constant > 0:
            raise ValueError('gear_ratio and torque_constant must be > 0')
        self.gear_ratio = float(gear_ratio)
        self.torque_constant = float(torque_constant)
        self.current_limit = float(current_limit)
        self.torque_limit = float(torque_limit)
        self.wheel_limit = float(wheel_limit or 0.0)

    def __call__(self, tau_l: float, tau_r: float):
        """(tau_L, tau_R) wheel torques [N m], (i_L, i_R) motor currents [A], saturated."""
        g, kt = self.gear_ratio, self.torque_constant
        peak = max(abs(tau_l), abs(tau_r))           # at the wheel [N m]
        limits = []
        if self.current_limit > 0:
            limits.append(self.current_limit * kt * g)   # current limit seen at the wheel
        if self.torque_limit > 0:
            limits.append(self.torque_limit * g)
        if self.wheel_limit > 0:
            limits.append(self.wheel_limit)
        binding = min(limits) if limits else math.inf
        sat = peak > binding
        if sat:
            scale = binding / peak
            tau_l, tau_r = tau_l * scale, tau_r * scale
        return (float(tau_l), float(tau_r)), (tau_l / g / kt, tau_r / g / kt), sat

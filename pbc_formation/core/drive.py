"""Wheel and motor maps of a differential-drive robot (Fig. 5.1, docs/theory.md).

    u_s = (tau_R + tau_L) / r_w,   u_r = c (tau_R - tau_L) / r_w
    tau_R = r_w (u_s + u_r / c) / 2,   tau_L = r_w (u_s - u_r / c) / 2

``u_s`` [N] force along the heading, ``u_r`` [N m] yaw torque, ``tau_*`` wheel torques
[N m], ``r_w`` wheel radius [m], ``c`` half track [m]. A gearbox of ratio G gives
tau_wheel = G tau_motor; the motor current is i = tau_motor / k_t [A].
Arrays shaped (..., N).
"""

from __future__ import annotations

import numpy as np

__all__ = ['wheel_torques', 'body_wrench', 'motor_torques', 'saturate_pair',
           'wheel_speeds', 'body_velocity', 'brake_torques']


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

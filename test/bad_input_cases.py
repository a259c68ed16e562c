"""The corpus of malformed configuration, shared by the three entry points.

Each case is a change to ``config/thesis_sim.yaml`` (nested maps as in the file) and the
parameter the file loader's ConfigError must name. The same change goes through

* the file loader (``load_config``) and the CLI (``pbc-formation simulate`` and ``run``), in
  test/test_core_config.py and test/test_bad_input_corpus.py;
* the parameter services of running nodes (controller, simulator, driver), when the change
  is one parameter whose value a ROS parameter can hold (:func:`runtime_change`): there the
  reason must name the parameter set, its value and what is allowed, and structure is
  refused as read-only.

:func:`run_measured` runs a child process and measures it alone (wall time, CPU time, peak
RSS from ``wait4``), for the corpora that bound a failing child's time and memory.
"""

import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass

from rclpy.parameter import Parameter

nan = float('nan')
inf = float('inf')

# (mutation of the thesis config, the parameter the message must name)
BAD_FILES = [
    # fleet: masses, inertias, offsets, geometry (negative, zero, NaN/Inf, length, type)
    ({'mass': [6.7, -3.4, 3.4, 4.2]}, 'mass'),
    ({'mass': [6.7, 3.4, 3.4]}, 'mass'),
    ({'mass': 'heavy'}, 'mass'),
    ({'mass': None}, 'mass'),
    ({'mass': [[6.7, 3.4], [3.4, 4.2]]}, 'mass'),
    ({'mass': [6.7, 3.4, 3.4, 1e400]}, 'mass'),
    ({'inertia': [0.1, 0.0, 0.075, 0.2]}, 'inertia'),
    ({'inertia': [0.1, nan, 0.075, 0.2]}, 'inertia'),
    ({'inertia': [0.1, 0.4, 0.075, '0.2']}, 'inertia'),
    ({'com_offset': [0.1, inf, 0.1, 0.1]}, 'com_offset'),
    ({'com_offset': [0.1, -0.1, 0.1, 0.1]}, 'com_offset'),
    ({'wheel_radius': [-0.03]}, 'wheel_radius'),
    ({'wheel_radius': [nan]}, 'wheel_radius'),
    ({'half_track': [0.1, 0.1]}, 'half_track'),
    ({'half_track': [0.1, 0.1, 0.1, 0.0]}, 'half_track'),
    ({'gear_ratio': [0.0]}, 'gear_ratio'),
    ({'gear_ratio': [1.0, 2.0]}, 'gear_ratio'),
    ({'wheel_torque_limit': 0.0}, 'wheel_torque_limit'),
    ({'wheel_torque_limit': -1.0}, 'wheel_torque_limit'),
    # estimates
    ({'estimated_mass': [1.0, 2.0, 3.0]}, 'estimated_mass'),
    ({'estimated_mass': [1.0, -2.0, 3.0, 1.0]}, 'estimated_mass'),
    ({'estimated_mass': 'x'}, 'estimated_mass'),
    ({'estimated_theta': [0.1, nan, 0.1, 0.1]}, 'estimated_theta'),
    ({'estimated_inertia': [0.1, 0.1]}, 'estimated_inertia'),
    ({'uncertainty': 1.5}, 'uncertainty'),
    ({'uncertainty': 1.0}, 'uncertainty'),
    ({'uncertainty': -10.0}, 'uncertainty'),
    # an integer beyond the floats (it loads as a Python int): refused, not an OverflowError
    ({'duration': 10**400}, 'duration'),
    ({'seed': 10**400}, 'seed'),
    # robots
    ({'robots': ['a', 'b', 'a', 'd']}, 'robots'),
    ({'robots': ['a', 'b', 'c']}, 'mass'),
    ({'robots': ['a', 'b c', 'd', 'e']}, 'robots'),
    ({'robots': ['a', 'b', 'c', '1d']}, 'robots'),
    ({'robots': ['a']}, 'robots'),
    ({'robots': []}, 'robots'),
    ({'robots': 'wmr1'}, 'robots'),
    # scheme, graph, shape, offsets
    ({'scheme': 'lqr'}, 'scheme'),
    ({'scheme': ''}, 'scheme'),
    ({'scheme': 5}, 'scheme'),
    ({'scheme': ['apbvc']}, 'scheme'),
    ({'graph': 'star'}, 'graph'),
    ({'graph': 'explicit', 'edges': [0, 1, 2, 3]}, 'edges'),          # disconnected
    ({'graph': 'explicit', 'edges': [0, 1, 0, 2, 0, 1]}, 'edges'),    # robot 3 isolated
    ({'graph': 'explicit', 'edges': [0, 1, 1]}, 'edges'),
    ({'graph': 'explicit', 'edges': [0, 7]}, 'edges'),
    ({'graph': 'explicit', 'edges': [0, 0, 1, 2, 2, 3]}, 'edges'),    # self loop
    ({'graph': 'explicit'}, 'edges'),
    ({'edges': [0, 1, 1, 2, 2, 3, 3, 0]}, 'edges'),                   # edges with ring
    ({'edges': []}, 'edges'),
    ({'shape': 'explicit', 'offsets_x': [0.0, 1.0], 'offsets_y': [0, 0, 1, 1]}, 'offsets_x'),
    ({'shape': 'explicit', 'offsets_x': [0, 1, 1, 0.0], 'offsets_y': [0, 0, 1, nan]},
     'offsets_y'),
    ({'shape': 'explicit', 'offsets_x': [0, 1, 1, 0.0]}, 'offsets_y'),
    ({'shape': 'hexagram'}, 'shape'),
    ({'shape': 'isosceles'}, 'shape'),
    ({'shape_size': -1.0}, 'shape_size'),
    # rates and times
    ({'control_rate': 2000.0}, 'plant_rate'),
    ({'control_rate': 240.5, 'plant_rate': 240.0}, 'plant_rate'),
    ({'control_rate': 0.0}, 'control_rate'),
    ({'control_rate': True}, 'control_rate'),
    ({'plant_rate': 1e7}, 'plant_rate'),
    ({'duration': -5.0}, 'duration'),
    ({'duration': '30'}, 'duration'),
    ({'seed': -1}, 'seed'),
    ({'seed': 1.5}, 'seed'),
    ({'seed': 2**31}, 'seed'),
    ({'final_heading': 'north'}, 'final_heading'),
    ({'final_heading': nan}, 'final_heading'),
    ({'restart_ratio': -1.0}, 'restart_ratio'),
    ({'zoh_compensation': 'yes'}, 'zoh_compensation'),
    # gains
    ({'time_varying': {'k_s': -500.0}}, 'time_varying.k_s'),
    ({'time_varying': {'b_s': nan}}, 'time_varying.b_s'),
    ({'time_varying': {'k_p': 0.0}}, 'time_varying.k_p'),
    ({'time_varying': {'gamma': 0.0}}, 'time_varying.gamma'),
    ({'time_varying': {'gamma': -1e-300}}, 'time_varying.gamma'),
    ({'time_varying': {'omega_o': 100.0}}, 'time_varying.omega_o'),
    ({'time_varying': {'heading0': nan}}, 'time_varying.heading0'),
    ({'switching': {'headings': [0.0]}}, 'switching.headings'),
    ({'switching': {'headings': [0.0, 0.0]}}, 'switching.headings'),
    ({'switching': {'headings': [0.0, 20.0]}}, 'switching.headings'),
    ({'switching': {'headings': [0.0, 'north']}}, 'switching.headings'),
    ({'switching': {'min_dwell': -0.1}}, 'switching.min_dwell'),
    ({'robust': {'eta': -1.0}}, 'robust.eta'),
    ({'robust': {'leak_norm': 'max'}}, 'robust.leak_norm'),
    ({'robust': {'sliding': 'tanh'}}, 'robust.sliding'),
    # velocities, mocap, node-only parameters
    ({'velocity': {'source': 'gps'}}, 'velocity.source'),
    ({'velocity': {'window': 1}}, 'velocity.window'),
    ({'velocity': {'window': 2.5}}, 'velocity.window'),
    ({'velocity': {'filter_hz': 0.0}}, 'velocity.filter_hz'),
    ({'mocap': {'drop_rate': 0.9}}, 'mocap.drop_rate'),
    ({'mocap': {'position_noise': inf}}, 'mocap.position_noise'),
    ({'sync_tolerance': -1.0}, 'sync_tolerance'),
    ({'diagnostics_rate': 0.0}, 'diagnostics_rate'),
    ({'pose_input': 'udp'}, 'pose_input'),
    ({'cmd_timeout': 0.0}, 'cmd_timeout'),
    ({'lockstep': 1}, 'lockstep'),
    ({'driver': {'torque_constant': 0.0}}, 'driver.torque_constant'),
    ({'driver': {'current_limit': -1.0}}, 'driver.current_limit'),
    ({'driver': {'watchdog_periods': 0.1}}, 'driver.watchdog_periods'),
    ({'input': {'frame_id': 5}}, 'input.frame_id'),
    ({'input': {'max_position': 0.0}}, 'input.max_position'),
    ({'input': {'quaternion_tolerance': nan}}, 'input.quaternion_tolerance'),
    ({'input': {'max_future': -1.0}}, 'input.max_future'),
    # unknown keys and initial poses
    ({'time_varying': {'k_ss': 1.0}}, 'time_varying.k_ss'),
    ({'robust': {'etaa': 1.0}}, 'robust.etaa'),
    ({'mass_kg': [1.0, 1.0, 1.0, 1.0]}, 'mass_kg'),
    ({'time_varying': 5.0}, 'time_varying'),
    ({'initial_x': [0.0, 1.0, 2.0, 3.0]}, 'initial_y'),
    ({'initial_x': [0.0, 1.0, 2.0, 3.0], 'initial_y': [0.0, 1.0, 2.0, 3.0],
      'initial_yaw': [0.0, 1.0]}, 'initial_yaw'),
    ({'initial_x': [0.0, 1.0, 2.0, inf], 'initial_y': [0.0, 1.0, 2.0, 3.0],
      'initial_yaw': [0.0, 1.0, 0.0, 0.0]}, 'initial_x'),
]


def case_id(case) -> str:
    """A short pytest id: the keys changed and the expected name."""
    change, name = case
    return f'{",".join(_flatten(change))}->{name}'


def _flatten(tree, prefix=''):
    out = {}
    for key, val in tree.items():
        if isinstance(val, dict):
            out.update(_flatten(val, f'{prefix}{key}.'))
        else:
            out[f'{prefix}{key}'] = val
    return out


def apply_change(params: dict, change: dict) -> dict:
    """``params`` (the file's ros__parameters) with ``change`` merged in (one level deep)."""
    for key, val in change.items():
        if isinstance(val, dict) and isinstance(params.get(key), dict):
            params[key] = {**params[key], **val}
        else:
            params[key] = val
    return params


def runtime_change(change: dict):
    """``(name, value)`` when ``change`` is one parameter a ROS parameter can hold, else None
    (several keys: a file-level structure; a mixed or nested list: no ROS type)."""
    flat = _flatten(change)
    if len(flat) != 1:
        return None
    (name, value), = flat.items()
    if isinstance(value, int) and not -2**63 <= value < 2**63:
        return None             # beyond a ROS integer parameter (int64)
    try:
        Parameter(name, value=value).to_parameter_msg()
    except (TypeError, ValueError, AssertionError):
        return None
    return name, value


RUNTIME_CASES = [rc for rc in (runtime_change(c) for c, _ in BAD_FILES) if rc is not None]


@dataclass
class Measured:
    """A finished child: exit status, output, wall and CPU time [s], peak RSS [MB]."""

    returncode: int
    stdout: str
    stderr: str
    wall_s: float
    cpu_s: float
    peak_rss_mb: float


# Runs the command as its own child and writes (exit status, CPU s, peak RSS kB) of that
# child alone to the file argv[1]. Linux counts the memory of the process a child was
# forked (or vforked) from into the child's ru_maxrss at exec, so a child started straight
# from a pytest process of 400 MB "peaked" at 400 MB; started from this small launcher it
# inherits only the launcher's ~10 MB. argv[2]: the time limit [s] (then killed: -9).
_LAUNCHER = r"""
import json, resource, subprocess, sys
out, limit, argv = sys.argv[1], float(sys.argv[2]), sys.argv[3:]
proc = subprocess.Popen(argv)
try:
    code = proc.wait(limit)
except subprocess.TimeoutExpired:
    proc.kill()
    code = proc.wait()
usage = resource.getrusage(resource.RUSAGE_CHILDREN)    # its one child
with open(out, 'w') as fh:
    json.dump([code, usage.ru_utime + usage.ru_stime, usage.ru_maxrss], fh)
"""


def run_measured(argv, timeout: float = 120.0, **popen) -> Measured:
    """Run ``argv`` to its end and measure that child alone: its resource usage comes from
    ``os.wait4`` on its pid (``RUSAGE_CHILDREN`` would be the maximum over every child this
    process ever waited for) in a small launcher process (see ``_LAUNCHER``). A child still
    running after ``timeout`` is killed (the result then says so: returncode -9 and the time
    it ran)."""
    with tempfile.TemporaryDirectory() as tmp:
        report = os.path.join(tmp, 'usage.json')
        start = time.monotonic()
        proc = subprocess.run([sys.executable, '-c', _LAUNCHER, report, str(timeout), *argv],
                              capture_output=True, timeout=timeout + 60.0, **popen)
        wall = time.monotonic() - start
        with open(report) as fh:
            code, cpu, rss_kb = json.load(fh)
    return Measured(code, proc.stdout.decode(errors='replace'),
                    proc.stderr.decode(errors='replace'), wall, cpu, rss_kb / 1024.0)

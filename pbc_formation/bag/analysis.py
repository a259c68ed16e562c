"""Run summaries and thesis-style traces from a recorded bag (``pbc-formation analyze``).

What the summary holds, the pose sources, the time base and t_conv: docs/bags.md, Analysis.
Topics are matched by suffix (a namespaced run works). t0 = run info ``t0`` [s] if given;
without a ``/clock``, messages without a header keep their log time. ``converged``: reached
and the controller's last diagnostics say stopped (without diagnostics, reached);
``mean_error_m``: over the window of the simulator's summaries
(core.scenario.mean_error_start).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from pbc_formation.bag.errors import BagError
from pbc_formation.bag.reader import BagReader
from pbc_formation.bag.walker import DEFAULT_MAX_DECOMPRESSED
from pbc_formation.core.dynamics import quaternion_yaw
from pbc_formation.core.formation import formation_error, laplacian, potential
from pbc_formation.core.scenario import mean_error_start
from pbc_formation.core.textfmt import number, seconds

__all__ = ['analyze_bag', 'summary_table', 'summary_text', 'BagRun']

_LAST_WINDOW = 5.0   # s, window of the mean formation error


def _find_topic(topics, suffix: str):
    hits = sorted((t for t in topics if t == suffix or t.endswith('/' + suffix.lstrip('/'))),
                  key=len)
    return hits[0] if hits else None


def _listed(info, name, bag, item, what):
    """The run info list ``name`` (a JSON list, or items separated by commas), each item
    read by ``item``; None when absent or empty."""
    text = info.get(name)
    if text is None or text == '':
        return None
    try:
        return [item(v) for v in (json.loads(text) if text.strip().startswith('[')
                                  else text.split(','))]
    except (ValueError, TypeError):
        raise BagError(f'{bag}: run info {name}={text!r} is not a list of {what}') from None


def _floats(info, name, bag):
    value = _listed(info, name, bag, float, 'numbers')
    return None if value is None else np.asarray(value, dtype=float)


def _edge(item) -> tuple:
    """(i, j) of an edge: [i, j] (JSON) or 'i-j' / 'i:j'."""
    a, b = item.replace(':', '-').split('-') if isinstance(item, str) else item
    return int(a), int(b)


def _float(text, default=None):
    try:
        return float(text)
    except (TypeError, ValueError):
        return default


def _ns(time) -> int:
    """Integer nanoseconds of a builtin_interfaces/Time."""
    return time.sec * 1_000_000_000 + time.nanosec


def _planar(pose) -> tuple:
    """(x, y, yaw) of a geometry_msgs/Pose."""
    q = pose.orientation
    return pose.position.x, pose.position.y, quaternion_yaw(q.x, q.y, q.z, q.w)


class BagRun:
    """The decoded series of one bag (arrays shaped (K,) or (K, N)); see the module doc."""

    def __init__(self, path, max_decompressed: int = DEFAULT_MAX_DECOMPRESSED):
        self.path = Path(path)
        with BagReader(path, max_decompressed=max_decompressed) as reader:
            self._load(reader)

    def _load(self, reader: BagReader) -> None:
        bag = self.path
        topics = reader.topics
        self.topic_info = {n: {'type': t.type, 'count': t.count} for n, t in topics.items()}
        self.run_info = info = reader.run_info
        mocap = _find_topic(topics, 'mocap/poses')
        pose_topics = {}
        if mocap is None or topics[mocap].count == 0:
            # a real mocap driver: one PoseStamped topic per rigid body, frames by stamp
            robots = [r for r in info.get('robots', '').split(',') if r]
            pose_topics = {_find_topic(topics, f'{r}/pose'): i for i, r in enumerate(robots)}
            if not robots or None in pose_topics or any(
                    topics[t].count == 0 for t in pose_topics):
                what = 'no mocap/poses topic' if mocap is None else f'{mocap} is empty'
                raise BagError(
                    f'{bag}: {what} and no <robot>/pose topic for every robot of the run '
                    f'info, needed for the analysis (the bag has {len(topics)} topics: '
                    f'{", ".join(sorted(topics)[:8])}{", ..." if len(topics) > 8 else ""})')
            mocap = None
        energy = (_find_topic(topics, 'sim/energy') or _find_topic(topics, 'formation/energy'))
        theta = _find_topic(topics, 'formation/theta_hat')
        diag = _find_topic(topics, 'formation/diagnostics')
        clock = '/clock' if '/clock' in topics else None
        self.energy_topic = energy
        wanted = [t for t in (mocap, energy, theta, diag, clock) if t] + list(pose_topics)
        reader.require_cdr(wanted)
        scanned = reader.scan(with_data=wanted)
        log_times = {n: v[0] for n, v in scanned.items()}

        def decoded(topic):
            """The messages of ``topic`` (None: none), decoded one at a time."""
            return (reader.deserialize(data, topic) for data in scanned[topic][1]) if topic \
                else ()
        frames, stamps = [], []
        for msg in decoded(mocap):
            stamps.append(_ns(msg.header.stamp))
            frames.append([_planar(p) for p in msg.poses])
        arrays = {}      # the Float64MultiArray series: rows, the first layout's labels
        for topic in (energy, theta):
            rows, labels = [], None
            for msg in decoded(topic):
                rows.append(list(msg.data))
                if labels is None and msg.layout.dim:
                    labels = msg.layout.dim[0].label.split(',')
            arrays[topic] = rows, labels or []
        last_diag = {}
        for msg in decoded(diag):
            for status in msg.status:
                if status.name == 'pbc_formation/controller':
                    last_diag = {kv.key: kv.value for kv in status.values}
        clock_log = log_times.get(clock, np.zeros(0, np.int64))
        clock_val = np.asarray([_ns(m.clock) for m in decoded(clock)], dtype=np.int64)
        per_robot: dict[int, dict] = {}
        for topic, i in pose_topics.items():
            for msg in decoded(topic):
                per_robot.setdefault(_ns(msg.header.stamp), {})[i] = _planar(msg.pose)
        if pose_topics:
            n = len(pose_topics)
            for stamp in sorted(per_robot):
                if len(per_robot[stamp]) == n:     # frames with every robot only
                    stamps.append(stamp)
                    frames.append([per_robot[stamp][i] for i in range(n)])
            if not frames:
                raise BagError(f'{bag}: the per-robot pose topics share no time stamp; '
                               'cannot assemble mocap frames')
        self.pose_source = mocap or 'per-robot pose topics'
        sizes = {len(f) for f in frames}
        if len(sizes) != 1 or 0 in sizes:
            raise BagError(f'{bag}: {mocap} frames have varying or zero robot counts '
                           f'{sorted(sizes)}')
        arr = np.asarray(frames, dtype=float)           # (K, N, 3)
        order = np.argsort(np.asarray(stamps), kind='stable')
        arr = arr[order]
        stamps = np.asarray(stamps, dtype=np.int64)[order]
        if _float(info.get('t0')) is not None:
            self.t0_ns = int(round(_float(info['t0']) * 1e9))
        elif info.get('mode') == 'lockstep':
            self.t0_ns = 0            # lock-step sim time starts at 0 (frame k at k / rate)
        else:
            self.t0_ns = int(stamps[0])
        self.t = (stamps - self.t0_ns) / 1e9
        self.x, self.y, self.th = arr[:, :, 0], arr[:, :, 1], arr[:, :, 2]
        n = self.x.shape[1]
        (en_val, en_labels), (th_val, th_labels) = arrays[energy], arrays[theta]
        en_log, th_log = log_times.get(energy, ()), log_times.get(theta, ())
        # robot names: the run info, else the controller's diagnostics, else the labels of
        # formation/theta_hat; None (unknown) when none of them names n robots
        candidates = [info.get('robots', ''), last_diag.get('robots', ''),
                      ','.join(th_labels)]
        named = ([r for r in c.split(',') if r] for c in candidates)
        self.robots = next((names for names in named if len(names) == n), None)
        self.n_robots = n
        self.scheme = info.get('scheme') or last_diag.get('scheme') or None

        def to_t(logs):
            logs = np.asarray(logs, dtype=np.int64)
            if len(clock_log):
                idx = np.searchsorted(clock_log, logs, side='right') - 1
                sim = clock_val[np.clip(idx, 0, len(clock_val) - 1)]
            else:
                sim = logs
            return (sim - self.t0_ns) / 1e9

        self.rates = {}
        for name, logs in log_times.items():
            tt = to_t(logs)
            span = float(tt[-1] - tt[0]) if len(tt) > 1 else 0.0
            self.rates[name] = (len(tt) - 1) / span if span > 0 else 0.0
        self.energy_labels = en_labels
        self.energy_t = to_t(en_log)
        self.energy = np.asarray(en_val, dtype=float) if en_val else np.zeros((0, 0))
        self.theta_t = to_t(th_log)
        self.theta_hat = np.asarray(th_val, dtype=float) if th_val else None
        self.diagnostics = last_diag
        self.k_s = _float(info.get('k_s'))
        self.phi_stop = _float(info.get('phi_stop'))
        self.ox = _floats(info, 'offsets_x', bag)
        self.oy = _floats(info, 'offsets_y', bag)
        self.edges = _listed(info, 'edges', bag, _edge, 'i-j pairs')
        self.theta_true = _floats(info, 'theta_true', bag)
        for name in ('ox', 'oy', 'theta_true'):
            value = getattr(self, name)
            if value is not None and len(value) != n:
                raise BagError(f'{bag}: run info {name} has {len(value)} values for {n} robots')

    # -- derived series ----------------------------------------------------------------------

    def energy_column(self, label: str):
        if label in self.energy_labels:
            return self.energy[:, self.energy_labels.index(label)]
        return None

    @property
    def has_geometry(self) -> bool:
        return self.ox is not None and self.oy is not None

    def phi_mocap(self):
        """phi(s) of every mocap frame (5.3) [J], or None without k_s, offsets or edges."""
        if not (self.has_geometry and self.edges is not None and self.k_s is not None):
            return None
        lap = laplacian(self.x.shape[1], self.edges)
        return potential(self.x, self.y, self.ox, self.oy, lap, self.k_s)

    def formation_error(self):
        """Formation error of every mocap frame [m] (translation removed)."""
        if not self.has_geometry:
            return None
        return formation_error(self.x, self.y, self.ox, self.oy)

    def trace(self) -> dict:
        """The trace dict of :func:`pbc_formation.bag.plots.plot_run`."""
        phi_t, phi = self.t, self.phi_mocap()
        col = self.energy_column('phi')
        if col is not None:
            phi_t, phi = self.energy_t, col
        if phi is None:
            raise BagError(f'{self.path}: no phi series (no energy topic and no k_s/offsets/'
                           'edges in the run info)')
        V, D = self.energy_column('V'), self.energy_column('dissipated')
        trace = {'t': self.t, 'x': self.x, 'y': self.y, 'th': self.th,
                 'phi_t': phi_t, 'phi': phi, 'phi_stop': self.phi_stop,
                 'robots': self.robots, 'edges': self.edges or [],
                 'theta_true': self.theta_true, 'error': self.formation_error(),
                 'title': f"{self.scheme.upper() if self.scheme else 'scheme unknown'}, U = "
                          f"{number(self.run_info.get('uncertainty'))}, {self.path.name}"}
        if self.theta_hat is not None and self.theta_hat.ndim == 2 and \
                self.theta_hat.shape[1] == self.x.shape[1]:
            trace['theta_hat'], trace['theta_t'] = self.theta_hat, self.theta_t
        if V is not None and D is not None:
            trace['V'], trace['D'], trace['energy_t'] = V, D, self.energy_t
            trace['residual'] = self.energy_column('residual')
        return trace


def analyze_bag(path, run: BagRun | None = None) -> dict:
    """The summary dict of one bag (see the module docstring)."""
    run = run or BagRun(path)
    info = run.run_info
    phi_stop = run.phi_stop
    phi_m = run.phi_mocap()
    phi_e = run.energy_column('phi')
    t_conv, source = None, None
    t, phi, where = (run.t, phi_m, 'mocap') if phi_m is not None else (
        run.energy_t, phi_e, run.energy_topic)
    if phi_stop is not None and phi is not None:
        hit = np.nonzero(phi <= phi_stop)[0]
        t_conv, source = (float(t[hit[0]]) if len(hit) else None), where
    err = run.formation_error()
    duration = float(run.t[-1])
    mean_last = mean_err = None
    if err is not None:
        window = run.t >= duration - _LAST_WINDOW
        mean_last = float(np.mean(err[window]))
        mean_err = float(np.mean(err[run.t >= mean_error_start(duration) - 1e-9]))
    stopped = str(run.diagnostics.get('stopped', '')).lower()
    energy = None
    V, D, R = (run.energy_column(k) for k in ('V', 'dissipated', 'residual'))
    if V is not None and D is not None and len(V):
        residual = R if R is not None else V - V[0] + D
        energy = {'source': run.energy_topic, 'V0': float(V[0]), 'V_final': float(V[-1]),
                  'dissipated': float(D[-1]), 'residual': float(residual[-1]),
                  'max_leak': float(max(np.max(residual), 0.0))}
    switches = run.diagnostics.get('switches')
    theta_hat = None
    if run.theta_hat is not None and len(run.theta_hat):
        theta_hat = [float(v) for v in run.theta_hat[-1]]
    phi_final = float(phi_m[-1]) if phi_m is not None else (
        float(phi_e[-1]) if phi_e is not None and len(phi_e) else None)
    return {
        'bag': str(run.path),
        'scheme': run.scheme,
        'uncertainty': _float(info.get('uncertainty') or run.diagnostics.get('uncertainty'),
                              info.get('uncertainty')),
        'seed': int(info['seed']) if str(info.get('seed', '')).lstrip('-').isdigit() else None,
        'robots': run.robots,
        'n_robots': run.n_robots,
        'pose_source': run.pose_source,
        'duration': duration,
        'phi_stop': phi_stop,
        'reached': t_conv is not None,
        'converged': t_conv is not None and stopped != 'false',
        't_conv': t_conv,
        't_conv_source': source,
        'phi_final': phi_final,
        'formation_error_m': float(err[-1]) if err is not None else None,
        'mean_error_last5_m': mean_last,
        'mean_error_m': mean_err,
        'switches': int(switches) if switches not in (None, '') and
        str(switches).isdigit() else None,
        'theta_hat_final': theta_hat,
        'theta_true': None if run.theta_true is None else [float(v) for v in run.theta_true],
        'energy': energy,
        'topics': {name: {'type': t['type'], 'count': t['count'],
                          'rate_hz': round(run.rates.get(name, 0.0), 3)}
                   for name, t in sorted(run.topic_info.items())},
    }


def _fmt(value, spec='.4g', scale=1.0, unit=''):
    if isinstance(value, int) and not isinstance(value, bool) and scale == 1.0:
        spec = 'd'                                   # counts: every digit
    return number(value, spec, unit, missing='-', scale=scale)


def summary_text(s: dict) -> str:
    """Human-readable summary of one bag."""
    if s['reached']:
        conv = f"yes, t_conv = {seconds(s['t_conv'])} ({s['t_conv_source']})"
    else:
        conv = 'no' if s['phi_stop'] is not None else 'unknown (no phi_stop in the bag)'
    if s['phi_stop'] is not None:
        conv += '; converged (stopped): ' + ('yes' if s['converged'] else 'no')
    robots = ','.join(s['robots']) if s['robots'] else f"{s['n_robots']} (names unknown)"
    lines = [f"{s['bag']}: scheme {s['scheme'] or 'unknown'}  uncertainty "
             f"{number(s['uncertainty'], '+.2f')}  seed {number(s['seed'], 'd')}  robots "
             f"{robots}  duration {seconds(s['duration'], 'unknown')}",
             (f"reached (phi <= {number(s['phi_stop'], '.3g', 'J')}): {conv}"
              if s['phi_stop'] is not None else f'reached: {conv}'),
             f"phi_final {number(s['phi_final'], '.3e', 'J')}  formation error "
             f"{number(s['formation_error_m'], '.3f', 'mm', scale=1000)}  mean over last 5 s "
             f"{number(s['mean_error_last5_m'], '.3f', 'mm', scale=1000)}  mean_error_m "
             f"{number(s['mean_error_m'], '.3f', 'mm', scale=1000)}  switches "
             f"{number(s['switches'], 'd')}"]
    if s['theta_hat_final'] is not None:
        true = s['theta_true'] or [None] * len(s['theta_hat_final'])
        lines.append('Theta_hat / Theta: ' + '  '.join(
            f'{h:.4f}/{number(t, ".4f")}' for h, t in zip(s['theta_hat_final'], true)))
    e = s['energy']
    if e:
        lines.append(f"energy ({e['source']}): V0 {e['V0']:.4g} J  V_final {e['V_final']:.4g}"
                     f" J  dissipated {e['dissipated']:.4g} J  residual {e['residual']:+.3g} J"
                     f"  max leak {e['max_leak']:.3g} J")
    lines.append('topics:')
    width = max(len(n) for n in s['topics'])
    for name, t in s['topics'].items():
        lines.append(f"  {name.ljust(width)}  {t['count']:8d}  {t['rate_hz']:9.2f} Hz  "
                     f"{t['type']}")
    return '\n'.join(lines)


_ROWS = [('scheme', 'scheme', None), ('uncertainty', 'uncertainty', None),
         ('robots', 'n_robots', None), ('duration [s]', 'duration', '.3f'),
         ('reached', 'reached', None), ('converged', 'converged', None),
         ('t_conv [s]', 't_conv', '.3f'),
         ('phi_final [J]', 'phi_final', '.3e'),
         ('terminal error [mm]', 'formation_error_m', '.3f'),
         ('mean error last 5 s [mm]', 'mean_error_last5_m', '.3f'),
         ('mean error [mm]', 'mean_error_m', '.3f'),
         ('switches', 'switches', None),
         ('energy residual [J]', lambda s: s['energy']['residual'] if s['energy'] else None,
          '+.3g'),
         ('messages', lambda s: sum(t['count'] for t in s['topics'].values()), None)]


def _at(values, i):
    return values[i] if values and i < len(values) else None


def summary_table(summaries: list[dict]) -> str:
    """Side-by-side table of several bag summaries (one column per bag)."""
    cols = [[Path(s['bag']).name for s in summaries]]
    names = ['bag']
    for label, key, spec in _ROWS:
        names.append(label)
        row = []
        for s in summaries:
            value = key(s) if callable(key) else s[key]
            scale = 1000 if '[mm]' in label else 1.0
            row.append(_fmt(value, spec, scale) if spec and isinstance(value, (int, float))
                       and not isinstance(value, bool) else _fmt(value))
        cols.append(row)
    n_theta = max((len(s['theta_hat_final'] or []) for s in summaries), default=0)
    for i in range(n_theta):
        names.append(f'Theta_hat/Theta {i + 1}')
        cols.append([f'{_fmt(_at(s["theta_hat_final"], i), ".4f")}/'
                     f'{_fmt(_at(s["theta_true"], i), ".4f")}' for s in summaries])
    width0 = max(len(n) for n in names)
    widths = [max(len(c[j]) for c in cols) for j in range(len(summaries))]
    lines = []
    for name, row in zip(names, cols):
        lines.append(name.ljust(width0) + '  ' + '  '.join(
            v.rjust(w) for v, w in zip(row, widths)))
        if name == 'bag':
            lines.append('-' * width0 + '  ' + '  '.join('-' * w for w in widths))
    return '\n'.join(lines)

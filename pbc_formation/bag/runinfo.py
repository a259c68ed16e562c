"""The run information stored in a bag (MCAP metadata ``pbc_formation``, metadata.yaml
``custom_data``): a flat string map, so any MCAP / rosbag2 tool shows it.

Keys: ``scheme``, ``uncertainty``, ``seed``, ``config_file``, ``robots`` (comma-joined),
``k_s`` [N/m], ``phi_stop`` [J], ``offsets_x``, ``offsets_y`` [m] (comma-joined),
``edges`` ('i-j,...'), ``theta_true`` [kg m] (comma-joined), ``control_rate`` [Hz], ``mode``.
Whoever starts the recorder passes some of them; :func:`complete_run_info` fills the rest from
the configuration file (``config_file`` or ``config``), so that a bag stays self-contained when
the file changes later.
"""

from __future__ import annotations

from typing import Mapping

from pbc_formation.core.config import load_config

__all__ = ['complete_run_info', 'run_info_from_config']

_GEOMETRY = ('robots', 'k_s', 'phi_stop', 'offsets_x', 'offsets_y', 'edges', 'theta_true')
#: the keys that choose the configuration file's scenario, and their types
_OVERRIDES = (('scheme', str), ('uncertainty', float), ('seed', int))


def _join(values) -> str:
    return ','.join(repr(float(v)) for v in values)


def run_info_from_config(cfg) -> dict:
    """Run information of a :class:`pbc_formation.core.config.Config`."""
    gains = cfg.gains()
    return {'scheme': cfg.scheme, 'uncertainty': repr(float(cfg.values['uncertainty'])),
            'seed': str(cfg.values['seed']), 'robots': ','.join(cfg.fleet.names),
            'k_s': repr(float(gains.k_s)), 'phi_stop': repr(float(gains.phi_stop)),
            'offsets_x': _join(cfg.formation.ox), 'offsets_y': _join(cfg.formation.oy),
            'edges': ','.join(f'{i}-{j}' for i, j in cfg.formation.edges),
            'theta_true': _join(cfg.fleet.theta),
            'control_rate': repr(float(cfg.values['control_rate']))}


def complete_run_info(info: Mapping | None) -> dict:
    """``info`` as strings, with the missing keys filled from its configuration file.

    The given values win; a file that cannot be read leaves the map as given (the analysis
    then reports what it lacks).
    """
    out = {str(k): str(v) for k, v in (info or {}).items() if v is not None}
    path = out.get('config_file') or out.get('config')
    if not path or all(k in out for k in _GEOMETRY):
        return out
    out.setdefault('config_file', path)
    try:
        cfg = load_config(path, **{key: kind(out[key]) for key, kind in _OVERRIDES
                                   if out.get(key)})
    except Exception:  # noqa: BLE001 - optional enrichment; the analysis names what is missing
        return out
    for key, value in run_info_from_config(cfg).items():
        out.setdefault(key, value)
    return out

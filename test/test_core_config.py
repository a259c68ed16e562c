"""Configuration loading and the rejection of malformed files and flags (acceptance 7)."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from pbc_formation.cli import main
from pbc_formation.core import config as cfgmod
from pbc_formation.core.config import NODE_NAMES, PARAMETERS, load_config
from pbc_formation.core.errors import ConfigError
from pbc_formation.nodes.schema import FILE_PARAMETERS, NODE_PARAMETERS, NodeSettings

from bad_input_cases import BAD_FILES, apply_change, case_id

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / 'config' / 'thesis_sim.yaml'
EXP = ROOT / 'config' / 'thesis_experiment.yaml'


def _write(tmp_path, params, name='bad.yaml'):
    path = tmp_path / name
    path.write_text(yaml.safe_dump({'/**': {'ros__parameters': params}}))
    return path


def _base():
    return yaml.safe_load(SIM.read_text())['/**']['ros__parameters']


def test_shipped_configs_load():
    cfg = load_config(SIM)
    assert cfg.fleet.n == 4 and cfg.substeps == 5
    np.testing.assert_allclose(cfg.fleet.theta, [0.67, 0.85, 0.408, 0.315])
    np.testing.assert_allclose(cfg.estimates(0.8).theta, 0.2 * cfg.fleet.theta)
    np.testing.assert_allclose(cfg.estimates(-0.8).mass, 1.8 * cfg.fleet.mass)
    assert cfg.gains('apbvc').k_s == 500 and cfg.gains('rpbsc').k_s == 200
    assert cfg.gains('apbvc').phi_stop == 1e-5 and cfg.gains('pbsc').phi_stop == 2e-5
    exp = load_config(EXP)
    assert exp.fleet.n == 3
    np.testing.assert_allclose(exp.fleet.gear_ratio, [51, 18, 18])
    assert exp.gains('apbvc').k_s == 65 and exp.gains('rpbsc').k_s == 75
    assert exp.values['mocap.position_noise'] == 0.0005


def test_explicit_estimates_override_uncertainty(tmp_path):
    p = _base()
    p['estimated_theta'] = [0.5, 0.5, 0.5, 0.5]
    cfg = load_config(_write(tmp_path, p))
    np.testing.assert_allclose(cfg.estimates().theta, 0.5)
    np.testing.assert_allclose(cfg.estimates().mass, 0.2 * cfg.fleet.mass)


def test_every_parameter_documented():
    for p in FILE_PARAMETERS.values():
        assert p.description, p.name
        assert p.allowed()


@pytest.mark.parametrize('change,name', BAD_FILES, ids=[case_id(c) for c in BAD_FILES])
def test_malformed_file_rejected(tmp_path, change, name, capsys):
    path = _write(tmp_path, apply_change(_base(), change))
    with pytest.raises(ConfigError) as info:
        load_config(path, schema=FILE_PARAMETERS)      # what simulate, run and the nodes read
    assert info.value.name == name
    assert 'allowed' in str(info.value)
    # the CLI, headless and node suite: exit status 2, one line naming the parameter, its
    # value and what is allowed, no traceback (run validates before any node starts)
    for command in ('simulate', 'run'):
        rc = main([command, '--config', str(path), '--duration', '0.1'])
        err = capsys.readouterr().err.strip()
        assert rc == 2, command
        assert err == f'pbc-formation: error: {info.value}', command


def test_unknown_key_suggests_closest(tmp_path):
    p = _base()
    p['time_varying'] = {**p['time_varying'], 'gama': 3.0}
    with pytest.raises(ConfigError, match="did you mean 'time_varying.gamma'"):
        load_config(_write(tmp_path, p))


@pytest.mark.parametrize('text', ['', 'not: [valid', '- a\n- b\n', 'foo: {ros__parameters: {}}',
                                  "'/**': {params: {}}"])
def test_malformed_yaml_rejected(tmp_path, text, capsys):
    path = tmp_path / 'x.yaml'
    path.write_text(text)
    assert main(['simulate', '--config', str(path)]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and 'Traceback' not in err


BAD_FLAGS = [
    ['--scheme', 'lqr'], ['--uncertainty', 'high'], ['--uncertainty', '1.0'],
    ['--uncertainty', 'nan'], ['--seed', '-3'], ['--seed', 'x'], ['--duration', '0'],
    ['--duration', 'inf'], ['--bogus'],
]


@pytest.mark.parametrize('flags', BAD_FLAGS)
def test_malformed_flags_rejected(flags):
    proc = subprocess.run([sys.executable, '-m', 'pbc_formation.cli', 'simulate', '--config',
                           str(SIM), *flags], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert 'Traceback' not in proc.stderr
    assert lines[-1].startswith('pbc-formation') and flags[0].lstrip('-') in lines[-1] or \
        flags[0] in lines[-1] or flags[-1] in lines[-1]


def test_missing_config_file(capsys):
    assert main(['simulate', '--config', '/nonexistent/x.yaml']) == 2
    assert '--config' in capsys.readouterr().err


def test_simulate_json_fields(capsys):
    assert main(['simulate', '--config', str(SIM), '--duration', '0.5', '--json']) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ('scheme', 'uncertainty', 'seed', 'duration', 'converged', 't_conv', 'phi_final',
                'formation_error_m', 'switches', 'theta_hat_final', 'theta_true', 'energy',
                'wall_s'):
        assert key in out
    assert set(out['energy']) >= {'V0', 'V_final', 'dissipated', 'residual', 'max_leak'}
    assert out['scheme'] == 'apbvc' and out['duration'] == 0.5 and out['t_conv'] is None


def test_node_parameters_are_the_names_core_passes_through(tmp_path):
    """The nodes declare their own parameters; the core table knows only their names, and a
    core reader (sweep, tune) keeps them as given, while the whole schema checks them."""
    assert set(NODE_PARAMETERS) == NODE_NAMES and not NODE_NAMES & set(PARAMETERS)
    assert FILE_PARAMETERS == {**PARAMETERS, **NODE_PARAMETERS}
    p = _base()
    p['lockstep'] = 1
    path = _write(tmp_path, p)
    assert load_config(path).values['lockstep'] == 1       # not the core's to judge
    with pytest.raises(ConfigError, match='^lockstep: invalid value 1'):
        load_config(path, schema=FILE_PARAMETERS)
    # an unknown name: the same message with either schema (closest of every known name)
    p = _base()
    p['lockstp'] = True
    path = _write(tmp_path, p, 'typo.yaml')
    texts = set()
    for schema in (None, FILE_PARAMETERS):
        with pytest.raises(ConfigError) as info:
            load_config(path, schema=schema)
        texts.add(str(info.value))
    assert texts == {"lockstp: invalid value True; allowed: a known parameter (did you mean "
                     "'lockstep'?)"}


def test_typed_views_built_once():
    cfg = load_config(EXP, schema=FILE_PARAMETERS)
    v = cfg.values
    assert cfg.timing == cfgmod.Timing(240.0, 1000.0, 40.0, 0, 1 / 240.0, 5)
    assert (cfg.control_period, cfg.substeps) == (1 / 240.0, 5)
    assert cfg.sensor.position_noise == v['mocap.position_noise'] == 0.0005
    assert cfg.sensor.velocity_source == 'differentiate' and cfg.sensor.velocity_window == 8
    assert cfg.actuator.wheel_torque_limit == 1.5 and cfg.actuator.output == 'effort'
    assert cfg['driver.torque_constant'] == cfg.actuator.torque_constant == 0.1
    with pytest.raises(AttributeError):        # frozen
        cfg.timing.control_rate = 100.0
    assert cfg.gains() is cfg.gains('apbvc') and cfg.gains('rpbsc') is cfg.gains('rpbsc')
    assert cfg.gains('rpbsc').k_s == 75.0
    # a new Config (an override) builds its own
    other = cfg.with_overrides(**{'time_varying.k_s': 70.0})
    assert other.gains().k_s == 70.0 and cfg.gains().k_s == 65.0
    assert other.schema is FILE_PARAMETERS
    st = NodeSettings.from_values(v)
    assert st.sync_tolerance == 0.002 and st.mocap_bodies == ('large', 'small1', 'small2')
    assert st.watchdog_periods == 2.0 and st.pose_input == 'array'


def _count_checks(monkeypatch):
    """{parameter: times Param.check ran for it}."""
    seen = {}
    check = cfgmod.Param.check

    def counted(self, value):
        seen[self.name] = seen.get(self.name, 0) + 1
        return check(self, value)
    monkeypatch.setattr(cfgmod.Param, 'check', counted)
    return seen


def test_node_checks_each_value_once(ctx, monkeypatch):
    """A node checks each given value once at start (the file's and the overrides') and once
    per live change (in-process set_parameters and the services take the same path)."""
    from rclpy.parameter import Parameter

    from pbc_formation.nodes.controller import ControllerNode
    seen = _count_checks(monkeypatch)
    node = ControllerNode(context=ctx, parameter_overrides=[
        Parameter('config_file', value=str(SIM)),
        Parameter('time_varying.k_s', value=400.0)])
    try:
        assert seen['time_varying.k_s'] == 2     # the file's value and the override
        assert seen['switching.k_s'] == 1        # the file's value
        assert seen.get('time_varying.gamma', 0) == 1
        assert node.cfg.gains('apbvc').k_s == 400.0
        seen.clear()
        res = node.set_parameters([Parameter('time_varying.k_s', value=300.0)])[0]
        assert res.successful and seen == {'time_varying.k_s': 1}
        assert node.cfg.gains().k_s == 300.0
        seen.clear()
        res = node.set_parameters([Parameter('time_varying.k_s', value=-1.0)])[0]
        assert not res.successful and seen == {'time_varying.k_s': 1}
        assert res.reason.startswith('time_varying.k_s: invalid value -1.0; allowed: a number')
        assert node.cfg.gains().k_s == 300.0
    finally:
        node.destroy_node()


@pytest.mark.parametrize('scope', ['theta', 'parameters'])
def test_driver_nominal_model_is_the_controllers(ctx, scope):
    """The velocity-mode driver integrates with the controller's estimates (one builder,
    estimates_from_values): uncertainty_scope included."""
    from rclpy.parameter import Parameter

    from pbc_formation.nodes.driver import DriverNode
    vel = ROOT / 'config' / 'thesis_experiment_velocity.yaml'
    cfg = load_config(vel, uncertainty_scope=scope)
    drv = DriverNode(context=ctx, namespace='/small1', parameter_overrides=[
        Parameter('config_file', value=str(vel)), Parameter('uncertainty_scope', value=scope)])
    try:
        i = cfg.fleet.names.index('small1')
        est = cfg.estimates()
        assert drv.integrator.theta == est.theta[i] and drv.integrator.mass == est.mass[i]
        u = cfg.values['uncertainty']
        f = (1 - u) ** 2 if scope == 'parameters' else 1 - u
        assert drv.integrator.theta == pytest.approx(f * cfg.fleet.theta[i])
    finally:
        drv.destroy_node()

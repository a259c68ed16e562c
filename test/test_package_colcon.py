"""Build pbc_formation with colcon as an ament_python package and check the install tree.

The package sources are copied into a temporary workspace ``src/pbc_formation`` and built
with the colcon of the running interpreter's environment (``.venv``). The checks are what
``ros2 run`` and ``ros2 launch`` rely on: executables in ``lib/<pkg>``, ``package.xml`` and
the parameter files in ``share/<pkg>``, and the ament index marker.
"""

import os
from pathlib import Path
import shutil
import subprocess
import sys

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGE = 'pbc_formation'
EXECUTABLES = ('pbc-formation', 'simulator', 'controller', 'driver')
SOURCES = ('package.xml', 'setup.py', 'setup.cfg', 'resource', 'pbc_formation', 'config')
BUILD_TIMEOUT_S = 60.0
RUN_TIMEOUT_S = 30.0


def _colcon() -> str | None:
    """Return the colcon next to the running interpreter, else the one on PATH, else None."""
    beside = Path(sys.executable).parent / 'colcon'
    if beside.is_file() and os.access(beside, os.X_OK):
        return str(beside)
    return shutil.which('colcon')


def _clean_env(**overrides: str) -> dict[str, str]:
    """Return os.environ without Python/ament search paths that could leak in, plus overrides."""
    env = {k: v for k, v in os.environ.items()
           if k not in ('PYTHONPATH', 'AMENT_PREFIX_PATH', 'COLCON_PREFIX_PATH')}
    env.update(overrides)
    return env


def _tail(text: str, lines: int = 40) -> str:
    return '\n'.join(text.splitlines()[-lines:])


@pytest.fixture(scope='module')
def colcon_install(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Build a copy of the package with colcon; return the package's install prefix."""
    colcon = _colcon()
    if colcon is None:
        pytest.skip('colcon is not installed (pip install colcon-core colcon-ros '
                    'colcon-python-setup-py)')
    ws = tmp_path_factory.mktemp('colcon_ws')
    src = ws / 'src' / PACKAGE
    src.mkdir(parents=True)
    ignore = shutil.ignore_patterns('__pycache__', '*.pyc', '*.egg-info')
    for name in SOURCES:
        source = REPO / name
        if source.is_dir():
            shutil.copytree(source, src / name, ignore=ignore)
        elif source.is_file():
            shutil.copy2(source, src / name)
    env = _clean_env(COLCON_HOME=str(ws / 'colcon_home'))
    proc = subprocess.run(
        [colcon, '--log-base', 'log', 'build', '--base-paths', 'src',
         '--install-base', 'install', '--build-base', 'build'],
        cwd=ws, env=env, stdin=subprocess.DEVNULL, capture_output=True, text=True,
        timeout=BUILD_TIMEOUT_S)
    assert proc.returncode == 0, (
        f'colcon build failed ({proc.returncode}):\n{_tail(proc.stdout)}\n{_tail(proc.stderr)}')
    prefix = ws / 'install' / PACKAGE
    assert prefix.is_dir(), f'no isolated install prefix {prefix}'
    return prefix


def _site_packages(prefix: Path) -> Path:
    found = sorted(prefix.glob('lib/python3*/site-packages'))
    assert len(found) == 1, f'expected one site-packages under {prefix}, found {found}'
    return found[0]


def test_executables_installed_in_lib_package(colcon_install: Path) -> None:
    lib = colcon_install / 'lib' / PACKAGE
    for name in EXECUTABLES:
        exe = lib / name
        assert exe.is_file(), f'{exe} missing (setup.cfg install_scripts?)'
        assert os.access(exe, os.X_OK), f'{exe} is not executable'


def test_share_has_package_xml_and_config(colcon_install: Path) -> None:
    share = colcon_install / 'share' / PACKAGE
    assert (share / 'package.xml').is_file()
    for pattern in ('*.yaml', '*.json'):     # parameter files, the Foxglove layout
        expected = {p.name for p in (REPO / 'config').glob(pattern)}
        assert expected, f'no config/{pattern} in the source tree'
        installed = {p.name for p in (share / 'config').glob(pattern)}
        assert installed == expected
    marker = colcon_install / 'share' / 'ament_index' / 'resource_index' / 'packages' / PACKAGE
    assert marker.is_file()


def test_host_only_dds_profile_installed(colcon_install: Path, tmp_path: Path) -> None:
    """The Fast DDS profile of the host-only default: in share/ and where the policy points
    (next to pbc_formation/nodes/dds.py in the installed package), both the source's."""
    source = (REPO / 'pbc_formation' / 'nodes' / 'host_only.xml').read_bytes()
    share = colcon_install / 'share' / PACKAGE / 'dds' / 'host_only.xml'
    assert share.is_file() and share.read_bytes() == source
    site = _site_packages(colcon_install)
    code = ('from pbc_formation.nodes import dds\n'
            'env = {}\n'
            'dds.apply_policy(env)\n'
            'print(env[dds.PROFILE_VARIABLE])\n')
    proc = subprocess.run(
        [sys.executable, '-c', code], cwd=tmp_path, env=_clean_env(PYTHONPATH=str(site)),
        stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=RUN_TIMEOUT_S)
    assert proc.returncode == 0, proc.stderr
    installed = Path(proc.stdout.strip())
    assert installed.is_relative_to(site), installed
    assert installed.read_bytes() == source


def test_ament_index_resolves_package(colcon_install: Path, tmp_path: Path) -> None:
    code = ('from ament_index_python.packages import get_package_prefix, '
            'get_package_share_directory\n'
            f'print(get_package_prefix({PACKAGE!r}))\n'
            f'print(get_package_share_directory({PACKAGE!r}))\n')
    proc = subprocess.run(
        [sys.executable, '-c', code], cwd=tmp_path,
        env=_clean_env(AMENT_PREFIX_PATH=str(colcon_install)),
        stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=RUN_TIMEOUT_S)
    assert proc.returncode == 0, proc.stderr
    prefix, share = proc.stdout.splitlines()[-2:]
    assert Path(prefix) == colcon_install
    assert Path(share) == colcon_install / 'share' / PACKAGE


def test_installed_cli_runs_from_install_tree(colcon_install: Path, tmp_path: Path) -> None:
    site = _site_packages(colcon_install)
    env = _clean_env(PYTHONPATH=str(site), AMENT_PREFIX_PATH=str(colcon_install))
    where = subprocess.run(
        [sys.executable, '-c', f'import {PACKAGE}; print({PACKAGE}.__file__)'],
        cwd=tmp_path, env=env, stdin=subprocess.DEVNULL, capture_output=True, text=True,
        timeout=RUN_TIMEOUT_S)
    assert where.returncode == 0, where.stderr
    assert Path(where.stdout.strip()).is_relative_to(site), where.stdout
    exe = colcon_install / 'lib' / PACKAGE / 'pbc-formation'
    proc = subprocess.run(
        [str(exe), '--help'], cwd=tmp_path, env=env, stdin=subprocess.DEVNULL,
        capture_output=True, text=True, timeout=RUN_TIMEOUT_S)
    assert proc.returncode == 0, f'{exe} --help failed:\n{proc.stdout}\n{proc.stderr}'
    assert proc.stdout.strip(), 'pbc-formation --help printed nothing'

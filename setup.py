from glob import glob
import os

from setuptools import Extension, find_packages, setup
from setuptools.command.build_ext import build_ext

package_name = 'pbc_formation'


class OptionalBuildExt(build_ext):
    """Build the C plant kernel if a compiler is there; else warn and go on.

    ``pbc_formation.core.dynamics`` falls back to the numpy integrator when the module is
    missing, so a failed build costs speed, never the install.
    """

    def run(self):
        try:
            super().run()
        except Exception as exc:  # no compiler, no Python headers, ...
            self._skip(exc)

    def build_extension(self, ext):
        try:
            super().build_extension(ext)
        except Exception as exc:
            self._skip(exc, ext.name)

    @staticmethod
    def _skip(exc, name='the C extension'):
        print(f'warning: not building {name} ({exc}); the numpy plant is used instead')


plant_kernel = Extension(
    'pbc_formation.core._plant', sources=['pbc_formation/core/_plant.c'],
    # no fused multiply-add: the kernel must round like the numpy integrator
    extra_compile_args=['-O2', '-ffp-contract=off', '-Wno-psabi'], optional=True)

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*', 'benchmarks', 'benchmarks.*']),
    data_files=[
        (os.path.join('share', 'ament_index', 'resource_index', 'packages'),
            [os.path.join('resource', package_name)]),
        (os.path.join('share', package_name), ['package.xml']),
        # parameter files and the Foxglove layout (config/foxglove_layout.json)
        (os.path.join('share', package_name, 'config'),
            sorted(glob('config/*.yaml') + glob('config/*.json'))),
        # the host-only Fast DDS profile (pbc_formation/nodes/dds.py), for `ros2 run` users
        # and other tools: FASTRTPS_DEFAULT_PROFILES_FILE=<share>/pbc_formation/dds/...
        (os.path.join('share', package_name, 'dds'), ['pbc_formation/nodes/host_only.xml']),
    ],
    # ... and next to the module that points Fast DDS at it (pip and colcon installs)
    package_data={'pbc_formation.nodes': ['host_only.xml']},
    ext_modules=[plant_kernel],
    cmdclass={'build_ext': OptionalBuildExt},
    python_requires='>=3.11',
    install_requires=['setuptools', 'numpy', 'pyyaml'],
    zip_safe=False,
    maintainer='pbc_formation maintainers',
    maintainer_email='pbc_formation@example.com',
    description='Passivity-based formation control of differential-drive robots on ROS 2.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'pbc-formation = pbc_formation.cli:main',
            'simulator = pbc_formation.nodes.simulator:main',
            'controller = pbc_formation.nodes.controller:main',
            'driver = pbc_formation.nodes.driver:main',
            'recorder = pbc_formation.cli:recorder_main',
            'replay = pbc_formation.cli:replay_main',
        ],
    },
)

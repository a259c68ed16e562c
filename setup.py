from glob import glob
import os

from setuptools import find_packages, setup

package_name = 'pbc_formation'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*', 'benchmarks', 'benchmarks.*']),
    data_files=[
        (os.path.join('share', 'ament_index', 'resource_index', 'packages'),
            [os.path.join('resource', package_name)]),
        (os.path.join('share', package_name), ['package.xml']),
        (os.path.join('share', package_name, 'config'), sorted(glob('config/*.yaml'))),
    ],
    python_requires='>=3.11',
    install_requires=['setuptools', 'numpy', 'pyyaml'],
    zip_safe=True,
    maintainer='pbc_formation maintainers',
    maintainer_email='pbc_formation@example.com',
    description='Passivity-based formation control of differential-drive robots on ROS 2.',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'pbc-formation = pbc_formation.cli:main',
            'simulator = pbc_formation.nodes.simulator:main',
            'controller = pbc_formation.nodes.controller:main',
            'driver = pbc_formation.nodes.driver:main',
            'recorder = pbc_formation.nodes.recorder:main',
            'replay = pbc_formation.nodes.replay:main',
        ],
    },
)

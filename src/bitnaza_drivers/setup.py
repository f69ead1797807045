"""Packaging of bitnaza_drivers (ament_python)."""
import glob
import os

from setuptools import find_packages, setup

package_name = 'bitnaza_drivers'
# The workspace keeps one config/ folder at its top; each package installs its own files.
config_dir = os.path.join(os.path.dirname(os.path.abspath(__file__)), '..', '..', 'config')
config_patterns = [
    'mti300_driver.yaml',
    'leg_can_driver.yaml',
    'mock_hardware.yaml',
    'legs.dbc',
    'courses/*.yaml',
]


def config_files(subdir=''):
    """Return the config files of this package in one config sub-folder."""
    found = []
    for pattern in config_patterns:
        if os.path.dirname(pattern) == subdir:
            found += sorted(glob.glob(os.path.join(config_dir, pattern)))
    # colcon requires data_files sources relative to the package folder.
    here = os.path.dirname(os.path.abspath(__file__))
    return [os.path.relpath(f, here) for f in found]


data_files = [
    ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
    ('share/' + package_name, ['package.xml']),
]
for sub in sorted({os.path.dirname(p) for p in config_patterns}):
    files = config_files(sub)
    if files:
        data_files.append((os.path.join('share', package_name, 'config', sub), files))

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=data_files,
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='BITNAZA controls team',
    maintainer_email='controls@bitnaza.example',
    description=(
        'MTi-300 IMU and leg CAN bus drivers, device emulators and the mock robot for BITNAZA.'),
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'mti300_driver = bitnaza_drivers.imu.mti300_node:main',
            'leg_can_driver = bitnaza_drivers.legs.leg_can_node:main',
            'mock_hardware = bitnaza_drivers.mock.mock_hardware_node:main',
            'mock_wire = bitnaza_drivers.mock.mock_wire:main',
            'mti300_emulator = bitnaza_drivers.mock.mti300_emulator:main',
            'leg_can_emulator = bitnaza_drivers.mock.can_emulator:main',
            'hardware_check = bitnaza_drivers.commissioning.hardware_check_cli:main'
        ],
    },
)

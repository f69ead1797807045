"""Packaging of bitnaza_posture (ament_python)."""
import glob
import os

from setuptools import find_packages, setup

package_name = 'bitnaza_posture'
# The workspace keeps one config/ folder at its top; each package installs its own files.
config_dir = os.path.join(os.path.dirname(os.path.abspath(__file__)), '..', '..', 'config')
config_patterns = [
    'funnel_controller.yaml',
    'impedance_controller.yaml',
    'posture_planner.yaml',
    'bringup.yaml',
    'fastdds_loopback.xml',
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
        'Posture planner, per-leg funnel force controllers and impedance baseline for BITNAZA.'),
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'funnel_controller = bitnaza_posture.funnel_controller_node:main',
            'impedance_controller = bitnaza_posture.impedance_controller_node:main',
            'posture_planner = bitnaza_posture.posture_planner_node:main',
            'bringup = bitnaza_posture.system.bringup:main',
            'experiments = bitnaza_posture.system.experiments:main',
            'leg_identify = bitnaza_posture.system.leg_identify:main'
        ],
    },
)

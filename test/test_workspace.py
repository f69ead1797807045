"""
The workspace contract: colcon sees three ament_python packages, installs every executable
where ``ros2 run`` looks and every config file under share/<pkg>/config, package.xml files
name real rosdep keys, and the PyPI side is pinned.
"""
import glob
import os
import re
import subprocess

import pytest
from catkin_pkg.package import parse_package

TOP = os.path.abspath(os.path.join(os.path.dirname(__file__), '..'))
INSTALL = os.path.join(TOP, 'install')
PACKAGES = ('bitnaza_msgs_py', 'bitnaza_posture', 'bitnaza_drivers')
EXECUTABLES = {
    'bitnaza_posture': ['funnel_controller', 'impedance_controller', 'posture_planner',
                        'bringup', 'experiments'],
    'bitnaza_drivers': ['mti300_driver', 'leg_can_driver', 'mock_hardware', 'mock_wire',
                        'mti300_emulator', 'leg_can_emulator'],
}
CONFIG_OWNER = {
    'funnel_controller.yaml': 'bitnaza_posture',
    'impedance_controller.yaml': 'bitnaza_posture',
    'posture_planner.yaml': 'bitnaza_posture',
    'bringup.yaml': 'bitnaza_posture',
    'mti300_driver.yaml': 'bitnaza_drivers',
    'leg_can_driver.yaml': 'bitnaza_drivers',
    'mock_hardware.yaml': 'bitnaza_drivers',
    'legs.dbc': 'bitnaza_drivers',
    'fastdds_loopback.xml': 'bitnaza_posture',
}
# rosdep keys and ROS package names the suite may depend on (all resolvable on Jazzy/noble;
# python3-cantools-pip is the rosdistro key for cantools).
KNOWN_DEPENDENCIES = {
    'rclpy', 'rcl_interfaces', 'sensor_msgs', 'std_msgs', 'std_srvs', 'geometry_msgs',
    'diagnostic_msgs', 'builtin_interfaces', 'ament_index_python', 'bitnaza_msgs_py',
    'bitnaza_drivers', 'python3-numpy', 'python3-can', 'python3-serial', 'python3-yaml',
    'python3-cantools-pip', 'python3-matplotlib', 'python3-pytest', 'python3-hypothesis',
    'rosgraph_msgs', 'python3-scipy', 'lifecycle_msgs',
}
# Lint runs once for the whole workspace (test/test_lint.py: flake8 and pep257 with the
# workspace settings), so no package declares ament_flake8 / ament_pep257.
UNUSED_LINT_DEPENDENCIES = {'ament_flake8', 'ament_pep257', 'ament_copyright'}


def test_colcon_identifies_three_ament_python_packages():
    result = subprocess.run(['colcon', 'list', '--base-paths', 'src'], cwd=TOP,
                            capture_output=True, text=True, check=True)
    found = {}
    for line in result.stdout.splitlines():
        name, path, kind = line.split('\t')
        found[name] = (path, kind)
    assert set(found) == set(PACKAGES)
    for name in PACKAGES:
        assert found[name] == (f'src/{name}', '(ros.ament_python)')


@pytest.mark.parametrize('package', sorted(EXECUTABLES))
def test_executables_installed_where_ros2_run_looks(package):
    assert os.path.isdir(INSTALL), 'run `make setup` (colcon build) first'
    for exe in EXECUTABLES[package]:
        path = os.path.join(INSTALL, package, 'lib', package, exe)
        assert os.path.isfile(path) and os.access(path, os.X_OK), path


def test_config_files_installed_under_share():
    sources = [os.path.basename(p) for p in glob.glob(os.path.join(TOP, 'config', '*'))
               if os.path.isfile(p)]
    assert set(sources) <= set(CONFIG_OWNER), f'config file without owner: {sources}'
    for name in sources:
        owner = CONFIG_OWNER[name]
        installed = os.path.join(INSTALL, owner, 'share', owner, 'config', name)
        assert os.path.isfile(installed), f'{name} not installed at {installed}'
    courses = glob.glob(os.path.join(TOP, 'config', 'courses', '*.yaml'))
    for course in courses:
        installed = os.path.join(INSTALL, 'bitnaza_drivers', 'share', 'bitnaza_drivers',
                                 'config', 'courses', os.path.basename(course))
        assert os.path.isfile(installed), installed


@pytest.mark.parametrize('package', PACKAGES)
def test_package_xml_declares_known_rosdep_keys(package):
    pkg = parse_package(os.path.join(TOP, 'src', package, 'package.xml'))
    assert pkg.package_format == 3
    assert pkg.name == package
    assert pkg.get_build_type() == 'ament_python'
    names = {d.name for d in pkg.exec_depends + pkg.test_depends}
    unknown = names - KNOWN_DEPENDENCIES
    assert not unknown, f'{package}: dependencies without a known rosdep key: {unknown}'
    assert 'rclpy' in {d.name for d in pkg.exec_depends}
    assert 'python3-pytest' in {d.name for d in pkg.test_depends}
    unused = names & UNUSED_LINT_DEPENDENCIES
    assert not unused, f'{package}: lint is workspace-wide (test/test_lint.py): {unused}'


def test_imports_match_declared_dependencies():
    """Every third-party module a package imports is covered by one of its rosdep keys."""
    module_keys = {'numpy': 'python3-numpy', 'can': 'python3-can', 'serial': 'python3-serial',
                   'yaml': 'python3-yaml', 'cantools': 'python3-cantools-pip',
                   'matplotlib': 'python3-matplotlib', 'scipy': 'python3-scipy'}
    for package in PACKAGES:
        deps = {d.name for d in parse_package(
            os.path.join(TOP, 'src', package, 'package.xml')).exec_depends}
        sources = glob.glob(os.path.join(TOP, 'src', package, package, '**', '*.py'),
                            recursive=True)
        assert len(sources) > 3, f'{package}: no modules found'
        for source in sources:
            text = open(source, encoding='utf-8').read()
            for module, key in module_keys.items():
                if re.search(rf'^\s*(import|from) {module}(\.| |$)', text, re.M):
                    assert key in deps, f'{source} imports {module}: declare {key}'


def test_requirements_are_pinned():
    for path in glob.glob(os.path.join(TOP, 'requirements', '*.txt')):
        for line in open(path, encoding='utf-8'):
            line = line.split('#')[0].strip()
            if line:
                assert re.fullmatch(r'[A-Za-z0-9_.\-]+==[0-9][A-Za-z0-9_.\-]*', line), \
                    f'{os.path.basename(path)}: not pinned: {line!r}'


def test_setup_script_uses_opt_ros_when_present():
    text = open(os.path.join(TOP, 'scripts', 'setup.sh'), encoding='utf-8').read()
    assert '/opt/ros/jazzy/setup.bash' in text and '--system-site-packages' in text
    robot_branch = re.search(r'if \[ -f /opt/ros/jazzy/setup.bash \]; then(.*?)\nelse', text,
                             re.S).group(1)
    # On the robot apt provides ROS, numpy & co.: a pip numpy would shadow the apt one.
    assert 'requirements/python.txt' not in robot_branch
    assert 'requirements/jazzy-pypi.txt' not in robot_branch
    assert 'requirements/extras.txt' in robot_branch
    ci = open(os.path.join(TOP, '.ci', 'run'), encoding='utf-8').read()
    assert 'make test' in ci
    readme = open(os.path.join(TOP, 'README.md'), encoding='utf-8').read()
    first_commands = re.findall(r'^make \w+', readme, re.M)[:2]
    assert first_commands == ['make demo', 'make test']

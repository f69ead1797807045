"""
The layers, read from every module's imports (AST, imports inside functions included).

* ``bitnaza_drivers.imu``, ``bitnaza_drivers.legs`` (the robot's drivers) and
  ``bitnaza_drivers.commissioning`` (the hardware check, run on the robot) never import
  ``bitnaza_drivers.mock`` (the test doubles);
* the control modules of ``bitnaza_posture`` (everything outside ``bitnaza_posture.system``)
  import nothing from ``bitnaza_drivers``;
* only ``bitnaza_posture.system`` and ``bitnaza_drivers.mock`` itself import the mock;
* ``bitnaza_msgs_py`` (the contract) imports neither of the other two packages.

Tests, scripts and benchmarks are outside the packages and may use everything.
"""
import ast
import os
import textwrap
from typing import Iterator, List, Optional, Tuple

import pytest

TOP = os.path.abspath(os.path.join(os.path.dirname(__file__), '..'))
PACKAGES = ('bitnaza_msgs_py', 'bitnaza_posture', 'bitnaza_drivers')
MOCK = 'bitnaza_drivers.mock'


def _within(module: str, package: str) -> bool:
    return module == package or module.startswith(package + '.')


def package_modules(src: str) -> Iterator[Tuple[str, str]]:
    """Yield ``(dotted module name, file path)`` of every module of the packages under ``src``."""
    for package in PACKAGES:
        top = os.path.join(src, package, package)
        for root, dirs, files in os.walk(top):
            dirs[:] = sorted(d for d in dirs if d != '__pycache__')
            for name in sorted(files):
                if not name.endswith('.py'):
                    continue
                rel = os.path.relpath(os.path.join(root, name), os.path.join(src, package))
                parts = rel[:-3].split(os.sep)
                if parts[-1] == '__init__':
                    parts.pop()
                yield '.'.join(parts), os.path.join(root, name)


def imported_modules(module: str, path: str) -> Iterator[Tuple[int, str]]:
    """Yield ``(line, imported module)`` for every import of a file, relative ones resolved."""
    with open(path, encoding='utf-8') as handle:
        tree = ast.parse(handle.read(), path)
    is_package = os.path.basename(path) == '__init__.py'
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            base: Optional[str] = node.module
            if node.level:
                parts = module.split('.')
                keep = len(parts) - node.level + (1 if is_package else 0)
                base = '.'.join(parts[:keep] + ([node.module] if node.module else []))
            for alias in node.names:
                # ``from pkg import sub`` imports the submodule pkg.sub when there is one.
                yield node.lineno, f'{base}.{alias.name}' if alias.name != '*' else base


def rule_broken(importer: str, imported: str) -> Optional[str]:
    """Return the layering rule ``importer`` breaks by importing ``imported``, else None."""
    if _within(imported, MOCK):
        if any(_within(importer, f'bitnaza_drivers.{sub}')
               for sub in ('imu', 'legs', 'commissioning')):
            return 'a robot driver (imu/, legs/, commissioning/) imports the mock'
        if not (_within(importer, MOCK) or _within(importer, 'bitnaza_posture.system')):
            return 'only system/ and mock/ may import the mock'
    if (_within(importer, 'bitnaza_posture') and not _within(importer, 'bitnaza_posture.system')
            and _within(imported, 'bitnaza_drivers')):
        return 'a control module imports bitnaza_drivers'
    if _within(importer, 'bitnaza_msgs_py') and (_within(imported, 'bitnaza_drivers')
                                                 or _within(imported, 'bitnaza_posture')):
        return 'the contract imports a package built on it'
    return None


def layer_violations(src: str) -> List[str]:
    """Return one line per import under ``src`` that breaks a layering rule."""
    found = []
    for module, path in package_modules(src):
        for line, imported in imported_modules(module, path):
            rule = rule_broken(module, imported)
            if rule:
                found.append(f'{os.path.relpath(path, src)}:{line}: {module} imports '
                             f'{imported}: {rule}')
    return found


def test_the_workspace_keeps_its_layers():
    modules = [m for m, _ in package_modules(os.path.join(TOP, 'src'))]
    # The walk sees the subpackages (a wrong root would make the test pass vacuously).
    assert 'bitnaza_drivers.legs.leg_can_node' in modules
    assert 'bitnaza_drivers.mock.can_emulator' in modules
    assert 'bitnaza_posture.system.bringup' in modules
    assert 'bitnaza_posture.funnel' in modules
    assert layer_violations(os.path.join(TOP, 'src')) == []


def _tree(tmp_path, files):
    for rel, text in files.items():
        path = tmp_path / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(textwrap.dedent(text))
    for package in PACKAGES:
        (tmp_path / package / package).mkdir(parents=True, exist_ok=True)
        (tmp_path / package / package / '__init__.py').touch()
    for sub in ('imu', 'legs', 'mock', 'commissioning'):
        (tmp_path / 'bitnaza_drivers' / 'bitnaza_drivers' / sub).mkdir(exist_ok=True)
        (tmp_path / 'bitnaza_drivers' / 'bitnaza_drivers' / sub / '__init__.py').touch()
    (tmp_path / 'bitnaza_posture' / 'bitnaza_posture' / 'system').mkdir(exist_ok=True)
    (tmp_path / 'bitnaza_posture' / 'bitnaza_posture' / 'system' / '__init__.py').touch()
    return str(tmp_path)


BAD_IMPORTS = {
    'legs imports the mock': (
        'bitnaza_drivers/bitnaza_drivers/legs/leg_can_node.py',
        'from bitnaza_drivers.mock.can_emulator import LegCanEmulator\n',
        'a robot driver'),
    'imu imports the mock (relative, inside a function)': (
        'bitnaza_drivers/bitnaza_drivers/imu/mti300_node.py',
        'def main():\n    from ..mock import mti300_emulator\n',
        'a robot driver'),
    'the hardware check imports the mock': (
        'bitnaza_drivers/bitnaza_drivers/commissioning/hardware_check.py',
        'from bitnaza_drivers.mock.slcan_pty import SlcanPtyBus\n',
        'a robot driver'),
    'a control module imports the drivers': (
        'bitnaza_posture/bitnaza_posture/funnel.py',
        'from bitnaza_drivers.legs import cia402\n',
        'a control module'),
    'a control node imports the mock as a package': (
        'bitnaza_posture/bitnaza_posture/posture_planner_node.py',
        'from bitnaza_drivers import mock\n',
        'only system/ and mock/'),
    'the contract imports the mock': (
        'bitnaza_msgs_py/bitnaza_msgs_py/testing.py',
        'import bitnaza_drivers.mock.physics\n',
        'only system/ and mock/'),
}


@pytest.mark.parametrize('case', sorted(BAD_IMPORTS))
def test_the_checker_fails_on_a_wrong_import(tmp_path, case):
    rel, text, rule = BAD_IMPORTS[case]
    src = _tree(tmp_path, {rel: text})
    found = layer_violations(src)
    assert len(found) == 1, found
    assert found[0].startswith(rel + ':') and rule in found[0], found


def test_the_checker_allows_what_the_layers_allow(tmp_path):
    src = _tree(tmp_path, {
        'bitnaza_posture/bitnaza_posture/system/bringup.py':
            'from bitnaza_drivers.mock import mock_wire\n'
            'from bitnaza_drivers.legs import cia402\n',
        'bitnaza_drivers/bitnaza_drivers/mock/can_emulator.py':
            'from bitnaza_drivers.legs.force_sensor import ForceSensorBank\n'
            'from .slcan_pty import SlcanPtyBus\n',
        'bitnaza_drivers/bitnaza_drivers/legs/leg_can_node.py':
            'from bitnaza_drivers.legs import cia402\nfrom bitnaza_msgs_py import robot\n',
        'bitnaza_posture/bitnaza_posture/funnel.py': 'from bitnaza_msgs_py import robot\n',
    })
    assert layer_violations(src) == []

"""Contract: names, helpers, docs page in sync with the code."""
import math
import os
import subprocess
import sys

import pytest

from bitnaza_msgs_py import contract, robot
from bitnaza_msgs_py.geometry import quaternion_to_rpy, rpy_to_quaternion

TOP = os.path.abspath(os.path.join(os.path.dirname(__file__), '..', '..', '..'))


def test_contract_imports_without_ros():
    code = ('import sys; import bitnaza_msgs_py.contract, bitnaza_msgs_py.robot, '
            'bitnaza_msgs_py.geometry; '
            'assert "rclpy" not in sys.modules, sorted(m for m in sys.modules if "rcl" in m)')
    env = dict(os.environ, PYTHONPATH=os.path.join(TOP, 'src', 'bitnaza_msgs_py'))
    subprocess.run([sys.executable, '-c', code], check=True, env=env)


def test_leg_names_and_topics():
    assert contract.LEG_NAMES == ('leg_1', 'leg_2', 'leg_3', 'leg_4', 'leg_5', 'leg_6')
    assert contract.cylinder_command_topic(3) == '/leg_3/cylinder_command'
    assert contract.funnel_state_topic(6) == '/leg_6/funnel_state'
    with pytest.raises(ValueError):
        contract.leg_name(7)
    names = [t.name for t in contract.TOPICS]
    assert len(names) == len(set(names))
    for t in contract.TOPICS:
        assert t.name.startswith('/'), t.name
    assert contract.LEGS_FORCE.qos == contract.QOS_SENSOR
    assert contract.IMU_DATA.qos == contract.QOS_SENSOR
    assert contract.LEGS_FORCE_DESIRED.qos == contract.QOS_RELIABLE
    assert contract.CYLINDER_COMMAND.qos == contract.QOS_RELIABLE


def test_docs_page_matches_contract():
    from bitnaza_msgs_py.gen_docs import render
    with open(os.path.join(TOP, 'docs', 'interfaces.md'), encoding='utf-8') as handle:
        committed = handle.read()
    assert committed == render(), 'docs/interfaces.md is stale: run make docs'


@pytest.mark.parametrize('rpy', [(0.0, 0.0, 0.0), (0.1, -0.2, 0.3), (-3.0, 1.2, -2.5)])
def test_quaternion_round_trip(rpy):
    back = quaternion_to_rpy(*rpy_to_quaternion(*rpy))
    for a, b in zip(rpy, back):
        assert math.isclose(a, b, abs_tol=1e-9)


def test_quaternion_rejects_zero():
    with pytest.raises(ValueError):
        quaternion_to_rpy(0.0, 0.0, 0.0, 0.0)


def test_robot_constants():
    assert robot.STATIC_LEG_FORCE_N == pytest.approx(712.86, abs=0.01)
    g = robot.LegGeometry()
    radii = [math.hypot(p[0], p[1]) for p in g.body_points_m]
    assert radii == pytest.approx([robot.HEXAGON_RADIUS_M] * 6)
    assert g.body_points_m[:, :2].sum(axis=0) == pytest.approx([0.0, 0.0], abs=1e-12)
    # clockwise seen from above: the angle decreases from leg to leg
    angles = [math.atan2(p[1], p[0]) for p in g.body_points_m]
    steps = [(angles[i] - angles[i + 1]) % (2 * math.pi) for i in range(5)]
    assert steps == pytest.approx([math.pi / 3] * 5)
    inertia = robot.box_inertia_kg_m2()
    assert inertia[0, 0] == pytest.approx(436.0 * (1.6 ** 2 + 1.2 ** 2) / 12)

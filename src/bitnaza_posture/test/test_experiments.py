"""The fast deterministic path and the experiments' outputs (tables, bags), ROS-free."""
import math

import numpy as np
import pytest

from bitnaza_msgs_py import contract
from bitnaza_posture.system import experiments
from bitnaza_posture.system.closed_loop import run_robot_fast


@pytest.fixture(scope='module')
def short_runs():
    """Three seconds of the parallel course for each controller."""
    return {
        'funnel': run_robot_fast('parallel', 'funnel', (750.0, 7.20, 250.0), duration_s=3.0),
        'impedance': run_robot_fast('parallel', 'impedance', duration_s=3.0),
    }


def test_fast_path_is_deterministic():
    a = run_robot_fast('rough', 'funnel', duration_s=1.0, seed=5)
    b = run_robot_fast('rough', 'funnel', duration_s=1.0, seed=5)
    np.testing.assert_array_equal(a.force_measured_n, b.force_measured_n)
    np.testing.assert_array_equal(a.imu_roll_rad, b.imu_roll_rad)
    c = run_robot_fast('rough', 'funnel', duration_s=1.0, seed=6)
    assert not np.array_equal(a.force_measured_n, c.force_measured_n)


def test_fast_path_samples_and_stands_level(short_runs):
    run = short_runs['funnel']
    assert len(run.time_s) == 750                          # 3 s at 250 Hz
    assert len(run.imu_time_s) == pytest.approx(60, abs=1)  # 20 Hz IMU
    s = run.summary()
    # The first 2.7 s are flat ground: the robot stands level at its static share.
    assert s['roll_range_deg'] < 0.5 and s['pitch_range_deg'] < 0.5
    np.testing.assert_allclose(run.force_desired_n[625], 712.86, atol=30.0)   # t = 2.5 s
    assert sum(s['violations']) == 0
    assert np.all(np.isfinite(run.velocity_m_per_s))
    assert run.funnel_records.shape == (750, 6, len(contract.FUNNEL_STATE_NAMES))
    assert short_runs['impedance'].funnel_records is None


def test_unknown_controller_is_refused():
    with pytest.raises(ValueError, match='funnel or impedance'):
        run_robot_fast('flat', 'pid', duration_s=0.1)


def test_tables_and_findings_use_the_papers_numbers():
    runs = {}
    for test in experiments.FUNNEL_SETS:
        runs[test] = run_robot_fast('rough', 'funnel', experiments.FUNNEL_SETS[test],
                                    duration_s=1.5)
    for test, (controller, course, funnel) in experiments.POSTURE_TESTS.items():
        runs[test] = run_robot_fast(course, controller, funnel or (750.0, 7.2, 250.0),
                                    duration_s=1.0)
    text = experiments.tables_markdown(runs, {})
    assert '| 1 | [750, 7.20, 250] | -281.2 ~ 446.3 | 727.5 |' in text
    assert '| 6 | FC [750, 7.2, 250] | parallel | -0.30 ~ 0.39 | 0.69 |' in text
    assert text.count('not run') == 6
    # Theorem 1 with the terrain, per funnel test: the 110 mm ramp (3960 N/s, 110 N steps)
    # puts the paper's best set outside; [750, 1.25, 250] on rough ground is inside.
    assert '## Theorem 1 with the terrain' in text
    assert '| 6 | 3960 | 110 | 11360 | -0.136 | 44.0 | inside | outside |' in text
    assert 'force_reference: static' in text
    verdict = experiments.findings(runs, {})
    assert set(verdict['parallel_fast_order']) == {4, 5, 6}
    assert isinstance(verdict['separated_funnel_below_impedance'], bool)


def test_theorem1_per_test_uses_the_terrain_of_each_course():
    table = experiments.theorem1_per_test(seed=1)
    assert set(table) == {1, 2, 3, 5, 6, 8, 9}          # the funnel tests
    assert table[2]['inside'] and not table[1]['inside']
    assert table[6]['rate_n_per_s'] == pytest.approx(3960.0, rel=1e-3)
    assert table[9]['rate_n_per_s'] == table[6]['rate_n_per_s']   # the same 110 mm ramp
    assert all(v['inside_without_terrain'] for v in table.values())
    assert table[1]['rate_n_per_s'] < table[6]['rate_n_per_s']


def test_bag_opens_with_the_contract_topics(short_runs, tmp_path):
    from rosbags.highlevel import AnyReader
    run = short_runs['funnel']
    path = tmp_path / 'bag'
    experiments.write_bag(run, str(path))
    with AnyReader([path]) as reader:
        topics = {c.topic: c for c in reader.connections}
        assert {contract.IMU_RPY.name, contract.LEGS_FORCE.name,
                contract.LEGS_FORCE_DESIRED.name, contract.LEGS_CYLINDER_STATE.name,
                contract.funnel_state_topic(1), '/sim/true_rpy'} <= set(topics)
        assert topics[contract.LEGS_FORCE.name].msgcount == len(run.time_s)
        assert topics[contract.IMU_RPY.name].msgcount == len(run.imu_time_s)
        for connection, stamp, raw in reader.messages(
                connections=[topics[contract.funnel_state_topic(2)]]):
            msg = reader.deserialize(raw, connection.msgtype)
            assert msg.layout.dim[0].label.split(',') == list(contract.FUNNEL_STATE_NAMES)
            assert len(msg.data) == len(contract.FUNNEL_STATE_NAMES)
            assert math.isfinite(msg.data[contract.funnel_state_index()['funnel_n']])
            break
        else:
            pytest.fail('no funnel state in the bag')
    metadata = (path / 'metadata.yaml').read_text()
    assert 'mcap' in metadata and 'version: 9' in metadata

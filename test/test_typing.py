"""Typing gate: mypy over the ROS-free core modules (plain Python and numpy)."""
import os
import subprocess
import sys

SRC = os.path.abspath(os.path.join(os.path.dirname(__file__), '..', 'src'))
# The modules that import no ROS package; paths relative to src/.
CORE_MODULES = [
    'bitnaza_msgs_py/bitnaza_msgs_py/contract.py',
    'bitnaza_msgs_py/bitnaza_msgs_py/robot.py',
    'bitnaza_msgs_py/bitnaza_msgs_py/geometry.py',
    'bitnaza_msgs_py/bitnaza_msgs_py/config.py',
    'bitnaza_msgs_py/bitnaza_msgs_py/joint_state_cdr.py',
    'bitnaza_posture/bitnaza_posture/funnel.py',
    'bitnaza_posture/bitnaza_posture/planner.py',
    'bitnaza_posture/bitnaza_posture/impedance.py',
    'bitnaza_posture/bitnaza_posture/imu_check.py',
    'bitnaza_posture/bitnaza_posture/leg_inputs.py',
    'bitnaza_posture/bitnaza_posture/system/graph.py',
    'bitnaza_posture/bitnaza_posture/system/posture_report.py',
    'bitnaza_drivers/bitnaza_drivers/imu/xbus_framing.py',
    'bitnaza_drivers/bitnaza_drivers/imu/mtdata2.py',
    'bitnaza_drivers/bitnaza_drivers/imu/xbus_handshake.py',
    'bitnaza_drivers/bitnaza_drivers/imu/sample_time.py',
    'bitnaza_drivers/bitnaza_drivers/imu/mti300_settings.py',
    'bitnaza_drivers/bitnaza_drivers/legs/cia402.py',
    'bitnaza_drivers/bitnaza_drivers/legs/leg_safety.py',
    'bitnaza_drivers/bitnaza_drivers/mock/physics.py',
    'bitnaza_drivers/bitnaza_drivers/mock/courses.py',
    'bitnaza_drivers/bitnaza_drivers/mock/sensor_models.py',
    'bitnaza_drivers/bitnaza_drivers/mock/mock_robot.py',
    'bitnaza_drivers/bitnaza_drivers/mock/slcan_pty.py',
    'bitnaza_drivers/bitnaza_drivers/legs/slcan_bus.py',
    'bitnaza_drivers/bitnaza_drivers/legs/force_sensor.py',
    'bitnaza_drivers/bitnaza_drivers/legs/force_tare.py',
    'bitnaza_drivers/bitnaza_drivers/legs/leg_can_bus.py',
    'bitnaza_drivers/bitnaza_drivers/imu/mti300_plausibility.py',
    'bitnaza_drivers/bitnaza_drivers/commissioning/hardware_check.py',
    'bitnaza_posture/bitnaza_posture/identification.py',
]


def test_mypy_core_modules():
    # No cache: an incremental cache left by an earlier run once reported a module attribute
    # missing after that module had changed (src/.mypy_cache, not in git).
    result = subprocess.run(
        [sys.executable, '-m', 'mypy', '--ignore-missing-imports', '--follow-imports=silent',
         '--cache-dir=/dev/null', *CORE_MODULES],
        cwd=SRC, capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr

"""The driver's ROS-free settings: session states and the cross-parameter checks."""
from bitnaza_drivers.imu.mtdata2 import FP1632
from bitnaza_drivers.imu.mti300_settings import (DriverSettings, frame_id_error, link_error,
                                                 MAX_LINK_LOAD, Session)


def test_session_states_are_an_enum_that_reads_as_its_name():
    assert [s.value for s in Session] == ['disconnected', 'configuring', 'measuring']
    assert Session.MEASURING == 'measuring'


def test_settings_defaults_and_precision_code():
    settings = DriverSettings()
    assert (settings.port, settings.baudrate, settings.rate_hz) == ('/dev/ttyUSB0', 115200, 20)
    assert DriverSettings(precision='fp1632').precision_code == FP1632


def test_link_error_names_the_overflow_and_passes_what_fits():
    # 73 bytes at 100 Hz is 63 % of 115200 baud; 200 Hz would be 127 %.
    assert link_error(100, 'float32', 115200) is None
    reason = link_error(200, 'float32', 115200)
    assert reason is not None and '127 %' in reason and 'baud' in reason
    assert link_error(400, 'float64', 921600) is None
    assert link_error(200, 'float32', 115200, configure_device=False) is None
    assert link_error(7, 'float32', 115200) is None        # rate_error reports that one
    assert 0.5 < MAX_LINK_LOAD < 1.0


def test_frame_id_error_follows_rep_103():
    assert frame_id_error('imu_link') is None
    for bad in ('', '/imu_link', 'imu link', 'imu\tlink'):
        reason = frame_id_error(bad)
        assert reason is not None and 'REP-103' in reason

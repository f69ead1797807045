"""
Host death and every clean way ``leg_can_driver`` ends, between processes over slcan on a pty.

The CAN emulator and the driver run as separate processes (``benchmarks/bench_host_death.py``
has the rig). ``kill -9`` of the driver mid-motion: every drive must stop by itself, through
the heartbeat consumer the driver configured, within the consumer time plus one cycle of the
kill. SIGINT, SIGTERM, SIGHUP and SIGQUIT: the driver must send zero velocity with quick stop
and then disable voltage, exit with code 0 and print no traceback (the signal path of
``node_tools.run_node``).
"""
import importlib.util
import os
import signal

import pytest

pytestmark = pytest.mark.ros

TOP = os.path.abspath(os.path.join(os.path.dirname(__file__), '..'))
_spec = importlib.util.spec_from_file_location(
    'bench_host_death', os.path.join(TOP, 'benchmarks', 'bench_host_death.py'))
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)

# The emulator judges its consumer between frames, at least every 2 ms; on this shared
# machine a process may also wait for a core. Allowance on top of consumer time + one cycle.
SCHEDULING_ALLOWANCE_S = 0.010


@pytest.fixture
def rig(ros_context, ros_domain, tmp_path):
    r = bench.HostDeathRig(ros_context, ros_domain, str(tmp_path))
    yield r
    r.close()


def test_kill_9_mid_motion_every_drive_stops_by_itself(rig):
    rig.enable_and_move(0.02)
    rig.spin(0.3)
    kill_s = bench.time.monotonic()
    os.kill(rig.driver.pid, signal.SIGKILL)
    rig.driver.wait(timeout=5.0)
    stops = rig.stop_times_after(kill_s, timeout_s=3.0)
    drives = rig.drives()
    assert sorted(stops) == list(bench.LEGS), drives
    consumer_s = max(d['consumer_time_s'] for d in drives.values())
    assert consumer_s == pytest.approx(0.3)           # 3 x master_heartbeat_period_s 0.1
    bound_s = consumer_s + rig.cycle_s + SCHEDULING_ALLOWANCE_S
    assert max(stops.values()) <= bound_s, stops
    for leg, d in drives.items():
        # The drive stopped on its own (consumer, 0x6007 = quick stop), not on a master frame.
        assert d['stop_reason'] == 'heartbeat consumer: quick stop', d
        assert d['quick_stop_cw_s'] is None, d
        assert d['abort_connection_option'] == 3
        assert d['stop_s'] - d['master_hb_s'] <= consumer_s + 0.004, d
    # Then fault (EMCY 0x8130) once the quick-stop ramp has ended.
    assert rig.spin(2.0, lambda: all(d['state'] == 'fault' and d['fault_code'] == 0x8130
                                     for d in rig.drives().values())), rig.drives()


@pytest.mark.parametrize('signum', [signal.SIGINT, signal.SIGTERM, signal.SIGHUP,
                                    signal.SIGQUIT], ids=lambda s: signal.Signals(s).name)
def test_signal_sends_quick_stop_then_disable_and_exits_0(rig, signum):
    rig.enable_and_move(0.02)
    rig.spin(0.2)
    signal_s = bench.time.monotonic()
    rig.driver.send_signal(signum)
    try:
        code = rig.driver.wait(timeout=15.0)
    except bench.subprocess.TimeoutExpired:
        pytest.fail('driver still running 15 s after the signal')
    output = rig.output('driver')
    assert code == 0, output[-3000:]
    assert 'Traceback' not in output and 'FATAL' not in output, output[-3000:]
    assert rig.spin(2.0, lambda: all(d['disable_cw_s'] is not None
                                     for d in rig.drives().values())), rig.drives()
    for leg, d in rig.drives().items():
        # The master stopped the drive: zero velocity with quick stop, then disable voltage.
        assert d['quick_stop_cw_s'] is not None and d['quick_stop_cw_s'] >= signal_s, d
        assert d['disable_cw_s'] > d['quick_stop_cw_s'], d
        assert d['target_counts'] == 0 and d['state'] == 'switch on disabled', d
        assert d['stop_reason'] == '', d                  # not the consumer's stop

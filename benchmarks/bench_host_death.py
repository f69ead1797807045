#!/usr/bin/env python3
"""
Host death, measured: the time from ``kill -9`` of ``leg_can_driver`` to the last drive stopped.

The CAN emulator (six CiA 402 drives, six force sensors) and ``leg_can_driver`` run as two
processes over slcan on a pty, as on the robot with a USB adapter. The driver configures the
drives' heartbeat consumer (0x1016) and abort-connection option (0x6007 = quick stop), the
legs are enabled and commanded to move, then the driver is killed with SIGKILL (no Python
code runs after it: no stop frame). Each drive must stop by itself: the emulator records
(CLOCK_MONOTONIC, shared by every process) the last master heartbeat it saw and the moment
its consumer expired and it entered quick stop; this script prints kill -> last drive
stopped over several repetitions (min / median / max) next to the bound, consumer time plus
one cycle.

:class:`HostDeathRig` is also what ``test/test_host_death.py`` uses (SIGKILL and the four
clean-exit signals). Run: ``python benchmarks/bench_host_death.py [--repetitions 5]
[--domain 14]``; DDS stays on loopback, in the given ROS_DOMAIN_ID.
"""
import argparse
import json
import math
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from typing import Dict, List, Optional, Sequence

TOP = os.path.abspath(os.path.join(os.path.dirname(os.path.abspath(__file__)), '..'))
SOURCES = [os.path.join(TOP, 'src', pkg)
           for pkg in ('bitnaza_drivers', 'bitnaza_msgs_py', 'bitnaza_posture')]
for _path in SOURCES:
    if _path not in sys.path:
        sys.path.insert(0, _path)

from bitnaza_msgs_py.contract import LEG_NUMBERS as LEGS  # noqa: E402

STOPPED = ('quick stop active', 'fault', 'fault reaction active', 'switch on disabled')


def _env(domain: int) -> Dict[str, str]:
    env = dict(os.environ)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['ROS_DOMAIN_ID'] = str(domain)
    env['PYTHONPATH'] = os.pathsep.join(SOURCES + [env.get('PYTHONPATH', '')]).rstrip(
        os.pathsep)
    env['PYTHONUNBUFFERED'] = '1'
    env['RCUTILS_COLORIZED_OUTPUT'] = '0'
    return env


class HostDeathRig:
    """
    The emulator and the driver as processes over slcan on a pty, and a ROS probe.

    The probe (an rclpy node in the caller's process, on ``context``) enables the legs and
    publishes cylinder commands; the emulator's JSON status file is the ground truth of the
    drives' state.
    """

    def __init__(self, context, domain: int, workdir: str, cycle_rate_hz: float = 250.0,
                 driver_args: Sequence[str] = ()) -> None:
        """Start both processes; raise RuntimeError if either does not come up."""
        import rclpy
        from sensor_msgs.msg import JointState
        from std_srvs.srv import SetBool, Trigger

        from bitnaza_msgs_py import contract
        from bitnaza_msgs_py.node_tools import make_executor
        from bitnaza_msgs_py.qos import qos_for
        self.workdir = workdir
        self.cycle_s = 1.0 / cycle_rate_hz
        self.link = os.path.join(workdir, 'can0')
        self.status_path = os.path.join(workdir, 'emulator_status.json')
        env = _env(domain)
        self._files = []
        self.emulator = self._spawn('emulator', [
            sys.executable, '-m', 'bitnaza_drivers.mock.can_emulator', '--link', self.link,
            '--status-file', self.status_path], env)
        self._wait(lambda: os.path.islink(self.link) and os.path.exists(self.status_path),
                   30.0, 'the emulator did not create its pty link and status file')
        self.driver = self._spawn('driver', [
            sys.executable, '-m', 'bitnaza_drivers.legs.leg_can_node', '--ros-args',
            '-p', 'interface:=slcan', '-p', f'channel:={self.link}',
            '-p', f'cycle_rate_hz:={cycle_rate_hz}',
            # Generous host-side timeouts: the machine is shared; the drive side is measured.
            '-p', 'command_timeout_s:=0.3', '-p', 'force_timeout_s:=0.3',
            '-p', 'command_stamp_tolerance_s:=0.5', '-p', 'diagnostics_period_s:=0.2',
            *driver_args], env)
        self.node = rclpy.create_node('host_death_probe', context=context)
        self.executor = make_executor('single', context=context)
        self.executor.add_node(self.node)
        self.forces = None
        self.node.create_subscription(JointState, contract.LEGS_FORCE.name,
                                      lambda m: setattr(self, 'forces', m),
                                      qos_for(contract.LEGS_FORCE))
        self.pubs = [self.node.create_publisher(JointState, contract.cylinder_command_topic(leg),
                                                qos_for(contract.CYLINDER_COMMAND))
                     for leg in LEGS]
        self.enable_client = self.node.create_client(SetBool, contract.LEGS_ENABLE.name)
        self.recover_client = self.node.create_client(Trigger, contract.LEGS_RECOVER.name)
        self.recovers = 0
        self.velocity = 0.0
        self._next_command_s = 0.0

    # -- processes ---------------------------------------------------------------------
    def _spawn(self, name: str, argv: List[str], env: Dict[str, str]) -> subprocess.Popen:
        out = open(os.path.join(self.workdir, f'{name}.out'), 'w+')
        err = open(os.path.join(self.workdir, f'{name}.err'), 'w+')
        self._files += [out, err]
        return subprocess.Popen(argv, stdout=out, stderr=err, env=env, cwd=self.workdir)

    def output(self, name: str) -> str:
        """Return what process ``name`` ('driver', 'emulator') wrote to stdout and stderr."""
        texts = []
        for stream in ('out', 'err'):
            with open(os.path.join(self.workdir, f'{name}.{stream}')) as f:
                texts.append(f.read())
        return '\n'.join(texts)

    def status(self) -> Optional[dict]:
        """Return what the emulator last wrote, or None while the file is unreadable."""
        try:
            with open(self.status_path) as f:
                return json.load(f)
        except (OSError, ValueError):
            return None

    def drives(self) -> Dict[int, dict]:
        """Return the status of every drive by leg ({} while unreadable)."""
        status = self.status()
        return {} if status is None else {int(k): v for k, v in status['drives'].items()}

    # -- ROS side ----------------------------------------------------------------------
    def _publish(self) -> None:
        from bitnaza_msgs_py.messages import build_cylinder_command
        now = time.monotonic()
        if now >= self._next_command_s:
            self._next_command_s = now + 0.01
            stamp = self.node.get_clock().now().to_msg()
            for leg, pub in zip(LEGS, self.pubs):
                pub.publish(build_cylinder_command(stamp, leg, self.velocity))

    def spin(self, seconds: float, until=None) -> bool:
        """Spin (publishing commands at 100 Hz) for ``seconds`` or until ``until()``."""
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            if until is not None and until():
                return True
            self._publish()
            self.executor.spin_once(timeout_sec=0.005)
        return until is None or bool(until())

    def _wait(self, predicate, timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if predicate():
                return
            for name, proc in (('emulator', getattr(self, 'emulator', None)),
                               ('driver', getattr(self, 'driver', None))):
                if proc is not None and proc.poll() is not None:
                    raise RuntimeError(f'{name} exited with {proc.returncode}: '
                                       f'{self.output(name)[-2000:]}')
            time.sleep(0.02)
        raise RuntimeError(what)

    def enable_and_move(self, velocity_m_per_s: float = 0.02, timeout_s: float = 60.0) -> None:
        """
        Wait for valid forces, enable the legs, command motion until every drive follows.

        A refusal is retried; one because of a latched fault (e.g. the drives' consumer
        expired while this shared machine stalled the driver: the guard working) is answered
        as an operator would, with /legs/recover first. :attr:`recovers` counts those.
        """
        from std_srvs.srv import SetBool, Trigger

        from bitnaza_msgs_py.messages import parse_leg_forces
        if not self.spin(timeout_s, lambda: self.forces is not None and all(
                math.isfinite(f) for f in parse_leg_forces(self.forces))):
            raise RuntimeError('no valid forces from the driver:\n' + self.output('driver'))
        if not self.enable_client.wait_for_service(timeout_sec=timeout_s):
            raise RuntimeError('/legs/enable not offered')
        self.velocity = velocity_m_per_s
        self.spin(0.2)
        message = ''
        for _ in range(5):              # a refusal under load (stale sample) is retried
            future = self.enable_client.call_async(SetBool.Request(data=True))
            self.spin(10.0, future.done)
            if future.done() and future.result().success:
                break
            message = future.result().message if future.done() else 'no answer'
            if 'fault' in message:
                self.recovers += 1
                recovered = self.recover_client.call_async(Trigger.Request())
                self.spin(10.0, recovered.done)
                self.spin(1.0)           # the bit-7 edge and the fresh samples
            self.spin(0.5)
        else:
            raise RuntimeError(f'enable refused: {message}')
        counts = int(round(velocity_m_per_s * 1e6))
        if not self.spin(10.0, lambda: len(self.drives()) == 6 and all(
                d['state'] == 'operation enabled' and d['target_counts'] == counts
                for d in self.drives().values())):
            raise RuntimeError(f'drives not moving: {self.drives()}')

    def stop_times_after(self, since_s: float, timeout_s: float = 3.0) -> Dict[int, float]:
        """Wait until every drive has stopped; return leg -> stop time minus ``since_s``."""
        deadline = time.monotonic() + timeout_s
        drives: Dict[int, dict] = {}
        while time.monotonic() < deadline:
            drives = self.drives()
            if len(drives) == 6 and all(d['stop_s'] is not None for d in drives.values()):
                break
            time.sleep(0.01)
        return {leg: d['stop_s'] - since_s for leg, d in drives.items()
                if d['stop_s'] is not None}

    def close(self) -> None:
        """End both processes (the emulator with SIGTERM), remove the ROS probe."""
        for proc in (self.driver, self.emulator):
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in (self.driver, self.emulator):
            try:
                proc.wait(timeout=10.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5.0)
        self.executor.shutdown()
        self.node.destroy_node()
        for f in self._files:
            f.close()


def kill_once(context, domain: int, workdir: str) -> Dict[str, object]:
    """Run one kill -9 of the driver mid-motion; return the figures of that run."""
    rig = HostDeathRig(context, domain, workdir)
    try:
        rig.enable_and_move(0.02)
        rig.spin(0.3)
        kill_s = time.monotonic()
        os.kill(rig.driver.pid, signal.SIGKILL)
        rig.driver.wait(timeout=5.0)
        stops = rig.stop_times_after(kill_s)
        drives = rig.drives()
        return {
            'kill_to_stop_s': stops,
            'consumer_time_s': max(d['consumer_time_s'] for d in drives.values()),
            'last_heartbeat_to_stop_s': {leg: d['stop_s'] - d['master_hb_s'] for leg, d in
                                         drives.items() if d['stop_s'] is not None},
            'states': {leg: d['state'] for leg, d in drives.items()},
            'reasons': {leg: d['stop_reason'] for leg, d in drives.items()},
            'cycle_s': rig.cycle_s}
    finally:
        rig.close()


def main(argv=None) -> int:
    """Print kill -> last drive stopped over several repetitions."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--repetitions', type=int, default=5)
    parser.add_argument('--domain', type=int, default=14)
    opts = parser.parse_args(argv)
    from bitnaza_msgs_py.testing import ros_context
    lasts, bound = [], None
    with ros_context(opts.domain) as context:
        for i in range(opts.repetitions):
            with tempfile.TemporaryDirectory(prefix='host_death_') as workdir:
                run = kill_once(context, opts.domain, workdir)
            stops = run['kill_to_stop_s']
            if len(stops) != 6:
                print(f'run {i + 1}: NOT every drive stopped: {run["states"]}')
                return 1
            last = max(stops.values())
            lasts.append(last)
            bound = run['consumer_time_s'] + run['cycle_s']
            print(f'run {i + 1}: kill -> last drive stopped {last * 1e3:6.1f} ms '
                  f'(first {min(stops.values()) * 1e3:6.1f} ms; last heartbeat -> stop '
                  f'{max(run["last_heartbeat_to_stop_s"].values()) * 1e3:6.1f} ms); '
                  f'{sorted(set(run["reasons"].values()))}', flush=True)
    print(f'kill -9 -> last drive stopped over {len(lasts)} runs: min {min(lasts) * 1e3:.1f} '
          f'ms, median {statistics.median(lasts) * 1e3:.1f} ms, max {max(lasts) * 1e3:.1f} ms; '
          f'bound (consumer time + one cycle) {bound * 1e3:.1f} ms')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())

"""
leg_can_driver's sense phase through its public face: /legs/force carries this SYNC's frames.

The emulated sensors report a force that encodes how many SYNCs they have seen, compared
with the SYNCs the master has sent (``node.master.cycles``) when the force arrives. A driver
that publishes from its tick carries the previous SYNC's frames (the answers the tick took
before sending its own SYNC); the sense phase publishes the answers to the SYNC just sent,
woken by the CAN reader thread, on both executors the nodes use.
"""
import contextlib

import can
import pytest
import rclpy
from can_fixtures import no_leaked_buses, unique_channel  # noqa: F401 - fixture
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState

from bitnaza_drivers.legs.leg_can_node import LegCanDriverNode
from bitnaza_drivers.mock.can_emulator import LegCanEmulator
from bitnaza_msgs_py import contract
from bitnaza_msgs_py.lifecycle_tools import ManagedState
from bitnaza_msgs_py.messages import parse_leg_forces
from bitnaza_msgs_py.node_tools import make_executor
from bitnaza_msgs_py.qos import qos_for
from bitnaza_msgs_py.testing import wait_for

pytestmark = pytest.mark.ros

BASE_N = 100.0


@contextlib.contextmanager
def driver_and_probe(ros_context, executor_kind):
    """Yield (node, probe, executor): the driver against sensors that count the SYNCs."""
    channel = unique_channel()
    ebus = can.Bus(interface='virtual', channel=channel, receive_own_messages=False)
    mbus = can.Bus(interface='virtual', channel=channel, receive_own_messages=False)
    emu = LegCanEmulator(ebus)
    # The emulator counts the SYNC before its sensors answer it: frame value = that count.
    emu.force_source = lambda leg, _t: BASE_N + float(emu.sync_count % 1000)
    emu.start()
    node = LegCanDriverNode(mbus, context=ros_context, parameter_overrides=[
        Parameter('force_timeout_s', value=0.4)])
    probe = rclpy.create_node('probe', context=ros_context)
    executor = make_executor(executor_kind, context=ros_context)
    executor.add_node(node)
    executor.add_node(probe)
    try:
        yield node, probe, executor
    finally:
        executor.shutdown()
        node.destroy_node()
        probe.destroy_node()
        emu.stop()
        mbus.shutdown()
        ebus.shutdown()


@pytest.mark.parametrize('executor_kind', ['auto', 'single'])
def test_force_published_answers_the_sync_just_sent(
        executor_kind, ros_context, no_leaked_buses):  # noqa: F811 - fixture
    with driver_and_probe(ros_context, executor_kind) as (node, probe, executor):
        lag = []

        def on_force(msg):
            # The same executor runs the driver: no tick (no SYNC) between publish and
            # here, unless this callback waited a whole period.
            forces = parse_leg_forces(msg)
            if all(f == f for f in forces) and node.master is not None:
                lag.append((node.master.cycles - round(forces[0] - BASE_N)) % 1000)

        probe.create_subscription(JointState, contract.LEGS_FORCE.name, on_force,
                                  qos_for(contract.LEGS_FORCE))
        assert wait_for(executor, lambda: node.managed_state is ManagedState.ACTIVE, 10.0)
        assert wait_for(executor, lambda: len(lag) >= 300, 20.0), f'{len(lag)} forces'
        samples = [d for d in lag[50:] if d in (0, 1)]
        same = samples.count(0) / max(1, len(samples))
        # Tick-published forces would give 0 %; the sense phase all but the cycles whose
        # frames missed the deadline on this loaded machine.
        assert same >= 0.5, f'{same:.0%} of /legs/force answer the SYNC just sent ({lag[-20:]})'
        assert len(samples) >= 0.8 * len(lag[50:]), lag[-40:]
        # One /legs/force per sense phase, at most one sense phase per cycle.
        stats = node.stats
        assert len(lag) <= stats['sense_phases'] <= stats['cycles'], stats
        values = {kv.key: kv.value for kv in node.diagnostics()[0].values}
        assert int(values['sense_phases']) == stats['sense_phases']


def test_a_sense_phase_the_next_tick_overtook_runs_first_in_that_tick(
        ros_context, no_leaked_buses):  # noqa: F811 - fixture
    # A late executor runs the tick before the last SYNC's sense phase when both are due.
    # Here neither the reader's wake-up nor the deadline timer ever runs the phase, so the
    # tick always comes first: it must still publish every SYNC's sample, before its cycle.
    with driver_and_probe(ros_context, 'auto') as (node, probe, executor):
        values = []
        probe.create_subscription(JointState, contract.LEGS_FORCE.name,
                                  lambda msg: values.append(parse_leg_forces(msg)[0]),
                                  qos_for(contract.LEGS_FORCE))
        assert wait_for(executor, lambda: node.managed_state is ManagedState.ACTIVE, 10.0)
        node.master.on_sensed = None
        node._sense_late.cancel()
        node._sense_late.reset = lambda: None
        start = dict(node.stats)
        assert wait_for(executor, lambda: len(values) >= 200, 20.0), f'{len(values)} forces'
        phases = node.stats['sense_phases'] - start['sense_phases']
        overdue = node.stats['sense_overdue'] - start['sense_overdue']
        assert overdue >= 200 and phases - overdue <= 2, node.stats
        cycles = node.stats['cycles'] - start['cycles']
        assert phases >= cycles - 2, node.stats
        # Every SYNC's own sample, once: consecutive SYNC counts, not the same one again.
        counts = [round(v - BASE_N) for v in values[20:] if v == v]
        steps = [(b - a) % 1000 for a, b in zip(counts, counts[1:])]
        assert steps.count(1) >= 0.9 * len(steps), steps[-40:]
        diag = {kv.key: kv.value for kv in node.diagnostics()[0].values}
        assert int(diag['sense_overdue']) == node.stats['sense_overdue']

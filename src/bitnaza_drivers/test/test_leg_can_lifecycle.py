"""leg_can_driver as a managed node, driven through its lifecycle services on the CAN emulator."""
import math
import time

import can
from can_fixtures import no_leaked_buses, unique_channel  # noqa: F401 - fixture
from diagnostic_msgs.msg import DiagnosticArray
from lifecycle_msgs.msg import Transition
import pytest
import rclpy
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_srvs.srv import SetBool

from bitnaza_drivers.legs import cia402
from bitnaza_drivers.legs.leg_can_node import LegCanDriverNode
from bitnaza_drivers.mock.can_emulator import LegCanEmulator
from bitnaza_drivers.mock.slcan_pty import SlcanPtyBus
from bitnaza_msgs_py import contract
from bitnaza_msgs_py.lifecycle_tools import ManagedState
from bitnaza_msgs_py.messages import build_cylinder_command, Level, LEVELS, parse_leg_forces
from bitnaza_msgs_py.node_tools import make_executor
from bitnaza_msgs_py.qos import qos_for
from bitnaza_msgs_py.testing import call_service, LifecycleClient, wait_for, wait_for_matched

pytestmark = pytest.mark.ros
LEGS = contract.LEG_NUMBERS
FORCES = [650.0 + 10.0 * leg for leg in LEGS]
_CONFIGURE = Transition.TRANSITION_CONFIGURE
_ACTIVATE = Transition.TRANSITION_ACTIVATE
_DEACTIVATE = Transition.TRANSITION_DEACTIVATE
_CLEANUP = Transition.TRANSITION_CLEANUP
_ACTIVE_SHUTDOWN = Transition.TRANSITION_ACTIVE_SHUTDOWN
_STOPPED = (cia402.State.QUICK_STOP_ACTIVE, cia402.State.SWITCH_ON_DISABLED,
            cia402.State.READY_TO_SWITCH_ON)


class Orchestrator:
    """The emulator, the driver (owning its bus), a probe with the lifecycle clients."""

    def __init__(self, context, autostart=False, emulate=True, **params):
        self.channel = unique_channel()
        self.ebus = can.Bus(interface='virtual', channel=self.channel,
                            receive_own_messages=False)
        self.emu = LegCanEmulator(self.ebus)
        for leg, force in zip(LEGS, FORCES):
            self.emu.set_force(leg, force)
        if emulate:
            self.emu.start()
        overrides = {'interface': 'virtual', 'channel': self.channel, 'autostart': autostart,
                     # Generous: this machine stalls a process for ~0.25 s under load.
                     'command_timeout_s': 0.4, 'force_timeout_s': 0.4,
                     'diagnostics_period_s': 0.2, **params}
        self.node = LegCanDriverNode(context=context, parameter_overrides=[
            Parameter(k, value=v) for k, v in overrides.items()])
        self.probe = rclpy.create_node('orchestrator', context=context)
        self.forces, self.diag = [], []
        self.velocity = 0.0
        self.probe.create_subscription(JointState, contract.LEGS_FORCE.name, self.forces.append,
                                       qos_for(contract.LEGS_FORCE))
        self.probe.create_subscription(DiagnosticArray, contract.DIAGNOSTICS.name,
                                       self.diag.append, qos_for(contract.DIAGNOSTICS))
        self.pubs = {leg: self.probe.create_publisher(JointState,
                                                      contract.cylinder_command_topic(leg),
                                                      qos_for(contract.CYLINDER_COMMAND))
                     for leg in LEGS}
        self.probe.create_timer(0.01, self._command)
        self.enable_client = self.probe.create_client(SetBool, contract.LEGS_ENABLE.name)
        # The suite's executor (run_node's): it must answer the lifecycle services.
        self.executor = make_executor('events', context=context)
        self.executor.add_node(self.node)
        self.executor.add_node(self.probe)
        self.lifecycle = LifecycleClient(self.probe, self.executor, 'leg_can_driver')
        assert self.lifecycle.change.wait_for_service(timeout_sec=10.0)
        assert self.lifecycle.get.wait_for_service(timeout_sec=10.0)
        assert wait_for_matched(self.executor, list(self.pubs.values()), 10.0)

    def _command(self):
        stamp = self.probe.get_clock().now().to_msg()
        for leg, pub in self.pubs.items():
            pub.publish(build_cylinder_command(stamp, leg, self.velocity))

    def wait(self, predicate, timeout_s=10.0):
        return wait_for(self.executor, predicate, timeout_s)

    def spin_for(self, duration_s):
        wait_for(self.executor, lambda: False, duration_s)

    def _call(self, client, request):
        return call_service(self.executor, client, request)

    def transition(self, transition_id) -> bool:
        return self.lifecycle.transition(transition_id)

    def state(self) -> str:
        return self.lifecycle.state()

    def enable(self):
        return self._call(self.enable_client, SetBool.Request(data=True))

    def overall(self):
        """Return the key-values and the status of a fresh overall /diagnostics status."""
        since = len(self.diag)
        assert self.wait(lambda: len(self.diag) > since, 10.0), 'no /diagnostics'
        status = self.diag[-1].status[0]
        assert status.name == 'leg_can_driver'
        return {kv.key: kv.value for kv in status.values}, status

    def targets(self):
        return [self.emu.last_rpdo(leg)[1] for leg in LEGS]

    def rpdos(self):
        return [d['rpdos'] for d in self.emu.status()['drives'].values()]

    def master_heartbeat_s(self):
        return [d['master_hb_s'] for d in self.emu.status()['drives'].values()]

    def drives_ready(self):
        statuses = self.node.diagnostics()[1:7]
        return len(statuses) == 6 and all(
            {kv.key: kv.value for kv in s.values}['configuration'] == 'configured'
            for s in statuses)

    def enable_and_move(self, velocity=0.02):
        assert self.wait(lambda: self.forces and all(
            math.isfinite(f) for f in parse_leg_forces(self.forces[-1]))
            and self.drives_ready(), 30.0), 'no valid forces or drives not configured'
        response = self.enable()
        assert response.success, response.message
        self.velocity = velocity
        counts = int(round(velocity * 1e6))
        assert self.wait(lambda: self.targets() == [counts] * 6, 5.0), self.targets()
        assert self.wait(lambda: all(self.emu.drive_state(leg) is cia402.State.OPERATION_ENABLED
                                     for leg in LEGS), 5.0)

    def never(self, predicate, duration_s):
        """Spin ``duration_s``; return the first value for which ``predicate`` held, or None."""
        seen = []

        def check():
            if predicate():
                seen.append(True)
            return bool(seen)
        self.wait(check, duration_s)
        return seen or None

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        self.probe.destroy_node()
        self.emu.stop()
        self.ebus.shutdown()


@pytest.fixture
def orchestrate(ros_context, no_leaked_buses):  # noqa: F811
    made = []

    def make(**kwargs):
        rig = Orchestrator(ros_context, **kwargs)
        made.append(rig)
        return rig
    yield make
    for rig in made:
        rig.close()


def test_configure_activate_deactivate_cleanup_configure_again(orchestrate):
    rig = orchestrate()
    rig.velocity = 0.02                       # a planner commanding from the start
    rig.spin_for(0.5)
    # Unconfigured: no bus, no heartbeat, no RPDO, nothing published.
    assert rig.state() == 'unconfigured'
    assert rig.node.managed_state is ManagedState.UNCONFIGURED
    assert rig.master_heartbeat_s() == [None] * 6 and rig.rpdos() == [0] * 6
    assert rig.forces == []
    values, status = rig.overall()
    assert values['lifecycle'] == 'unconfigured' and status.level == LEVELS[Level.WARN]
    assert 'waiting for configure' in status.message
    assert len(rig.node.diagnostics()) == 1           # no bus, no drive to report
    response = rig.enable()
    assert not response.success and 'unconfigured' in response.message

    # Configure: the master runs (heartbeat, guards, target 0) but nothing is published and
    # commands are ignored.
    assert rig.transition(_CONFIGURE)
    assert rig.state() == 'inactive'
    assert rig.wait(lambda: None not in rig.master_heartbeat_s(), 5.0)
    assert rig.wait(rig.drives_ready, 30.0)
    assert rig.never(lambda: rig.targets() != [0] * 6, 0.5) is None, rig.targets()
    assert rig.forces == []
    values, status = rig.overall()
    assert values['lifecycle'] == 'inactive' and int(values['ignored_commands']) > 0
    assert status.level == LEVELS[Level.WARN] and status.message.startswith('inactive')
    response = rig.enable()
    assert not response.success and 'inactive' in response.message, response.message
    assert all(rig.emu.drive_state(leg) is not cia402.State.OPERATION_ENABLED for leg in LEGS)

    # Activate: /legs/force flows; enabling moves the legs.
    assert rig.transition(_ACTIVATE)
    assert rig.state() == 'active'
    assert rig.wait(lambda: len(rig.forces) > 5, 5.0)
    assert parse_leg_forces(rig.forces[-1]) == pytest.approx(FORCES, abs=0.5)
    rig.enable_and_move(0.02)
    start = [rig.emu.rod_extension_m(leg) for leg in LEGS]
    assert rig.wait(lambda: all(rig.emu.rod_extension_m(leg) > s + 0.002
                                for leg, s in zip(LEGS, start)), 5.0)

    # Deactivate while moving: every target 0 and quick stop at once, /legs/force stops,
    # the commands (still 0.02 m/s) are ignored.
    t0 = time.monotonic()
    assert rig.transition(_DEACTIVATE)
    overall = {kv.key: kv.value for kv in rig.node.diagnostics()[0].values}
    assert overall['supervisor_state'] == 'stopping', overall   # latched at the transition
    assert rig.wait(lambda: rig.targets() == [0] * 6, 2.0), rig.targets()
    assert time.monotonic() - t0 < 2.0          # generous: the stop latched at the transition
    assert rig.wait(lambda: all(rig.emu.drive_state(leg) in _STOPPED for leg in LEGS), 3.0), \
        [rig.emu.drive_state(leg) for leg in LEGS]
    assert all(d['quick_stop_cw_s'] is not None for d in rig.emu.status()['drives'].values())
    assert rig.state() == 'inactive'
    rig.spin_for(0.4)                           # a /legs/force already in flight may land
    published = len(rig.forces)
    assert rig.never(lambda: rig.targets() != [0] * 6, 0.6) is None, rig.targets()
    assert len(rig.forces) == published, 'published /legs/force while inactive'
    assert all(rig.emu.drive_state(leg) is not cia402.State.OPERATION_ENABLED for leg in LEGS)
    hb = rig.master_heartbeat_s()
    assert rig.wait(lambda: all(a > b for a, b in zip(rig.master_heartbeat_s(), hb)), 2.0), \
        'inactive: the master heartbeat must go on (the drives stay guarded, not silent)'

    # Activate again: the legs stay stopped until a new /legs/enable.
    assert rig.transition(_ACTIVATE)
    assert rig.wait(lambda: len(rig.forces) > published + 5, 5.0)
    assert rig.never(lambda: rig.targets() != [0] * 6, 0.6) is None, rig.targets()
    rig.enable_and_move(0.01)

    # Deactivate, cleanup: quick stop then disable voltage, the heartbeat stops, the bus is
    # released (no_leaked_buses checks the node's own Bus object is shut down).
    assert rig.transition(_DEACTIVATE)
    assert rig.wait(lambda: rig.targets() == [0] * 6, 2.0)
    assert rig.transition(_CLEANUP)
    assert rig.state() == 'unconfigured'
    drives = rig.emu.status()['drives'].values()
    assert all(d['disable_cw_s'] is not None for d in drives)
    assert rig.wait(lambda: all(rig.emu.drive_state(leg) is cia402.State.SWITCH_ON_DISABLED
                                for leg in LEGS), 3.0)
    rig.spin_for(0.4)                           # close() heartbeats for 0.1 s; let them land
    hb = rig.master_heartbeat_s()
    rig.spin_for(0.5)
    assert rig.master_heartbeat_s() == hb, 'a heartbeat after cleanup'
    assert len(rig.node.diagnostics()) == 1
    response = rig.enable()
    assert not response.success

    # Configure again: a new bus, the heartbeat resumes, and the legs work as before.
    assert rig.transition(_CONFIGURE)
    assert rig.wait(lambda: all(a > b for a, b in zip(rig.master_heartbeat_s(), hb)), 5.0)
    assert rig.transition(_ACTIVATE)
    rig.enable_and_move(0.02)
    values, status = rig.overall()
    assert values['lifecycle'] == 'active' and values['supervisor_state'] == 'enabled'


def test_failing_configure_leaves_it_unconfigured_with_the_reason(orchestrate):
    rig = orchestrate(interface='slcan', channel='/dev/bitnaza-no-such-adapter')
    assert not rig.transition(_CONFIGURE)
    assert rig.state() == 'unconfigured'
    reason = rig.node.configure_error
    assert reason.startswith('bus /dev/bitnaza-no-such-adapter: open failed'), reason
    values, status = rig.overall()
    assert values['lifecycle'] == 'unconfigured'
    assert status.message.startswith('unconfigured: configure failed: bus '
                                     '/dev/bitnaza-no-such-adapter: open failed'), status.message
    assert values['configure_error'] == reason
    # Nothing half-open: no heartbeat or RPDO anywhere, nothing published; it can be tried
    # again and an activate is refused without ending the process.
    assert not rig.transition(_ACTIVATE)
    assert not rig.transition(_CONFIGURE)
    assert rig.state() == 'unconfigured'
    rig.spin_for(0.3)
    assert rig.forces == [] and rig.rpdos() == [0] * 6


def test_one_missing_bus_fails_configure_and_closes_the_one_opened(orchestrate,
                                                                   no_leaked_buses):  # noqa
    adapter = SlcanPtyBus()                     # the adapter end of a present slcan bus
    try:
        rig = orchestrate(interface='slcan', **{
            'buses.channels': [adapter.slave_name, '/dev/bitnaza-second-adapter'],
            'buses.legs': ['1,2,3', '4,5,6']})
        assert not rig.transition(_CONFIGURE)
        assert rig.node.configure_error.startswith(
            'bus /dev/bitnaza-second-adapter: open failed'), rig.node.configure_error
        assert rig.state() == 'unconfigured'
        # The first bus was opened (python-can's slcan on the pty); no_leaked_buses fails
        # the test at teardown unless configure shut it down again.
        # Buses built: the adapter end, the emulator's virtual bus, the driver's first slcan.
        assert len(no_leaked_buses) == 3, [ref() for ref in no_leaked_buses]
    finally:
        adapter.shutdown()


def test_a_bus_whose_legs_do_not_match_fails_configure(orchestrate):
    rig = orchestrate(**{'buses.channels': ['a', 'b'], 'buses.legs': ['1,2,3']})
    assert not rig.transition(_CONFIGURE)
    assert 'buses.legs has 1 entries for 2 buses.channels' in rig.node.configure_error
    assert rig.state() == 'unconfigured'


def test_autostart_reaches_active_by_itself(orchestrate):
    rig = orchestrate(autostart=True)
    assert rig.wait(lambda: rig.node.managed_state is ManagedState.ACTIVE, 10.0)
    assert rig.state() == 'active'
    assert rig.wait(lambda: len(rig.forces) > 5, 5.0)
    rig.enable_and_move(0.02)
    # An operator's deactivate is never undone by the autostart.
    assert rig.transition(_DEACTIVATE)
    rig.spin_for(1.5)
    assert rig.state() == 'inactive'
    assert rig.targets() == [0] * 6


def test_autostart_on_a_missing_adapter_keeps_waiting_and_publishes_nothing(orchestrate):
    rig = orchestrate(autostart=True, interface='slcan', channel='/dev/bitnaza-not-yet')
    rig.spin_for(1.5)
    assert rig.state() == 'unconfigured'
    values, status = rig.overall()
    assert status.message.startswith('waiting for the buses: bus /dev/bitnaza-not-yet: '
                                     'open failed'), status.message
    assert status.level == LEVELS[Level.WARN]
    assert rig.forces == []


def test_shutdown_from_active_stops_and_releases(orchestrate):
    rig = orchestrate()
    assert rig.transition(_CONFIGURE) and rig.transition(_ACTIVATE)
    rig.enable_and_move(0.02)
    assert rig.transition(_ACTIVE_SHUTDOWN)
    assert rig.state() == 'finalized'
    assert rig.wait(lambda: rig.targets() == [0] * 6, 1.0), rig.targets()
    assert all(d['quick_stop_cw_s'] is not None and d['disable_cw_s'] is not None
               for d in rig.emu.status()['drives'].values())
    assert rig.wait(lambda: all(rig.emu.drive_state(leg) is cia402.State.SWITCH_ON_DISABLED
                                for leg in LEGS), 3.0)
    values, status = rig.overall()
    assert values['lifecycle'] == 'finalized'

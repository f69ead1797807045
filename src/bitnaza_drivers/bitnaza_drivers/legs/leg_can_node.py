"""
The ``leg_can_driver`` node: the legs' CAN bus(es) in ROS 2, a managed (lifecycle) node.

Thin: the cycle (drives, sensors, safety, bus health) is :class:`LegCanMaster` in
:mod:`bitnaza_drivers.legs.leg_can_bus`; this node declares the parameters, opens the buses (or
takes open ones from the constructor), runs the cycle from a timer (never blocking: frames
arrive through reader threads), subscribes to ``/leg_<i>/cylinder_command``, serves
``/legs/enable``, ``/legs/stop``, ``/legs/recover``, ``/legs/tare`` and publishes
``/legs/force`` (minus the tare's ``force_offset_n``),
``/legs/cylinder_state`` and ``/diagnostics``.

The lifecycle: ``configure`` opens the buses (it fails, with the reason, when one cannot be
opened) and starts the master and its cycle: the drives' guards are written by SDO and NMT
start follows from the cycle, never waited for in the transition. While *inactive* the cycle
runs (heartbeat, SYNC, guards, bus health) with target velocity 0 and the drives disabled or
quick-stopped; commands are ignored and ``/legs/enable`` is refused; nothing is published
on ``/legs/force`` or ``/legs/cylinder_state``. ``activate`` starts publishing and accepting
commands (the legs still need ``/legs/enable``); ``deactivate`` quick-stops every drive with
target 0 (a later activate needs a new ``/legs/enable``); ``cleanup`` and ``shutdown`` send
quick stop and disable voltage and release the buses. With ``autostart`` (the default) the
node configures itself (retried every ``AUTOSTART_RETRY_S`` until the buses open) and
activates, so that ``ros2 run`` works unmanaged.

The drives guard themselves (see :mod:`bitnaza_drivers.legs.leg_can_bus`): the heartbeat consumer
time, the abort-connection option, the drives' producer heartbeat and extra vendor SDO
writes are parameters, all read-only. ``cycle_thread_priority`` > 0 puts the thread that runs
the cycle at SCHED_FIFO with that priority where the OS permits (CAP_SYS_NICE or an rtprio
limit), with a warning otherwise. ``destroy_node`` (every way the process ends that runs
Python) sends zero velocity with quick stop, then disable voltage, and releases the buses.
"""
import dataclasses
import os
import sys
import time
from typing import cast, Dict, List, Mapping, Optional, Sequence, Tuple, Union

import can
from rclpy.clock import Clock, ClockType
from rclpy.lifecycle import LifecycleState, TransitionCallbackReturn
from sensor_msgs.msg import JointState

from bitnaza_drivers.legs import cia402
from bitnaza_drivers.legs.force_sensor import default_dbc_path
from bitnaza_drivers.legs.force_sensor import ForceSensorBank
from bitnaza_drivers.legs.force_tare import ForceTare, TareConfig
from bitnaza_drivers.legs.leg_can_bus import (BusLink, GuardState, LegCanError, LegCanMaster,
                                              MasterConfig)
from bitnaza_drivers.legs.leg_safety import LegSafetySupervisor, SafetyConfig
from bitnaza_drivers.legs.operator_interface import (check_stop_rules, check_tare,
                                                     create_command_subscriptions,
                                                     create_leg_services, create_tare_service,
                                                     MAX_TIMEOUT_S, READ_ONLY, SAFETY,
                                                     STOP_RULE_PARAMS, STOP_RULE_SOURCES,
                                                     TARE, TARE_PARAMS, TARE_SOURCES,
                                                     tare_diagnostics)
from bitnaza_drivers.legs.slcan_bus import diagnostic_counts, SlcanBus
from bitnaza_msgs_py import contract
from bitnaza_msgs_py.in_process import create_linked_publisher
from bitnaza_msgs_py.lifecycle_tools import DeviceDriverNode, ManagedState, transition_result
from bitnaza_msgs_py.joint_state_cdr import SampleTime
from bitnaza_msgs_py.messages import (build_diagnostic_status, cylinder_state_sample,
                                      diagnostic_level, leg_forces_sample, Level)
from bitnaza_msgs_py.node_tools import DiagnosticsPublisher, ParameterSet, run_node
from bitnaza_msgs_py.parameter_table import Param, ParameterTable
from bitnaza_msgs_py.qos import qos_for

BusSpec = Union[can.BusABC, Sequence[Tuple[can.BusABC, Sequence[int]]]]
MASTER = 'master'
# Autostart retries ``configure`` (opening the buses: it never waits for a device) this often.

# The node's parameters: the CAN master's settings (defaults from MasterConfig), the
# stop rules and the tare shared with mock_hardware (operator_interface), and the node's
# own (buses, rates, the DBC). Every one is read-only except the soft stroke limits and the
# tare's.
TABLE = ParameterTable({MASTER: MasterConfig(), **STOP_RULE_SOURCES, **TARE_SOURCES}, [
    Param('interface', 'python-can interface', default='socketcan',
          choices=('socketcan', 'slcan', 'virtual', 'pcan', 'kvaser'), read_only=True),
    Param('channel', 'python-can channel (one bus for all legs when buses.channels is '
          'empty)', default='can0', read_only=True),
    Param('bitrate', 'CAN bit rate [bit/s]', 'bit/s', 10_000, 1_000_000,
          field='master.bitrate', read_only=True),
    Param('buses.channels', 'one channel per bus (empty: channel)', default=('',),
          kind='str_list', read_only=True),
    Param('buses.legs', "legs on each bus, e.g. ['1,2,3', '4,5,6']", default=('',),
          kind='str_list', read_only=True),
    Param('dbc_file', 'force sensor DBC (empty: share/bitnaza_drivers/config/legs.dbc)',
          default='', read_only=True),
    Param('cycle_rate_hz', 'control cycle rate', 'Hz', 10.0, 2000.0, default=250.0,
          read_only=True),
    Param('counts_per_metre', 'drive units per metre', 'count/m', 1.0, 1e9,
          field='master.counts_per_metre', read_only=True),
    Param('mode', 'drive mode of operation', field='master.mode',
          choices=tuple(sorted(cia402.MODES)), read_only=True),
    *STOP_RULE_PARAMS,
    *TARE_PARAMS,
    Param('heartbeat_timeout_s', f'a drive heartbeat silent this long is a fault '
          f'({READ_ONLY}; hard limit {MAX_TIMEOUT_S} s)', 's', 0.01, MAX_TIMEOUT_S,
          field='master.heartbeat_timeout_s', read_only=True),
    Param('master_heartbeat_period_s', f'period of our own heartbeat, sent from the control '
          f'cycle (at most once per cycle) ({READ_ONLY})', 's', 0.001, 0.15,
          field='master.master_heartbeat_period_s', read_only=True),
    Param('master_node_id', 'node id of our heartbeat (the drives consume it)', '', 1, 127,
          field='master.master_node_id', read_only=True),
    Param('heartbeat_consumer_time_s', f'the drives stop (0x6007) when our heartbeat is '
          f'silent this long; written to 0x1016:1; 0 = three master_heartbeat_period_s '
          f'({READ_ONLY}; hard limit {MAX_TIMEOUT_S} s)', 's', 0.0, MAX_TIMEOUT_S,
          field='master.heartbeat_consumer_time_s', read_only=True),
    Param('abort_connection_option', f'0x6007 written to every drive, what it does when our '
          f'heartbeat is lost (CiA 402: 1 fault, 2 disable voltage, 3 quick stop: ramp down, '
          f'then fault; 0 "no action" is not allowed) ({READ_ONLY})', '', 1, 3,
          field='master.abort_connection_option', read_only=True),
    Param('drive_heartbeat_period_s', f'producer heartbeat 0x1017 written to every drive; '
          f'must be < heartbeat_timeout_s / 2 ({READ_ONLY})', 's', 0.01, 0.25,
          field='master.drive_heartbeat_period_s', read_only=True),
    Param('drive_sdo_writes', 'extra SDO writes to every drive after the guards, '
          '"index,subindex,size,value" each (e.g. a vendor RPDO timeout "0x2010,0,2,20"); '
          'written, read back and compared; read-only', default=('',), kind='str_list',
          read_only=True),
    Param('sdo_timeout_s', 'time to wait for one SDO answer', 's', 0.005, 1.0,
          field='master.sdo_timeout_s', read_only=True),
    Param('sdo_retries', 'retries of an unanswered SDO transfer before the drive counts as '
          'unconfigurable (it cannot be enabled)', '', 0, 20, field='master.sdo_retries',
          read_only=True),
    Param('cycle_thread_priority', 'SCHED_FIFO priority of the thread running the control '
          'cycle and of the CAN reader threads it starts (0: normal scheduling; needs '
          'CAP_SYS_NICE or an rtprio limit, else a warning) (read-only after start-up)', '',
          0, 99, default=0, read_only=True),
    Param('sense_deadline_fraction', 'when a force frame of this SYNC is missing, the sense '
          'phase publishes /legs/force this fraction of the cycle after the tick (the last '
          'valid values); the loop has the rest of the cycle to get the commands in',
          '1', 0.1, 0.9, field='master.sense_deadline_fraction', read_only=True),
    Param('early_rpdo', 'write the RPDO of a command as soon as it is in, under the same '
          'safety rules judged at that moment (once per leg and cycle); the tick writes it '
          'again only when its own decision differs, so the drives apply the decision of the '
          'tick at SYNC either way; false: every RPDO at the tick',
          field='master.early_rpdo', read_only=True),
    Param('enable_timeout_s', 'no enable progress this long is a fault', 's', 0.05, 30.0,
          field='master.enable_timeout_s', read_only=True),
    Param('rated_torque_nm', 'rated torque (torque actual is per mille)', 'N m', 0.0, 1e4,
          field='master.rated_torque_nm', read_only=True),
    Param('diagnostics_period_s', 'diagnostics publishing period', 's', 0.05, 60.0,
          default=1.0, read_only=True),
    Param('autostart', 'configure (retried until the buses open) and activate by itself at '
          'start-up; false leaves the node unconfigured for an orchestrator (lifecycle '
          'services)', default=True, read_only=True),
])


def parse_leg_groups(groups: Sequence[str]) -> List[Tuple[int, ...]]:
    """Parse ``['1,2,3', '4,5,6']`` into leg tuples; raise ValueError when malformed."""
    out = []
    for text in groups:
        try:
            out.append(tuple(int(x) for x in str(text).split(',') if x.strip()))
        except ValueError as exc:
            raise ValueError(f'buses.legs entry {text!r} is not a comma-separated list') \
                from exc
    return out


def parse_sdo_writes(texts: Sequence[str]) -> Tuple[cia402.SdoWrite, ...]:
    """Parse the ``drive_sdo_writes`` entries (empty ones skipped); raise ValueError."""
    writes = []
    for text in texts:
        if not text:
            continue
        try:
            writes.append(cia402.parse_sdo_write(text))
        except cia402.CanOpenError as exc:
            raise ValueError(f'drive_sdo_writes: {exc}') from exc
    return tuple(writes)


def master_config(values: Mapping[str, object]) -> MasterConfig:
    """Return the CAN master's settings from the node's parameter values."""
    config = cast(MasterConfig, TABLE.build(values)[MASTER])
    return dataclasses.replace(config, extra_sdo_writes=parse_sdo_writes(
        [str(t) for t in values.get('drive_sdo_writes', ())]))


class LegCanDriverNode(DeviceDriverNode):
    """CANopen master of the six legs (CiA 402 cylinders + force sensors), a managed node."""

    RELEASED = 'drives stopped, buses released'

    def __init__(self, buses: Optional[BusSpec] = None, **kwargs) -> None:
        """
        Create the node (unconfigured: no bus is opened before ``configure``).

        :param buses: already-open python-can bus(es) (tests): one bus for all legs or a list
            of (bus, legs), used by every ``configure`` and never shut down by the node;
            None opens them from the ``interface``/``channel``/``buses.*`` parameters at
            ``configure`` (and reopens them after a failure)
        :param kwargs: forwarded to :class:`rclpy.lifecycle.LifecycleNode`
        """
        super().__init__('leg_can_driver', **kwargs)
        p = ParameterSet(self, on_change=self._apply)
        self.params = p
        v = p.declare_table(TABLE)
        p.add_check(check_stop_rules)
        p.add_check(check_tare)
        p.add_check(self._check_heartbeats)
        p.add_check(self._check_sdo_writes)
        # What the parameters apply to exists before they are applied (p.finish); the
        # buses open only at configure, after the start-up values passed every check.
        self.supervisor = LegSafetySupervisor()
        self.sensors = ForceSensorBank(str(v['dbc_file']) or default_dbc_path())
        self.tare = ForceTare()
        # sense_phases: SYNCs whose answers were published; sense_overdue: of those, the
        # ones the next tick ran itself (the executor was late: the tick came before the
        # phase), before its own cycle, so their commands still go out in that cycle.
        self.stats: Dict[str, float] = dict(cycles=0, sense_phases=0, sense_overdue=0,
                                            overruns=0,
                                            cycle_time_max_s=0.0,
                                            cycle_time_sum_s=0.0, bad_commands=0,
                                            ignored_commands=0)
        self.last_result = None
        self.priority_applied: Optional[bool] = None   # None: not asked for
        self.master: Optional[LegCanMaster] = None     # exists from configure to cleanup
        self._given_buses = buses
        self._last_tick_s: Optional[float] = None
        # True while the sense phase publishes: the commands computed from it (in bringup's
        # process, inside that call) are written ahead in one go after it.
        self._sensing = False
        p.finish()
        v = p.values
        self.config = master_config(v)
        self._period_s = 1.0 / v['cycle_rate_hz']
        self._start_s = time.monotonic()
        # Plain publishers gated by the node (a LifecyclePublisher drops silently, and
        # /diagnostics goes out in every state).
        # /legs/force is the loop's first hop: linked in bringup's process (in_process).
        self._force_pub = create_linked_publisher(self, JointState, contract.LEGS_FORCE.name,
                                                  qos_for(contract.LEGS_FORCE))
        self._state_pub = create_linked_publisher(self, JointState,
                                                  contract.LEGS_CYLINDER_STATE.name,
                                                  qos_for(contract.LEGS_CYLINDER_STATE))
        self.intake = create_command_subscriptions(self, self._command,
                                                   self._count_bad_command)
        create_leg_services(self, self._enable, self._quick_stop, self._recover)
        create_tare_service(self, self.tare, lambda: self.supervisor.enabled)
        self._diag = DiagnosticsPublisher(self)
        # The cycle is the drives' heartbeat: always on the steady clock, never on a simulated
        # one (use_sim_time only changes the stamps). It runs from configure to cleanup.
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._timer = self.create_timer(self._period_s, self._tick, clock=steady)
        self._timer.cancel()
        # The sense phase (LegCanMaster.sense, publishes /legs/force): a task handed to the
        # executor by the CAN reader thread once this SYNC's force frames are in (the
        # EventsExecutor has no guard conditions), or this deadline timer when one is not.
        self._sense_late = self.create_timer(self.config.sense_deadline_fraction
                                             * self._period_s, self._sense, clock=steady)
        self._sense_late.cancel()
        self._diag_timer = self.create_timer(v['diagnostics_period_s'], self._publish_diag,
                                             clock=steady)
        self.start_managing(v['autostart'])

    # -- set-up ---------------------------------------------------------------------------
    @staticmethod
    def _check_heartbeats(v: Dict[str, object]) -> Optional[str]:
        period = max(float(v['master_heartbeat_period_s']), 1.0 / float(v['cycle_rate_hz']))
        consumer = float(v['heartbeat_consumer_time_s']) or 3.0 * period
        if consumer < 2.0 * period:
            return (f'heartbeat_consumer_time_s = {consumer} s must be at least twice the '
                    f'master heartbeat period ({period} s)')
        if 2.0 * float(v['drive_heartbeat_period_s']) >= float(v['heartbeat_timeout_s']):
            return 'drive_heartbeat_period_s must be < heartbeat_timeout_s / 2'
        return None

    @staticmethod
    def _check_sdo_writes(v: Dict[str, object]) -> Optional[str]:
        try:
            parse_sdo_writes([str(t) for t in v['drive_sdo_writes']])
        except ValueError as exc:
            return str(exc)
        return None

    def _apply_priority(self) -> None:
        priority = int(self.params.values['cycle_thread_priority'])
        if priority <= 0:
            return
        try:
            # pid 0: the calling thread, the one that runs the cycle timer.
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            self.priority_applied = True
            self.get_logger().info(f'cycle thread at SCHED_FIFO priority {priority}')
        except (PermissionError, OSError, AttributeError) as exc:
            self.priority_applied = False
            self.get_logger().warning(
                f'cycle_thread_priority {priority}: SCHED_FIFO not permitted ({exc}); the '
                f'cycle runs at normal priority (grant CAP_SYS_NICE or an rtprio limit, see '
                f'docs/leg_can_driver.md)')

    def _apply(self, values: Dict[str, object]) -> None:
        configs = TABLE.build(values)
        safety = cast(SafetyConfig, configs[SAFETY])
        self.tare.config = cast(TareConfig, configs[TARE])
        self.supervisor.config = safety
        self.sensors.timeout_s = safety.force_timeout_s
        self.sensors.range_n = (safety.force_min_n, safety.force_max_n)

    def _links(self, buses: Optional[BusSpec]) -> Tuple[List[BusLink], bool]:
        if isinstance(buses, can.BusABC):
            return [BusLink(buses, contract.LEG_NUMBERS, str(buses.channel_info))], False
        if buses is not None:
            return [BusLink(bus, legs, f'bus{i}') for i, (bus, legs) in enumerate(buses)], False
        v = self.params.values
        channels = [str(c) for c in v['buses.channels'] if c]
        groups = parse_leg_groups([str(g) for g in v['buses.legs'] if g])
        if not channels:
            channels, groups = [v['channel']], [contract.LEG_NUMBERS]
        if len(groups) != len(channels):
            raise ValueError(f'buses.legs has {len(groups)} entries for {len(channels)} '
                             f'buses.channels')
        links = []
        for channel, legs in zip(channels, groups):
            links.append(BusLink(None, legs, channel, factory=self._factory(channel)))
        return links, True

    def _factory(self, channel: str):
        v = self.params.values
        kwargs = dict(interface=v['interface'], channel=channel, bitrate=v['bitrate'])
        if v['interface'] == 'slcan':
            # python-can's slcan reads a byte per call and falls behind (docs/latency.md).
            bitrate = v['bitrate']
            return lambda: SlcanBus(channel, bitrate=bitrate)
        if v['interface'] == 'virtual':
            kwargs = dict(interface='virtual', channel=channel, receive_own_messages=False)
        return lambda: can.Bus(**kwargs)

    # -- the lifecycle --------------------------------------------------------------------

    def _open_master(self) -> Tuple[Optional[LegCanMaster], str]:
        """Open the buses and build the master; return (master, '') or (None, reason)."""
        try:
            links, owned = self._links(self._given_buses)
        except ValueError as exc:
            return None, str(exc)
        down = [link for link in links if not link.up]
        reason = '; '.join(f'bus {link.name}: {link.stats.last_error}' for link in down)
        master = None
        if not down:
            try:
                master = LegCanMaster(links, self.sensors, self.supervisor, self.config,
                                      owns_buses=owned)
            except LegCanError as exc:
                reason = str(exc)
        if master is None:
            for link in links:
                link.close(shutdown=owned)
        return master, reason

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Open the buses and start the master; fail with the reason when a bus will not open."""
        if self.priority_applied is None and self.params.values['cycle_thread_priority'] > 0:
            # Before the buses open: their reader threads inherit the policy of the thread
            # that starts them (Linux), so a frame is taken off the bus as soon as it is in,
            # not after the normal-priority threads of the machine.
            self._apply_priority()
        master, reason = self._open_master()
        if master is None:
            return self._configure_failed(reason)
        self._configure_error = ''
        # Whatever an earlier session left: the legs start disabled, every request stale.
        self.supervisor.set_enabled(False, time.monotonic())
        self.master = master
        master.on_sensed = self._wake_sense
        self.last_result = None
        self._last_tick_s = None
        self._start_s = time.monotonic()
        master.start(self._start_s)
        self._managed = ManagedState.INACTIVE
        self._timer.reset()
        v = self.params.values
        self.get_logger().info(
            f'configured: leg CAN driver on {[link.name for link in master.links]} at '
            f'{v["cycle_rate_hz"]} Hz, mode {v["mode"]}, DBC {self.sensors.dbc_path}; drives '
            f'stop {self.config.consumer_time_s:.3f} s after our last heartbeat (0x6007 = '
            f'{self.config.abort_connection_option})')
        return transition_result(True)

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Start publishing and accepting commands (the legs still need /legs/enable)."""
        self._managed = ManagedState.ACTIVE
        self.get_logger().info('active: publishing, accepting commands; legs disabled until '
                               '/legs/enable')
        return transition_result(True)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Quick-stop every drive with target 0; stop publishing and accepting commands."""
        self._managed = ManagedState.INACTIVE
        self.supervisor.quick_stop(time.monotonic())
        self.get_logger().warning('inactive: every drive quick-stopped with target 0; '
                                  'commands ignored (activate, then /legs/enable)')
        return transition_result(True)

    def _release(self, managed: ManagedState) -> None:
        self._stop_timers()
        self._managed = managed
        self.supervisor.quick_stop(time.monotonic())
        master, self.master = self.master, None
        if master is not None:
            master.close()
            self.get_logger().info(f'released {[link.name for link in master.links]}')

    def _stop_timers(self) -> None:
        """Stop the cycle and its sense phase (configure starts the cycle again)."""
        for timer in (self._timer, self._sense_late):
            timer.cancel()

    # -- callbacks ------------------------------------------------------------------------
    def _count_bad_command(self) -> None:
        self.stats['bad_commands'] += 1

    def _command(self, leg: int, velocity_m_per_s: float, now_s: float) -> None:
        # Only an active node takes commands; a command while inactive never reaches the
        # supervisor, so no later enable can act on it.
        if self._managed is not ManagedState.ACTIVE or self.master is None:
            self.stats['ignored_commands'] += 1
            return
        self.master.command(leg, velocity_m_per_s, now_s)
        if not self._sensing:
            self.master.write_commands(now_s)

    def _enable(self, enabled: bool, now_s: float) -> Tuple[bool, str]:
        if not enabled or self.master is None:
            if enabled:
                return False, f'enable refused: leg_can_driver is {self._managed.value} ' \
                    f'(configure and activate it first)'
            return self.supervisor.set_enabled(False, now_s)
        if self._managed is not ManagedState.ACTIVE:
            return False, f'enable refused: leg_can_driver is {self._managed.value} ' \
                f'(activate it first)'
        return self.master.enable(True, now_s)

    def _quick_stop(self, now_s: float) -> None:
        self.supervisor.quick_stop(now_s)

    def _recover(self, now_s: float) -> None:
        if self.master is not None:
            self.master.recover(now_s)
        else:
            self.supervisor.recover(now_s)

    def _tick(self) -> None:
        if self.priority_applied is None and self.params.values['cycle_thread_priority'] > 0:
            self._apply_priority()
        start = time.monotonic()
        if self._last_tick_s is not None and start - self._last_tick_s > 1.5 * self._period_s:
            self.stats['overruns'] += 1
        self._last_tick_s = start
        master = self.master
        if master is None:          # the timer runs from configure to cleanup only
            return
        # A late executor can run this tick before the last SYNC's sense phase (both due):
        # run it first, so that its sample is published and the commands computed from it
        # (in bringup's process, inside the publish) still go out in this cycle's RPDOs.
        now = start
        if master.sense_due and self._sense():
            self.stats['sense_overdue'] += 1
            now = time.monotonic()  # the cycle judges what it has at the time it runs
        master = self.master
        if master is None:          # a linked callback of that phase released the node
            return
        result = master.cycle(now)
        self._sense_late.reset()
        self.last_result = result
        if self._managed is ManagedState.ACTIVE:
            self._state_pub.publish(cylinder_state_sample(self._stamp(), result.extension_m,
                                                          result.velocity_m_per_s,
                                                          result.torque_nm))
        for event in result.events:
            self.get_logger().warning(event, throttle_duration_sec=1.0)
        elapsed = time.monotonic() - start
        self.stats['cycles'] += 1
        self.stats['cycle_time_sum_s'] += elapsed
        self.stats['cycle_time_max_s'] = max(self.stats['cycle_time_max_s'], elapsed)

    def _stamp(self) -> SampleTime:
        """Return the node clock's time as a stamp (no message object: in_process)."""
        return SampleTime.from_nanoseconds(self.get_clock().now().nanoseconds)

    def _wake_sense(self) -> None:
        # CAN reader thread: create_task is thread-safe and wakes the executor.
        executor = self.executor
        if executor is not None:
            executor.create_task(self._sense)

    def _sense(self) -> bool:
        """Run the last SYNC's sense phase if it is still due; return True if it ran."""
        master = self.master
        if master is None:          # released or destroyed: a task queued before is moot
            return False
        self._sense_late.cancel()
        sensed = master.sense(time.monotonic())
        if sensed is None:          # this SYNC's phase already ran
            return False
        self.stats['sense_phases'] += 1
        # The offsets apply to what is published only: the stop rules judged the raw value.
        self.tare.feed(sensed.forces_n, self.supervisor.enabled)
        if self._managed is ManagedState.ACTIVE:
            self._sensing = True
            try:
                self._force_pub.publish(leg_forces_sample(self._stamp(),
                                                          self.tare.corrected(sensed.forces_n)))
            finally:
                self._sensing = False
            if self.master is not None:      # a linked callback may have released it
                self.master.write_commands(time.monotonic())
        return True

    def _overall(self, decision) -> Tuple[Level, str]:
        """Return the overall (level, message) in this lifecycle state."""
        faults = self.supervisor.faults()
        if self._managed is ManagedState.FINALIZED:
            return diagnostic_level(False, degraded=True), 'finalized (shut down): buses released'
        if self._managed is ManagedState.UNCONFIGURED:
            waiting = self.autostarting
            if self._configure_error:
                head = 'waiting for the buses' if waiting else 'unconfigured: configure failed'
                return diagnostic_level(False, degraded=True), f'{head}: {self._configure_error}'
            return diagnostic_level(False, degraded=True), (
                'starting' if waiting else 'unconfigured: waiting for configure (lifecycle '
                'services)')
        if self._managed is ManagedState.INACTIVE:
            # Deactivated on purpose: the quick stop is the state asked for, not a fault.
            return diagnostic_level(fault=bool(faults), degraded=True), '; '.join(
                ['inactive: target 0, drives disabled or quick-stopped, commands ignored']
                + faults[:3])
        level = diagnostic_level(
            fault=bool(decision and decision.quick_stop) or bool(faults),
            degraded=not (decision and decision.enabled))
        return level, ('; '.join(decision.reasons[:4]) if decision and decision.reasons
                       else 'moving')

    def diagnostics(self) -> list:
        """Return the DiagnosticStatus list (overall; per leg and per bus once configured)."""
        now = time.monotonic()
        result = self.last_result
        s = self.stats
        decision = result.decision if result else None
        level, message = self._overall(decision)
        cycles = max(1, s['cycles'])
        out = [build_diagnostic_status(
            'leg_can_driver', level, message,
            {'lifecycle': self._managed.value, 'configure_error': self._configure_error,
             'cycles': s['cycles'], 'sense_phases': s['sense_phases'],
             'sense_overdue': s['sense_overdue'],
             'rpdos_ahead': self.master.rpdos_ahead if self.master else 0,
             'rpdos_ahead_replaced': self.master.rpdos_ahead_replaced if self.master else 0,
             'overruns': s['overruns'],
             'cycle_time_mean_s': f'{s["cycle_time_sum_s"] / cycles:.6f}',
             'cycle_time_max_s': f'{s["cycle_time_max_s"]:.6f}',
             'bad_commands': s['bad_commands'],
             'ignored_commands': s['ignored_commands'],
             'rejected_commands': ', '.join(
                 f'leg_{leg} {rule} {n}' for leg, rules in self.intake.rejected.items()
                 for rule, n in sorted(rules.items())),
             'consumer_time_s': f'{self.config.consumer_time_s:.3f}',
             'cycle_thread_priority': self.params.values['cycle_thread_priority'],
             'priority_applied': self.priority_applied,
             'enabled': self.supervisor.enabled,
             'supervisor_state': self.supervisor.state.value,
             **tare_diagnostics(self.tare)})]
        master = self.master
        if master is None:
            return out
        for leg, drive in master.drives.items():
            reading = self.sensors.reading(leg, now)
            hb_age = '' if drive.heartbeat_s is None else f'{now - drive.heartbeat_s:.3f}'
            ok = reading.valid and not drive.in_fault and not drive.heartbeat_lost
            guards = drive.guard_state
            failed = guards is GuardState.FAILED
            level = diagnostic_level(fault=not ok or failed, degraded=not drive.configured)
            message = 'ok' if ok else (reading.reason or drive.last_emcy or 'drive fault')
            if failed:
                message = f'guards not configured: {drive.guard_detail}'
            elif ok and not drive.configured:
                message = drive.guard_detail
            out.append(build_diagnostic_status(
                f'leg_can_driver: leg_{leg}', level, message,
                {'force_valid': reading.valid, 'force_reason': reading.reason,
                 'force_offset_n': f'{self.tare.offsets_n[leg - 1]:.3f}',
                 'drive_state': drive.machine.state.value,
                 'drive_error': drive.machine.error or '',
                 'nmt_state': drive.nmt_state, 'heartbeat_age_s': hb_age,
                 'heartbeat_lost': drive.heartbeat_lost, 'last_emcy': drive.last_emcy,
                 'configuration': guards.value,
                 'configuration_detail': drive.guard_detail,
                 'rejected_commands': sum(self.intake.rejected[leg].values()),
                 **self.sensors.counts(leg)}, hardware_id=f'node {leg}'))
        loads = master.bus_load(now - self._start_s)
        for link in master.links:
            st = link.stats
            out.append(build_diagnostic_status(
                f'leg_can_driver: bus {link.name}', diagnostic_level(fault=not link.up),
                link.state.value if link.up else f'{link.state.value}: {st.last_error}',
                {'state': link.state.value, 'legs': ','.join(map(str, link.legs)),
                 'frames_sent': st.frames_sent,
                 'frames_received': st.frames_received, 'send_errors': st.send_errors,
                 'error_frames': st.error_frames, 'extended_frames': st.extended_frames,
                 'remote_frames': st.remote_frames, 'bus_off': st.bus_off,
                 'reopens': st.reopens, 'reopen_failures': st.reopen_failures,
                 'bus_load_estimate': f'{loads[link.name]:.3f}',
                 'last_error': st.last_error, **diagnostic_counts(link.bus)},
                hardware_id=link.name))
        return out

    def _publish_diag(self) -> None:
        self._diag.publish(self.diagnostics())

    def destroy_node(self) -> None:
        """Zero velocity + quick stop, then disable voltage; release the buses; destroy."""
        try:
            self._stop_timers()
            master, self.master = self.master, None     # a second destroy_node sends nothing
            if master is not None:
                master.close()
        finally:
            super().destroy_node()


def main(args=None) -> int:
    """Run the leg CAN driver."""
    return run_node(LegCanDriverNode, args=args, executor_kind='auto')


if __name__ == '__main__':
    sys.exit(main())

"""
The ``leg_can_driver`` node: the legs' CAN bus(es) in ROS 2.

Thin: the cycle (drives, sensors, safety, bus health) is :class:`LegCanMaster` in
:mod:`bitnaza_drivers.legs.leg_can_bus`; this node declares the parameters, opens the buses (or
takes open ones from the constructor), runs the cycle from a timer (never blocking: frames
arrive through reader threads), subscribes to ``/leg_<i>/cylinder_command``, serves
``/legs/enable``, ``/legs/stop``, ``/legs/recover``, ``/legs/tare`` and publishes
``/legs/force`` (minus the tare's ``force_offset_n``),
``/legs/cylinder_state`` and ``/diagnostics``.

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
from rclpy.node import Node
from sensor_msgs.msg import JointState

from bitnaza_drivers.legs import cia402
from bitnaza_drivers.legs.force_sensor import default_dbc_path
from bitnaza_drivers.legs.force_sensor import ForceSensorBank
from bitnaza_drivers.legs.force_tare import ForceTare, TareConfig
from bitnaza_drivers.legs.leg_can_bus import BusLink, GuardState, LegCanMaster, MasterConfig
from bitnaza_drivers.legs.leg_safety import LegSafetySupervisor, SafetyConfig
from bitnaza_drivers.legs.operator_interface import (check_stop_rules, check_tare,
                                                     create_command_subscriptions,
                                                     create_leg_services, create_tare_service,
                                                     MAX_TIMEOUT_S, READ_ONLY, SAFETY,
                                                     STOP_RULE_PARAMS, STOP_RULE_SOURCES,
                                                     TARE, TARE_PARAMS, TARE_SOURCES,
                                                     tare_diagnostics)
from bitnaza_msgs_py import contract
from bitnaza_msgs_py.messages import (build_cylinder_state, build_diagnostic_status,
                                      build_leg_forces, diagnostic_level)
from bitnaza_msgs_py.node_tools import DiagnosticsPublisher, ParameterSet, run_node
from bitnaza_msgs_py.parameter_table import Param, ParameterTable
from bitnaza_msgs_py.qos import qos_for

BusSpec = Union[can.BusABC, Sequence[Tuple[can.BusABC, Sequence[int]]]]
MASTER = 'master'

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
          'cycle (0: normal scheduling; needs CAP_SYS_NICE or an rtprio limit, else a '
          'warning) (read-only after start-up)', '', 0, 99, default=0, read_only=True),
    Param('enable_timeout_s', 'no enable progress this long is a fault', 's', 0.05, 30.0,
          field='master.enable_timeout_s', read_only=True),
    Param('rated_torque_nm', 'rated torque (torque actual is per mille)', 'N m', 0.0, 1e4,
          field='master.rated_torque_nm', read_only=True),
    Param('diagnostics_period_s', 'diagnostics publishing period', 's', 0.05, 60.0,
          default=1.0, read_only=True),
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


class LegCanDriverNode(Node):
    """CANopen master of the six legs (CiA 402 cylinders + force sensors)."""

    def __init__(self, buses: Optional[BusSpec] = None, **kwargs) -> None:
        """
        Create the node.

        :param buses: already-open python-can bus(es) (tests): one bus for all legs or a list
            of (bus, legs); None opens them from the ``interface``/``channel``/``buses.*``
            parameters (and reopens them after a failure)
        :param kwargs: forwarded to :class:`rclpy.node.Node`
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
        # buses open only after the start-up values passed every check.
        self.supervisor = LegSafetySupervisor()
        self.sensors = ForceSensorBank(str(v['dbc_file']) or default_dbc_path())
        self.tare = ForceTare()
        self.stats: Dict[str, float] = dict(cycles=0, overruns=0, cycle_time_max_s=0.0,
                                            cycle_time_sum_s=0.0, bad_commands=0)
        self.last_result = None
        self.priority_applied: Optional[bool] = None   # None: not asked for
        self._last_tick_s: Optional[float] = None
        self._released = False
        p.finish()
        v = p.values
        self.config = master_config(v)
        links, owned = self._links(buses)
        self.master = LegCanMaster(links, self.sensors, self.supervisor, self.config,
                                   owns_buses=owned)
        self._period_s = 1.0 / v['cycle_rate_hz']
        self._start_s = time.monotonic()
        self.master.start(self._start_s)
        self._force_pub = self.create_publisher(JointState, contract.LEGS_FORCE.name,
                                                qos_for(contract.LEGS_FORCE))
        self._state_pub = self.create_publisher(JointState, contract.LEGS_CYLINDER_STATE.name,
                                                qos_for(contract.LEGS_CYLINDER_STATE))
        self.intake = create_command_subscriptions(self, self.master.command,
                                                   self._count_bad_command)
        create_leg_services(self, self.master.enable, self.master.quick_stop,
                            self.master.recover)
        create_tare_service(self, self.tare, lambda: self.supervisor.enabled)
        self._diag = DiagnosticsPublisher(self)
        # The cycle is the drives' heartbeat: always on the steady clock, never on a simulated
        # one (use_sim_time only changes the stamps).
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._timer = self.create_timer(self._period_s, self._tick, clock=steady)
        self._diag_timer = self.create_timer(v['diagnostics_period_s'], self._publish_diag,
                                             clock=steady)
        self.get_logger().info(
            f'leg CAN driver on {[link.name for link in links]} at {v["cycle_rate_hz"]} Hz, '
            f'mode {v["mode"]}, DBC {self.sensors.dbc_path}; drives stop '
            f'{self.config.consumer_time_s:.3f} s after our last heartbeat (0x6007 = '
            f'{self.config.abort_connection_option})')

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
            kwargs['sleep_after_open'] = 0.0
        if v['interface'] == 'virtual':
            kwargs = dict(interface='virtual', channel=channel, receive_own_messages=False)
        return lambda: can.Bus(**kwargs)

    # -- callbacks ------------------------------------------------------------------------
    def _count_bad_command(self) -> None:
        self.stats['bad_commands'] += 1

    def _tick(self) -> None:
        if self.priority_applied is None and self.params.values['cycle_thread_priority'] > 0:
            self._apply_priority()
        start = time.monotonic()
        if self._last_tick_s is not None and start - self._last_tick_s > 1.5 * self._period_s:
            self.stats['overruns'] += 1
        self._last_tick_s = start
        result = self.master.cycle(start)
        self.last_result = result
        stamp = self.get_clock().now().to_msg()
        # The offsets apply to what is published only: the stop rules judged the raw value.
        self.tare.feed(result.forces_n, self.supervisor.enabled)
        self._force_pub.publish(build_leg_forces(stamp, self.tare.corrected(result.forces_n)))
        self._state_pub.publish(build_cylinder_state(stamp, result.extension_m,
                                                     result.velocity_m_per_s,
                                                     result.torque_nm))
        for event in result.events:
            self.get_logger().warning(event, throttle_duration_sec=1.0)
        elapsed = time.monotonic() - start
        self.stats['cycles'] += 1
        self.stats['cycle_time_sum_s'] += elapsed
        self.stats['cycle_time_max_s'] = max(self.stats['cycle_time_max_s'], elapsed)

    def diagnostics(self) -> list:
        """Return the DiagnosticStatus list (overall, per leg, per bus)."""
        now = time.monotonic()
        result = self.last_result
        s = self.stats
        decision = result.decision if result else None
        level = diagnostic_level(
            fault=bool(decision and decision.quick_stop) or bool(self.supervisor.faults()),
            degraded=not (decision and decision.enabled))
        cycles = max(1, s['cycles'])
        out = [build_diagnostic_status(
            'leg_can_driver', level,
            '; '.join(decision.reasons[:4]) if decision and decision.reasons else 'moving',
            {'cycles': s['cycles'], 'overruns': s['overruns'],
             'cycle_time_mean_s': f'{s["cycle_time_sum_s"] / cycles:.6f}',
             'cycle_time_max_s': f'{s["cycle_time_max_s"]:.6f}',
             'bad_commands': s['bad_commands'],
             'rejected_commands': ', '.join(
                 f'leg_{leg} {rule} {n}' for leg, rules in self.intake.rejected.items()
                 for rule, n in sorted(rules.items())),
             'consumer_time_s': f'{self.config.consumer_time_s:.3f}',
             'cycle_thread_priority': self.params.values['cycle_thread_priority'],
             'priority_applied': self.priority_applied,
             'enabled': self.supervisor.enabled,
             'supervisor_state': self.supervisor.state.value,
             **tare_diagnostics(self.tare)})]
        for leg, drive in self.master.drives.items():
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
        loads = self.master.bus_load(now - self._start_s)
        for link in self.master.links:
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
                 'last_error': st.last_error}, hardware_id=link.name))
        return out

    def _publish_diag(self) -> None:
        self._diag.publish(self.diagnostics())

    def destroy_node(self) -> None:
        """Zero velocity + quick stop, then disable voltage; release the buses; destroy."""
        try:
            if not self._released:
                self._released = True      # a second destroy_node sends nothing
                self.master.close()
        finally:
            super().destroy_node()


def main(args=None) -> int:
    """Run the leg CAN driver."""
    return run_node(LegCanDriverNode, args=args, executor_kind='auto')


if __name__ == '__main__':
    sys.exit(main())

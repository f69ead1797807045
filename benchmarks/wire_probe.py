#!/usr/bin/env python3
"""
Recording hooks of the wire-to-wire latency benchmark (``bench_wire_latency.py``).

Nothing here changes what a node does; every hook only appends a tuple to a list.

* :class:`RecordingBus` wraps the python-can bus a ``LegCanEmulator`` speaks on and stamps
  (``time.monotonic``, the same clock in every process) each SYNC and RPDO1 the emulated
  devices receive and each force frame they send, tagged with the number of SYNCs seen so
  far: the frames answering SYNC k carry tag k, the RPDOs the master wrote before SYNC k + 1
  carry tag k.
* :class:`DriverRecorder` patches three ``rclpy.node.Node`` methods in the process it runs
  in, for the node named ``leg_can_driver`` only: the cycle timer's callback (start and end
  of every tick), the ``/legs/force`` publisher (stamp, values, time of every publish) and the
  six ``/leg_<i>/cylinder_command`` subscriptions (stamp, velocity, time of every command,
  taken as the callback starts, after the 5 us that decode the wire form and before the
  intake parses it). The executor runs one callback
  at a time, so the command in force at a tick is the latest one recorded before its start.

As a launcher (``python benchmarks/wire_probe.py [options] MODULE:FUNC [args ...]``) it
installs the hooks, optionally wraps every ``LegCanEmulator`` bus built in the process
(``--wrap-emulator``: bringup's mock_wire), overrides the executor (``--executor``), the
driver's cycle rate (``--driver-rate``) or its cycle thread's priority
(``--driver-priority``), runs the entry point (optionally under cProfile, ``--profile PATH``)
and writes the records as JSON (``--record PATH``) when it returns.
"""
import argparse
import cProfile
import importlib
import json
import re
import sys
import time
from typing import Dict, List, Optional

SYNC_ID = 0x080
RPDO1_BASE = 0x200
FORCE_FRAME_BASE = 0x190          # legs.dbc: leg_<i>_force at 0x190 + i
DRIVER_NODE = 'leg_can_driver'
COMMAND_TOPIC = re.compile(r'^/?leg_(\d)/cylinder_command$')
FORCE_TOPIC = '/legs/force'


class RecordingBus:
    """A python-can bus seen through a recorder (the emulator's side of the wire)."""

    def __init__(self, bus) -> None:
        """Wrap ``bus``; every other attribute is the wrapped bus's."""
        self._bus = bus
        self.sync_count = 0
        self.syncs: List[float] = []
        self.frames: List[tuple] = []     # (sync tag, leg, force [0.01 N], t)
        self.rpdos: List[tuple] = []      # (sync tag, leg, controlword, target, t, t sent)

    def __getattr__(self, name):
        """Forward everything not recorded to the wrapped bus."""
        return getattr(self._bus, name)

    def recv(self, timeout=None):
        """Receive one frame from the master; stamp SYNC and RPDO1."""
        msg = self._bus.recv(timeout)
        if msg is not None and not msg.is_error_frame:
            cob = msg.arbitration_id
            if cob == SYNC_ID:
                self.sync_count += 1
                self.syncs.append(time.monotonic())
            elif RPDO1_BASE < cob <= RPDO1_BASE + 6 and len(msg.data) >= 6:
                data = bytes(msg.data)
                now = time.monotonic()
                # python-can stamps a frame (wall clock) when the sender's bus takes it
                # (virtual) or when the adapter end parses it (slcan pty): on the monotonic
                # clock, the instant the frame left the master (at the latest).
                sent = msg.timestamp - (time.time() - now) if msg.timestamp else now
                self.rpdos.append((self.sync_count, cob - RPDO1_BASE,
                                   int.from_bytes(data[0:2], 'little'),
                                   int.from_bytes(data[2:6], 'little', signed=True),
                                   now, min(now, sent)))
        return msg

    def send(self, msg, timeout=None):
        """Send one frame to the master; stamp the force frames."""
        cob = msg.arbitration_id
        if FORCE_FRAME_BASE < cob <= FORCE_FRAME_BASE + 6 and len(msg.data) >= 4:
            self.frames.append((self.sync_count, cob - FORCE_FRAME_BASE,
                                int.from_bytes(bytes(msg.data[0:4]), 'little', signed=True),
                                time.monotonic()))
        return self._bus.send(msg, timeout)

    def records(self) -> Dict[str, list]:
        """Return what was recorded (JSON-able)."""
        return {'syncs': self.syncs, 'frames': self.frames, 'rpdos': self.rpdos}


class DriverRecorder:
    """Hooks on ``rclpy.node.Node`` that record the driver node's ticks, forces, commands."""

    def __init__(self, driver_rate_hz: Optional[float] = None,
                 driver_priority: int = 0, early_rpdo: Optional[bool] = None) -> None:
        """Create an empty record; :meth:`install` patches the Node class."""
        self.driver_rate_hz = driver_rate_hz
        self.driver_priority = driver_priority
        self.early_rpdo = early_rpdo
        self.ticks: List[tuple] = []      # (start, end) monotonic
        self.forces: List[tuple] = []     # (stamp ns, t, efforts)
        self.commands: List[tuple] = []   # (leg, stamp ns, velocity, t)
        self._timer_hooked = False

    def install(self) -> None:
        """Patch Node.__init__, create_timer, create_publisher and create_subscription."""
        from rclpy.node import Node
        from rclpy.parameter import Parameter

        from bitnaza_msgs_py.joint_state_cdr import JointStateCallback
        recorder = self
        original_init = Node.__init__
        original_timer = Node.create_timer
        original_publisher = Node.create_publisher
        original_subscription = Node.create_subscription

        def init(node, node_name, *args, **kwargs):
            if node_name == DRIVER_NODE:
                overrides = list(kwargs.get('parameter_overrides') or [])
                if recorder.driver_rate_hz:
                    overrides.append(Parameter('cycle_rate_hz',
                                               value=float(recorder.driver_rate_hz)))
                if recorder.driver_priority:
                    overrides.append(Parameter('cycle_thread_priority',
                                               value=int(recorder.driver_priority)))
                if recorder.early_rpdo is not None:
                    overrides.append(Parameter('early_rpdo', value=recorder.early_rpdo))
                kwargs['parameter_overrides'] = overrides
            original_init(node, node_name, *args, **kwargs)

        def create_timer(node, period, callback, *args, **kwargs):
            if node.get_name() == DRIVER_NODE and not recorder._timer_hooked and period < 0.05:
                recorder._timer_hooked = True
                ticks = recorder.ticks
                inner = callback

                def callback():
                    start = time.monotonic()
                    try:
                        return inner()
                    finally:
                        ticks.append((start, time.monotonic()))
            return original_timer(node, period, callback, *args, **kwargs)

        def create_publisher(node, msg_type, topic, *args, **kwargs):
            pub = original_publisher(node, msg_type, topic, *args, **kwargs)
            if node.get_name() == DRIVER_NODE and topic == FORCE_TOPIC:
                forces = recorder.forces
                publish = pub.publish

                def recorded_publish(msg):
                    stamp = msg.header.stamp
                    forces.append((stamp.sec * 1_000_000_000 + stamp.nanosec, time.monotonic(),
                                   tuple(msg.effort)))
                    return publish(msg)
                pub.publish = recorded_publish
            return pub

        def create_subscription(node, msg_type, topic, callback, *args, **kwargs):
            match = COMMAND_TOPIC.match(topic)
            if node.get_name() == DRIVER_NODE and match:
                leg = int(match.group(1))
                commands = recorder.commands
                # A subscription in the wire form (JointStateCallback) decodes first: record
                # in the callback it hands the sample to.
                outer = callback if isinstance(callback, JointStateCallback) else None
                inner = outer.callback if outer is not None else callback

                def recorded(msg):
                    stamp = msg.header.stamp
                    velocity = msg.velocity[0] if len(msg.velocity) else float('nan')
                    commands.append((leg, stamp.sec * 1_000_000_000 + stamp.nanosec,
                                     float(velocity), time.monotonic()))
                    return inner(msg)
                if outer is not None:
                    outer.callback = recorded
                else:
                    callback = recorded
            return original_subscription(node, msg_type, topic, callback, *args, **kwargs)

        Node.__init__ = init
        Node.create_timer = create_timer
        Node.create_publisher = create_publisher
        Node.create_subscription = create_subscription

    def records(self) -> Dict[str, list]:
        """Return what was recorded (JSON-able)."""
        return {'ticks': self.ticks, 'forces': self.forces, 'commands': self.commands}


def wrap_emulators(buses: List[RecordingBus]) -> None:
    """Make every LegCanEmulator built from now on speak through a RecordingBus."""
    from bitnaza_drivers.mock import can_emulator
    original = can_emulator.LegCanEmulator.__init__

    def init(emulator, bus, *args, **kwargs):
        recording = RecordingBus(bus)
        buses.append(recording)
        original(emulator, recording, *args, **kwargs)
    can_emulator.LegCanEmulator.__init__ = init


def force_executor(kind: str) -> None:
    """Make ``node_tools.make_executor`` build ``kind`` whatever the caller asks for."""
    from bitnaza_msgs_py import node_tools
    original = node_tools.make_executor

    def make_executor(_kind='auto', context=None):
        return original(kind, context=context)
    node_tools.make_executor = make_executor


def main(argv=None) -> int:
    """Install the hooks, run the entry point, write the records."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    parser.add_argument('--record', default='', help='write the records here (JSON)')
    parser.add_argument('--profile', default='',
                        help='cProfile the entry point (CPU time) into here')
    parser.add_argument('--wrap-emulator', action='store_true')
    parser.add_argument('--executor', default='', choices=['', 'events', 'single'])
    parser.add_argument('--driver-rate', type=float, default=0.0)
    parser.add_argument('--driver-priority', type=int, default=0,
                        help="the driver's cycle_thread_priority (SCHED_FIFO)")
    parser.add_argument('--driver-early-rpdo', default='', choices=['', 'on', 'off'],
                        help="the driver's early_rpdo (default: its own)")
    parser.add_argument('entry', help='MODULE:FUNC')
    parser.add_argument('args', nargs=argparse.REMAINDER)
    opts = parser.parse_args(argv)
    recorder = DriverRecorder(opts.driver_rate or None, opts.driver_priority,
                              {'': None, 'on': True, 'off': False}[opts.driver_early_rpdo])
    recorder.install()
    buses: List[RecordingBus] = []
    if opts.wrap_emulator:
        wrap_emulators(buses)
    if opts.executor:
        force_executor(opts.executor)
    module_name, func_name = opts.entry.split(':')
    entry = getattr(importlib.import_module(module_name), func_name)
    args = [module_name] + list(opts.args)
    sys.argv = args
    code = 0
    try:
        if opts.profile:
            profiler = cProfile.Profile(time.process_time)
            try:
                code = profiler.runcall(entry, args=args)
            finally:
                profiler.dump_stats(opts.profile)
        else:
            code = entry(args=args)
    finally:
        if opts.record:
            with open(opts.record, 'w') as handle:
                json.dump({'driver': recorder.records(),
                           'buses': [b.records() for b in buses]}, handle)
    return int(code or 0)


if __name__ == '__main__':
    sys.exit(main())

#!/usr/bin/env python3
"""
Fuzz the legs' CAN master with malformed frames while live emulated drives answer.

:class:`~bitnaza_drivers.legs.leg_can_bus.LegCanMaster` runs its cycle against the CAN emulator
(six CiA 402 drives with their heartbeat consumer, six force sensors) on a python-can
``virtual`` bus, with the legs enabled and commanded (random velocities, some beyond the
top speed). A third bus on the same channel injects, one case per cycle: frames with a
wrong DLC on every identifier the master decodes, unknown identifiers, 29-bit (extended)
frames on and off the known identifiers, RTR frames, error frames (bus-off now and then),
EMCY bursts, boot-ups mid-run, drive faults in the emulator, out-of-range and random force
frames, random SDO replies. The master is recovered and enabled again whenever it stopped.

Counted: ``exceptions`` raised by the master (must be 0) and ``out_of_range`` values
published or commanded (must be 0): a force outside the sensors' rated range, a target
velocity above the limit (in the master's output or as applied by a drive), a non-zero
target while everything must stop.

    python scripts/fuzz_can.py --cases 10000 --seed 1

No ROS: nothing leaves the process.
"""
import argparse
import math
import os
import random
import sys
import time
import traceback
from typing import Dict, List

TOP = os.path.abspath(os.path.join(os.path.dirname(os.path.abspath(__file__)), '..'))
for _pkg in ('bitnaza_msgs_py', 'bitnaza_drivers'):
    _path = os.path.join(TOP, 'src', _pkg)
    if _path not in sys.path:
        sys.path.insert(0, _path)

import can  # noqa: E402

from bitnaza_drivers.legs import cia402  # noqa: E402
from bitnaza_drivers.legs.force_sensor import default_dbc_path, ForceSensorBank  # noqa: E402
from bitnaza_drivers.legs.leg_can_bus import BusLink, LegCanMaster, MasterConfig  # noqa: E402
from bitnaza_drivers.legs.leg_safety import LegSafetySupervisor, SafetyConfig  # noqa: E402
from bitnaza_drivers.mock.can_emulator import LegCanEmulator  # noqa: E402
from bitnaza_msgs_py.contract import LEG_NUMBERS as LEGS  # noqa: E402
from bitnaza_msgs_py.robot import CYLINDER_TOP_SPEED_M_PER_S, FORCE_SENSOR_RANGE_N  # noqa: E402

COUNTS_PER_METRE = 1e6
KINDS = ('wrong_dlc', 'unknown_id', 'extended', 'rtr', 'error_frame', 'emcy_burst', 'bootup',
         'drive_fault', 'force_range', 'force_random', 'sdo_reply')


class _Fuzzer:
    def __init__(self, seed: int) -> None:
        self.rng = random.Random(seed)
        channel = f'fuzz-can-{seed}-{time.monotonic_ns()}'

        def open_bus() -> can.BusABC:
            return can.Bus(interface='virtual', channel=channel, receive_own_messages=False)
        self.ebus, self.injector = open_bus(), open_bus()
        self.emu = LegCanEmulator(self.ebus).start()
        for leg in LEGS:
            self.emu.set_force(leg, 700.0 + leg)
        self.safety = SafetyConfig(command_timeout_s=0.3, force_timeout_s=0.3,
                                   max_velocity_m_per_s=CYLINDER_TOP_SPEED_M_PER_S)
        self.sensors = ForceSensorBank(default_dbc_path())
        self.link = BusLink(None, LEGS, 'fuzz', factory=open_bus)
        self.master = LegCanMaster([self.link], self.sensors,
                                   LegSafetySupervisor(self.safety),
                                   MasterConfig(sdo_timeout_s=0.05), owns_buses=True)
        self.counts: Dict[str, int] = {k: 0 for k in KINDS}
        self.exceptions: List[str] = []
        self.out_of_range: List[str] = []
        self.velocity = 0.0
        self.enables = 0
        self.cycles_enabled = 0
        self.rpdos_ahead = 0
        self.master.start(time.monotonic())

    # -- the master under test ----------------------------------------------------------
    def cycle(self) -> None:
        now = time.monotonic()
        try:
            result = self.master.cycle(now)
            # As in the driver: the commands come between two ticks and are written ahead
            # (early_rpdo); the next tick judges them again.
            later = time.monotonic()
            for leg in LEGS:
                self.master.command(leg, self.velocity, later)
            self.rpdos_ahead += self.master.write_commands(later)
        except Exception:  # noqa: B902 - every exception is a finding
            self.exceptions.append(traceback.format_exc(limit=4))
            return
        self._check(result)

    def _check(self, result) -> None:
        low, high = FORCE_SENSOR_RANGE_N
        for leg, force in zip(LEGS, result.forces_n):
            if not math.isnan(force) and not low <= force <= high:
                self.out_of_range.append(f'leg_{leg}: published force {force}')
        limit = int(round(self.safety.max_velocity_m_per_s * COUNTS_PER_METRE))
        for leg, target in zip(LEGS, result.targets_counts):
            if abs(target) > limit:
                self.out_of_range.append(f'leg_{leg}: target {target} counts > {limit}')
            if result.decision.stop_all and target != 0:
                self.out_of_range.append(f'leg_{leg}: target {target} while stopping')
        for v in result.decision.velocities_m_per_s:
            if not math.isfinite(v) or abs(v) > self.safety.max_velocity_m_per_s:
                self.out_of_range.append(f'decided velocity {v}')
        for leg in LEGS:
            applied = self.emu.drives[leg].target_velocity_m_per_s
            if abs(applied) > self.safety.max_velocity_m_per_s + 1e-9:
                self.out_of_range.append(f'leg_{leg}: drive applies {applied} m/s')
        if result.decision.enabled:
            self.cycles_enabled += 1

    def run_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.cycle()
            time.sleep(0.002)

    def keep_enabled(self) -> None:
        """Recover and enable again when the last case stopped everything."""
        if self.master.supervisor.enabled:
            return
        for leg in LEGS:
            self.emu.clear_drive_fault(leg)
            # A sensor whose (injected) EMCY has cleared says so with the EMCY reset code.
            cob, data = cia402.emcy(0x10 + leg, 0x0000, 0x00)
            self._send(arbitration_id=cob, data=data)
        try:
            self.master.recover(time.monotonic())
            self.run_for(0.05)
            ok, _ = self.master.enable(True, time.monotonic())
        except Exception:  # noqa: B902
            self.exceptions.append(traceback.format_exc(limit=4))
            return
        self.enables += int(ok)

    # -- the cases ------------------------------------------------------------------------
    def _send(self, **kwargs) -> None:
        kwargs.setdefault('is_extended_id', False)
        try:
            self.injector.send(can.Message(**kwargs))
        except (can.CanError, ValueError):
            pass

    def _known_id(self) -> int:
        rng = self.rng
        leg = rng.choice(LEGS)
        return rng.choice((cia402.TPDO1_BASE + leg, cia402.EMCY_BASE + leg,
                           cia402.HEARTBEAT_BASE + leg, cia402.SDO_TX_BASE + leg,
                           self.sensors.frame_id(leg), cia402.EMCY_BASE + 0x10 + leg,
                           cia402.HEARTBEAT_BASE + 0x10 + leg))

    def case(self) -> None:
        rng = self.rng
        kind = rng.choice(KINDS)
        self.counts[kind] += 1
        self.velocity = rng.uniform(-0.5, 0.5) if rng.random() < 0.3 else rng.uniform(-0.05,
                                                                                      0.05)
        if kind == 'wrong_dlc':
            cob = self._known_id()
            size = rng.choice([0, 1, 2, 3, 5, 7, 8])
            self._send(arbitration_id=cob, data=bytes(rng.getrandbits(8) for _ in range(size)))
        elif kind == 'unknown_id':
            self._send(arbitration_id=rng.randrange(0x800),
                       data=bytes(rng.getrandbits(8) for _ in range(rng.randrange(9))))
        elif kind == 'extended':
            cob = self._known_id() if rng.random() < 0.5 else rng.randrange(1 << 29)
            data = cia402.tpdo1(1, 0x0637, rng.randrange(-10 ** 6, 10 ** 6), 0)[1] \
                if rng.random() < 0.5 else bytes(rng.getrandbits(8) for _ in range(8))
            self._send(arbitration_id=cob, data=data, is_extended_id=True)
        elif kind == 'rtr':
            self._send(arbitration_id=self._known_id(), is_remote_frame=True,
                       dlc=rng.randrange(9))
        elif kind == 'error_frame':
            error_id = rng.randrange(0x200) & ~0x40 if rng.random() < 0.95 else 0x40
            self._send(arbitration_id=error_id, is_error_frame=True, data=bytes(8))
        elif kind == 'emcy_burst':
            leg = rng.choice(LEGS)
            for _ in range(rng.randrange(1, 20)):
                cob, data = cia402.emcy(leg, rng.choice([0x2310, 0x8130, 0x0000, 0xFF00,
                                                         rng.randrange(1 << 16)]),
                                        rng.randrange(256))
                self._send(arbitration_id=cob, data=data)
        elif kind == 'bootup':
            leg = rng.choice(LEGS)
            node = leg if rng.random() < 0.7 else 0x10 + leg
            self._send(arbitration_id=cia402.HEARTBEAT_BASE + node,
                       data=bytes((rng.choice([0x00, 0x7F, 0x04, 0x05]),)))
        elif kind == 'drive_fault':
            self.emu.inject_drive_fault(rng.choice(LEGS), rng.choice([0x2310, 0x3210,
                                                                      0x8611]))
        elif kind == 'force_range':
            leg = rng.choice(LEGS)
            force = rng.choice([2e4, -2e4, 1e7, -2e7, 10000.01, -10000.01])
            self._send(arbitration_id=self.sensors.frame_id(leg),
                       data=self.sensors.encode(leg, force, rng.randrange(16)))
        elif kind == 'force_random':
            leg = rng.choice(LEGS)
            self._send(arbitration_id=self.sensors.frame_id(leg),
                       data=bytes(rng.getrandbits(8) for _ in range(6)))
        else:   # sdo_reply
            leg = rng.choice(LEGS)
            data = bytes(rng.getrandbits(8) for _ in range(8))
            if rng.random() < 0.5:
                data = cia402.sdo_abort(leg, rng.choice([0x6007, 0x1016, 0x6060, 0x1017]),
                                        rng.randrange(3), rng.randrange(1 << 32))[1]
            self._send(arbitration_id=cia402.SDO_TX_BASE + leg, data=data)

    def close(self) -> None:
        self.master.close()
        self.emu.stop()
        self.injector.shutdown()
        self.ebus.shutdown()


def run(cases: int, seed: int) -> dict:
    """
    Run ``cases`` malformed-frame cases with seed ``seed``.

    :returns: ``cases``, ``exceptions`` and ``out_of_range`` (both must be 0), the count of
        each kind of case, how often the legs were enabled again, the first findings
    """
    fuzzer = _Fuzzer(seed)
    try:
        fuzzer.run_for(0.5)
        deadline = time.monotonic() + 10.0
        while not all(d.configured for d in fuzzer.master.drives.values()) \
                and time.monotonic() < deadline:
            fuzzer.run_for(0.05)
        fuzzer.keep_enabled()
        for i in range(cases):
            fuzzer.case()
            fuzzer.cycle()
            time.sleep(0.001)
            if i % 10 == 9:
                fuzzer.keep_enabled()
        fuzzer.run_for(0.1)
    finally:
        fuzzer.close()
    return {'cases': cases, 'exceptions': len(fuzzer.exceptions),
            'out_of_range': len(fuzzer.out_of_range), 'kinds': dict(fuzzer.counts),
            'enables': fuzzer.enables, 'cycles_enabled': fuzzer.cycles_enabled,
            'rpdos_ahead': fuzzer.master.rpdos_ahead,
            'extended_frames': fuzzer.link.stats.extended_frames,
            'remote_frames': fuzzer.link.stats.remote_frames,
            'error_frames': fuzzer.link.stats.error_frames,
            'first_exceptions': fuzzer.exceptions[:3],
            'first_out_of_range': fuzzer.out_of_range[:5]}


def main(argv=None) -> int:
    """Print the counts; exit 1 on any exception or out-of-range value."""
    parser = argparse.ArgumentParser(description='Fuzz LegCanMaster with malformed frames.')
    parser.add_argument('--cases', type=int, default=10000)
    parser.add_argument('--seed', type=int, default=1)
    opts = parser.parse_args(argv)
    start = time.monotonic()
    result = run(opts.cases, opts.seed)
    print(f'CAN fuzz: {result["cases"]} cases in {time.monotonic() - start:.1f} s, '
          f'exceptions {result["exceptions"]}, out of range {result["out_of_range"]}; '
          f'kinds {result["kinds"]}; enabled again {result["enables"]} times, '
          f'{result["cycles_enabled"]} cycles enabled, {result["rpdos_ahead"]} RPDOs written '
          f'ahead; dropped: extended '
          f'{result["extended_frames"]}, RTR {result["remote_frames"]}, error frames '
          f'{result["error_frames"]}')
    for text in result['first_exceptions'] + result['first_out_of_range']:
        print(text)
    return 1 if result['exceptions'] or result['out_of_range'] else 0


if __name__ == '__main__':
    raise SystemExit(main())

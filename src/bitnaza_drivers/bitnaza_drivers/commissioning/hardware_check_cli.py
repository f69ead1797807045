"""
The ``hardware_check`` executable: the check of :mod:`.hardware_check` on the configured devices.

``ros2 run bitnaza_drivers hardware_check --ros-args --params-file config/leg_can_driver.yaml
--params-file config/mti300_driver.yaml [-p port:=/dev/ttyUSB0] [-p check_imu:=false]``

The settings are read from the same parameter files as the drivers: the blocks of
``leg_can_driver``, ``mti300_driver`` and ``hardware_check`` (and ``/**``), later files and
``-p`` overrides winning. No node is created: the check owns the devices for about two
seconds, prints one table, one line per missing or implausible device, and exits 0 only
when everything expected is present and plausible (1 otherwise, 2 on bad settings).
The drivers must be stopped: they hold the buses and the port.
"""
import argparse
import sys
from typing import Dict, List, Optional, Sequence, Tuple

import yaml
from rclpy.parameter import parameter_dict_from_yaml_file, parameter_value_to_python

from bitnaza_drivers.commissioning.hardware_check import (BusSettings, CanCheckConfig,
                                                          HardwareCheckError, ImuCheckConfig,
                                                          run_check)
from bitnaza_msgs_py import robot

TARGET_NODES = ['leg_can_driver', 'mti300_driver', 'hardware_check']

# The check's own settings (block ``hardware_check``), with their defaults.
OWN_DEFAULTS: Dict[str, object] = {
    'check_can': True,          # check the CAN buses, drives and force sensors
    'check_imu': True,          # check the MTi-300
    'listen_s': 1.0,            # [s] sensor sampling window (noise rms over it)
    'prelisten_s': 0.3,         # [s] heartbeats heard before the nodes are started
    'imu_answer_timeout_s': 1.0,
}
# The drivers' keys the check reads, with the drivers' defaults.
DRIVER_DEFAULTS: Dict[str, object] = {
    'interface': 'socketcan', 'channel': 'can0', 'bitrate': 1_000_000,
    'buses.channels': [], 'buses.legs': [], 'dbc_file': '', 'cycle_rate_hz': 250.0,
    'counts_per_metre': 1_000_000.0, 'force_min_n': robot.FORCE_SENSOR_RANGE_N[0],
    'force_max_n': robot.FORCE_SENSOR_RANGE_N[1], 'force_stuck_noise_n': 0.005,
    'stroke_min_m': robot.STROKE_M[0], 'stroke_max_m': robot.STROKE_M[1],
    'sdo_timeout_s': 0.1, 'port': '/dev/ttyUSB0', 'baudrate': 115200,
}


def split_ros_args(argv: Sequence[str]) -> Tuple[List[str], List[str], List[Tuple[str, str]]]:
    """
    Split ``argv`` into (plain args, parameter files, ``-p`` overrides).

    Understands ``--ros-args``, ``--params-file FILE``, ``-p|--param name:=value`` and the
    closing ``--``; other ROS arguments (remaps, log levels) are skipped.
    """
    plain: List[str] = []
    files: List[str] = []
    overrides: List[Tuple[str, str]] = []
    in_ros = False
    items = list(argv)
    i = 0
    while i < len(items):
        arg = items[i]
        if arg == '--ros-args':
            in_ros = True
        elif in_ros and arg == '--':
            in_ros = False
        elif in_ros and arg == '--params-file' and i + 1 < len(items):
            files.append(items[i + 1])
            i += 1
        elif in_ros and arg in ('-p', '--param') and i + 1 < len(items):
            name, sep, value = items[i + 1].partition(':=')
            if not sep:
                raise HardwareCheckError(f'-p {items[i + 1]!r}: expected name:=value')
            overrides.append((name, value))
            i += 1
        elif in_ros and arg in ('-r', '--remap', '--log-level', '-e', '--enclave'):
            i += 1
        elif not in_ros:
            plain.append(arg)
        i += 1
    return plain, files, overrides


def load_settings(files: Sequence[str], overrides: Sequence[Tuple[str, str]]
                  ) -> Dict[str, object]:
    """Return the merged settings: defaults, then each file's blocks, then the overrides."""
    values: Dict[str, object] = dict(DRIVER_DEFAULTS)
    values.update(OWN_DEFAULTS)
    for path in files:
        for node in TARGET_NODES:
            try:
                params = parameter_dict_from_yaml_file(path, use_wildcard=True,
                                                       target_nodes=[node])
            except RuntimeError as exc:
                if 'does not contain parameters' in str(exc):
                    continue        # e.g. mti300_driver.yaml has no leg_can_driver block
                raise HardwareCheckError(f'cannot read {path}: {exc}') from exc
            except (OSError, yaml.YAMLError) as exc:
                raise HardwareCheckError(f'cannot read {path}: {exc}') from exc
            for name, msg in params.items():
                values[name] = parameter_value_to_python(msg.value)
    for name, text in overrides:
        values[name] = yaml.safe_load(text)
    return values


def can_config(v: Dict[str, object]) -> Optional[CanCheckConfig]:
    """Return the CAN check's settings (None when ``check_can`` is false)."""
    if not v['check_can']:
        return None
    channels = [str(c) for c in v['buses.channels'] if c]         # type: ignore[attr-defined]
    groups = [str(g) for g in v['buses.legs'] if g]               # type: ignore[attr-defined]
    if not channels:
        channels, groups = [str(v['channel'])], [','.join(map(str, range(1, 7)))]
    if len(channels) != len(groups):
        raise HardwareCheckError(f'buses.legs has {len(groups)} entries for {len(channels)} '
                                 f'buses.channels')
    try:
        buses = tuple(BusSettings(str(v['interface']), channel, int(v['bitrate']),
                                  tuple(int(x) for x in group.split(',') if x.strip()))
                      for channel, group in zip(channels, groups))
        return CanCheckConfig(
            buses, dbc_path=str(v['dbc_file']), cycle_rate_hz=float(v['cycle_rate_hz']),
            counts_per_metre=float(v['counts_per_metre']),
            force_range_n=(float(v['force_min_n']), float(v['force_max_n'])),
            stuck_noise_n=float(v['force_stuck_noise_n']),
            stroke_m=(float(v['stroke_min_m']), float(v['stroke_max_m'])),
            listen_s=float(v['listen_s']), prelisten_s=float(v['prelisten_s']),
            sdo_timeout_s=float(v['sdo_timeout_s']))
    except (TypeError, ValueError) as exc:
        raise HardwareCheckError(f'bad CAN settings: {exc}') from exc


def imu_config(v: Dict[str, object]) -> Optional[ImuCheckConfig]:
    """Return the IMU check's settings (None when ``check_imu`` is false)."""
    if not v['check_imu']:
        return None
    return ImuCheckConfig(str(v['port']), int(v['baudrate']), float(v['listen_s']),
                          float(v['imu_answer_timeout_s']))


def main(args=None) -> int:
    """Run the check once; print the table; return 0 (all good), 1 (problems), 2 (settings)."""
    argv = sys.argv[1:] if args is None else list(args)
    parser = argparse.ArgumentParser(
        prog='hardware_check',
        description='Check that every CAN drive, force sensor and the MTi-300 answers and '
        'is plausible. Settings: --ros-args --params-file leg_can_driver.yaml '
        '--params-file mti300_driver.yaml [-p name:=value]; own keys: '
        + ', '.join(OWN_DEFAULTS) + '. Stop the drivers first.')
    try:
        plain, files, overrides = split_ros_args(argv)
        parser.parse_args(plain)
        values = load_settings(files, overrides)
        report = run_check(can_config(values), imu_config(values))
    except HardwareCheckError as exc:
        print(f'hardware_check: {exc}', file=sys.stderr)
        return 2
    print(report.table(), flush=True)
    return 0 if report.ok else 1


if __name__ == '__main__':
    sys.exit(main())

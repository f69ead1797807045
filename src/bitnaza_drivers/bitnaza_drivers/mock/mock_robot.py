"""
The mock robot's core, shared by both faces: simulator, stop rules, fault injection, clock.

Plain Python and numpy; no ROS import. :class:`MockRobot` owns the
:class:`~bitnaza_drivers.mock.physics.RobotSimulator`, the simulated clock of ``sim_time``
(:class:`SimClock`) and the injected faults (:class:`FaultInjection`); on the topic face it
also owns the CAN driver's :class:`~bitnaza_drivers.legs.leg_safety.LegSafetySupervisor`
(``safety=`` given) and the force-sensor tare of ``/legs/tare``; on the wire face the real
driver supervises (and tares) and the core only steps the physics with the drives' target
velocities. :meth:`MockRobot.tick` is one cycle of
either face; the faces only translate between the core and their transport:

* ``mock_hardware_node.MockHardwareNode`` (topic face): topics and services in, the core's
  samples out;
* ``mock_wire.MockWireNode`` (wire face): the device emulators, which it hands to the core
  as :class:`FaultDevices` so that a fault's start and end reach the wire.

A fault is a condition that lasts while its ``fault.*`` parameter is set: the simulator
shows it every cycle (a silent sensor samples NaN, a stuck one repeats, a faulted cylinder
freezes), the topic face's supervisor hears a drive fault or a lost heartbeat every cycle (as
the CAN master would), and the wire face's emulators are told on its edges.
"""
import enum
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Dict, List, Optional, Protocol, Sequence, Tuple

import numpy as np

from bitnaza_drivers.legs.force_tare import ForceTare, TareConfig
from bitnaza_drivers.legs.leg_safety import LegSafetySupervisor, SafetyConfig, SafetyDecision
from bitnaza_drivers.mock.courses import CourseError, load_course
from bitnaza_drivers.mock.physics import RobotSimulator, SimulationParameters
from bitnaza_drivers.mock.sensor_models import ImuReading, RateGate, SensorFault
from bitnaza_msgs_py.contract import LEG_COUNT, LEG_NUMBERS

MAX_TICK_STEPS = 12      # the longest physics step of one tick, in tick periods
HOLD_S = 1e9             # start delay while the robot waits for its legs to be enabled
SIM_CLOCK_START_S = 1.0  # the simulated clock's first value: no message is stamped 0
LATE_TICK_PERIODS = 1.5  # a tick this many periods after the last one is late


class SimClock:
    """
    The simulated clock of ``sim_time``: integer nanoseconds, a fixed step per tick.

    :meth:`advance` is called once per tick. Integer nanoseconds keep hours of ticks exact
    (no float drift between the physics step and the published clock).
    """

    def __init__(self, step_s: float, start_s: float = SIM_CLOCK_START_S) -> None:
        """
        Create a clock at ``start_s`` that advances ``step_s`` per tick.

        :raises ValueError: a step that is not finite and > 0 or rounds to 0 ns
        """
        step_ns = round(step_s * 1e9) if step_s == step_s and abs(step_s) < 1e6 else 0
        if step_ns <= 0:
            raise ValueError(f'sim clock step must be > 0, got {step_s!r} s')
        self.step_ns = int(step_ns)
        self.now_ns = int(round(start_s * 1e9))

    @property
    def step_s(self) -> float:
        """Return the step per tick [s]."""
        return self.step_ns * 1e-9

    @property
    def now_s(self) -> float:
        """Return the current time [s]."""
        return self.now_ns * 1e-9

    def advance(self) -> int:
        """Advance one step; return the new time [ns]."""
        self.now_ns += self.step_ns
        return self.now_ns


def tick_step_s(now_s: float, last_tick_s: Optional[float], period_s: float,
                sim_dt_s: float) -> Tuple[float, bool]:
    """
    Return the physics step of a tick [s] and whether the tick came late.

    The world does not wait for the computer: the step is the wall time since the last tick
    (scaled by sim_dt_s / period_s, the real-time factor), so a late tick sees the plant a
    late controller would see on the robot; a stall longer than MAX_TICK_STEPS periods is
    cut short (the simulated world pauses) to keep the integration accurate.
    """
    if last_tick_s is None:
        return sim_dt_s, False
    elapsed = now_s - last_tick_s
    return (min(elapsed, MAX_TICK_STEPS * period_s) * sim_dt_s / period_s,
            elapsed > LATE_TICK_PERIODS * period_s)


# -- settings -------------------------------------------------------------------------------
def _check_leg_or_none(name: str, leg: int) -> None:
    if isinstance(leg, bool) or not isinstance(leg, int) or not 0 <= leg <= LEG_COUNT:
        raise ValueError(f'{name} must be a leg 1..{LEG_COUNT} or 0 (none), got {leg!r}')


def fault_conflict(force_silent_leg: int, force_stuck_leg: int) -> Optional[str]:
    """Return why a silent and a stuck sensor fault cannot be injected together, or None."""
    if force_silent_leg and force_silent_leg == force_stuck_leg:
        return 'force_silent_leg and force_stuck_leg must differ'
    return None


@dataclass(frozen=True)
class FaultInjection:
    """
    The injected faults (legs 1..6, 0 = none); each lasts while it is set.

    :param force_silent_leg: this leg's force sensor sends nothing
    :param force_stuck_leg: this leg's force sensor repeats its last value
    :param imu_silent: the IMU sends nothing (unplugged)
    :param drive_fault_leg: this leg's drive is in fault: its cylinder freezes
    :param heartbeat_lost_leg: this leg's drive heartbeat is lost
    """

    force_silent_leg: int = 0
    force_stuck_leg: int = 0
    imu_silent: bool = False
    drive_fault_leg: int = 0
    heartbeat_lost_leg: int = 0

    def __post_init__(self) -> None:
        """Reject a leg out of range and a sensor both silent and stuck."""
        for name in ('force_silent_leg', 'force_stuck_leg', 'drive_fault_leg',
                     'heartbeat_lost_leg'):
            _check_leg_or_none(name, getattr(self, name))
        conflict = fault_conflict(self.force_silent_leg, self.force_stuck_leg)
        if conflict:
            raise ValueError(conflict)

    def active(self) -> Dict[str, object]:
        """Return the set faults by name (``{'drive_fault_leg': 2}``), sorted by name."""
        return {name: value for name, value in sorted(self.__dict__.items()) if value}

    def describe(self) -> str:
        """Return the set faults as ``fault.<name>=<value>`` joined by commas ('' for none)."""
        return ','.join(f'fault.{name}={value}' for name, value in self.active().items())


@dataclass(frozen=True)
class MockRobotSettings:
    """
    The mock robot's settings: course, rates, clock, start, physics and faults.

    :param course: a course name (flat, parallel, separated, rough) or a YAML path
    :param seed: seeds the sensor noise and rough ground
    :param drive_after_enable: hold the robot until the legs are first enabled, then stand
        ``physics.start_delay_s`` and drive
    :param auto_enable: enable the legs as soon as every force sensor is fresh
    :param force_rate_hz: the tick rate (force loop and physics)
    :param foot_trajectory_rate_hz: rate of the preset foot trajectory
    :param real_time_factor: simulated seconds per wall second
    :param sim_time: be the clock: a fixed step of ``real_time_factor / force_rate_hz`` per
        tick instead of the wall time since the last tick
    :param physics: the simulator's parameters (``physics.imu.rate_hz``: the IMU rate)
    :param faults: the injected faults
    """

    course: str = 'flat'
    seed: int = 0
    drive_after_enable: bool = False
    auto_enable: bool = False
    force_rate_hz: float = 250.0
    foot_trajectory_rate_hz: float = 50.0
    real_time_factor: float = 1.0
    sim_time: bool = False
    physics: SimulationParameters = field(default_factory=SimulationParameters)
    faults: FaultInjection = field(default_factory=FaultInjection)

    def __post_init__(self) -> None:
        """Reject rates and factors that are not finite and > 0."""
        for name in ('force_rate_hz', 'foot_trajectory_rate_hz', 'real_time_factor'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f'{name} must be finite and > 0, got {value!r}')

    @property
    def period_s(self) -> float:
        """Return the wall period of a tick [s]."""
        return 1.0 / self.force_rate_hz

    @property
    def step_s(self) -> float:
        """Return the simulated time of a tick on time [s] (the fixed step with sim_time)."""
        return self.real_time_factor / self.force_rate_hz


def build_simulator(settings: MockRobotSettings) -> RobotSimulator:
    """
    Return the simulator of ``settings``: its course and physics, seeded.

    With ``drive_after_enable`` the course clock holds until :meth:`MockRobot.legs_enabled`.

    :raises ValueError: an unknown or malformed course (the message names ``course``)
    """
    physics = settings.physics
    if settings.drive_after_enable:
        physics = physics.with_(start_delay_s=HOLD_S)
    try:
        course = load_course(settings.course, seed=settings.seed)
    except CourseError as exc:
        raise ValueError(f'course: {exc}') from exc
    return RobotSimulator(physics, course, seed=settings.seed)


class FaultDevices(Protocol):
    """A face's devices, told when an injected fault starts (``on``) and ends."""

    def force_sensor_silent(self, leg: int, on: bool) -> None:
        """Make the force sensor of ``leg`` send nothing (or again)."""

    def force_sensor_stuck(self, leg: int, on: bool) -> None:
        """Make the force sensor of ``leg`` repeat its last value (or not)."""

    def drive_fault(self, leg: int, on: bool) -> None:
        """Put the drive of ``leg`` in fault (or clear the condition)."""

    def heartbeat_lost(self, leg: int, on: bool) -> None:
        """Stop (or restart) the heartbeat of the drive of ``leg``."""

    def imu_unplugged(self, on: bool) -> None:
        """Unplug (or plug back) the IMU."""


class LegsState(enum.Enum):
    """What the topic face's legs do, as its diagnostics report it."""

    STARTING = 'starting'      # no tick yet
    STOPPED = 'stopped'        # a quick stop or a latched fault (ERROR)
    ENABLED = 'enabled'        # enabled (moving, or waiting for the first command)
    STOPPING = 'stopping'      # a trip, in the cycle before its quick stop
    WAITING = 'waiting'        # for the first /legs/enable, or to enable automatically
    DISABLED = 'disabled'      # disabled on purpose


@dataclass(frozen=True)
class LegsStatus:
    """The legs' state with the diagnostics-level facts and message."""

    state: LegsState
    message: str

    @property
    def fault(self) -> bool:
        """Return whether a fault withholds the legs' motion (ERROR)."""
        return self.state is LegsState.STOPPED

    @property
    def degraded(self) -> bool:
        """Return whether the legs wait or are stopping (WARN)."""
        return self.state in (LegsState.STARTING, LegsState.STOPPING, LegsState.WAITING,
                              LegsState.DISABLED)


@dataclass(slots=True)
class Tick:
    """
    What one tick produced, for the face to send.

    :param step_s: the physics step taken [s]
    :param clock_ns: the advanced simulated clock [ns] to publish (None without sim_time)
    :param now_s: the stop-rule time of the tick [s]
    :param forces_n: the six measured forces [N] (NaN: a silent sensor); the core reuses
        this array next tick
    :param imu_due: on the simulated clock, an IMU sample is due
    :param foot_due: on the simulated clock, a foot-trajectory sample is due
    :param events: what the face should log (``legs enabled automatically``, ...)
    """

    step_s: float
    clock_ns: Optional[int]
    now_s: float
    forces_n: np.ndarray
    imu_due: bool = False
    foot_due: bool = False
    events: Tuple[str, ...] = ()


class MockRobot:
    """The simulated BITNAZA behind either face: stepped once per tick."""

    def __init__(self, settings: Optional[MockRobotSettings] = None,
                 simulator: Optional[RobotSimulator] = None,
                 safety: Optional[SafetyConfig] = None,
                 tare: Optional[TareConfig] = None,
                 devices: Optional[FaultDevices] = None,
                 monotonic: Callable[[], float] = time.monotonic) -> None:
        """
        Create the robot with the faults of ``settings`` injected (devices told).

        :param settings: course, rates, clock, physics (defaults if None)
        :param simulator: a ready simulator (tests), which makes the course, seed and
            physics settings irrelevant; None builds one from ``settings``
        :param safety: the stop rules: the core supervises the legs (topic face); None: the
            face's drivers do (wire face) and :meth:`tick` needs the drives' velocities
        :param tare: the tare's settings and offsets, with ``safety`` (defaults if None)
        :param devices: told when a fault starts and ends (the wire face's emulators)
        :param monotonic: the wall clock [s] (the stop rules' time without sim_time)
        :raises ValueError: a course that does not load, a bad setting
        """
        self.settings = settings or MockRobotSettings()
        s = self.settings
        self.simulator = simulator if simulator is not None else build_simulator(s)
        self.supervisor: Optional[LegSafetySupervisor] = \
            LegSafetySupervisor(safety) if safety is not None else None
        # The tare sees the raw forces the supervisor judged; the face publishes them
        # corrected (``tare.corrected``).
        self.tare: Optional[ForceTare] = ForceTare(tare) if safety is not None else None
        self.devices = devices
        self.clock: Optional[SimClock] = SimClock(s.step_s) if s.sim_time else None
        self._monotonic = monotonic
        self.period_s = s.period_s
        self.step_s = self.clock.step_s if self.clock is not None else s.step_s
        # The lock guards the simulator: the wire face's IMU emulator samples it from its
        # own thread while the executor steps it.
        self.lock = threading.Lock()
        self.stats: Dict[str, int] = dict(ticks=0, overruns=0, imu_samples=0, commands=0,
                                          bad_commands=0, enable_requests=0)
        self.last_decision: Optional[SafetyDecision] = None
        self.ever_enabled = False
        self.driving_scheduled = False
        self.auto_enable_pending = bool(s.auto_enable)
        self._faults = FaultInjection()
        self._forces = np.zeros(LEG_COUNT)
        self._allowed: Sequence[float] = (0.0,) * LEG_COUNT
        self._last_tick_s: Optional[float] = None
        self.wall_start_s = monotonic()
        start_s = self.clock.now_s if self.clock is not None else 0.0
        # Due on the simulated clock (the wall-time face publishes from timers instead).
        self._imu_gate = RateGate(s.physics.imu.rate_hz, start_s)
        self._foot_gate = RateGate(s.foot_trajectory_rate_hz, start_s)
        self.set_faults(s.faults)

    # -- time -----------------------------------------------------------------------------
    def now_s(self) -> float:
        """Return the time of the stop rules [s]: the simulated clock, else monotonic."""
        return self.clock.now_s if self.clock is not None else self._monotonic()

    def sim_per_wall(self) -> float:
        """Return simulated seconds per wall second since the robot was created."""
        return self.simulator.time_s / max(1e-9, self._monotonic() - self.wall_start_s)

    # -- faults and settings --------------------------------------------------------------
    @property
    def faults(self) -> FaultInjection:
        """Return the injected faults."""
        return self._faults

    @property
    def imu_plugged(self) -> bool:
        """Return whether the IMU sends samples (``fault.imu_silent`` unplugs it)."""
        return not self._faults.imu_silent

    def set_faults(self, faults: FaultInjection) -> None:
        """
        Inject ``faults`` (replacing the previous ones).

        The simulator shows the sensor and drive faults from the next sample on; the devices
        (if any) are told which faults started and which ended.
        """
        old, sim = self._faults, self.simulator
        with self.lock:
            sim.force_model.clear_faults()
            if faults.force_silent_leg:
                sim.set_force_sensor_fault(faults.force_silent_leg, SensorFault.SILENT)
            if faults.force_stuck_leg:
                sim.set_force_sensor_fault(faults.force_stuck_leg, SensorFault.STUCK)
            for leg in LEG_NUMBERS:
                sim.set_drive_fault(leg, leg == faults.drive_fault_leg)
        self._faults = faults
        devices = self.devices
        if devices is None:
            return
        for name, tell in (('force_silent_leg', devices.force_sensor_silent),
                           ('force_stuck_leg', devices.force_sensor_stuck),
                           ('drive_fault_leg', devices.drive_fault),
                           ('heartbeat_lost_leg', devices.heartbeat_lost)):
            before, after = getattr(old, name), getattr(faults, name)
            if before != after:
                if before:
                    tell(before, False)
                if after:
                    tell(after, True)
        if faults.imu_silent != old.imu_silent:
            devices.imu_unplugged(faults.imu_silent)

    def set_safety(self, config: SafetyConfig, tare: Optional[TareConfig] = None) -> None:
        """Replace the stop rules' limits and the tare's settings (live parameters)."""
        if self.supervisor is not None:
            self.supervisor.config = config
        if self.tare is not None and tare is not None:
            self.tare.config = tare

    def _need_supervisor(self) -> LegSafetySupervisor:
        if self.supervisor is None:
            raise RuntimeError('this mock robot has no supervisor: its drivers supervise')
        return self.supervisor

    # -- the operator's interface (topic face) --------------------------------------------
    def command(self, leg: int, velocity_m_per_s: float) -> None:
        """Take a rod velocity command of ``leg`` now (the supervisor's intake)."""
        self._need_supervisor().command(leg, velocity_m_per_s, self.now_s())
        self.stats['commands'] += 1

    def count_bad_command(self) -> None:
        """Count a command the face refused."""
        self.stats['bad_commands'] += 1

    def set_enabled(self, on: bool) -> Tuple[bool, str]:
        """Enable or disable the legs now; return (accepted, message)."""
        self.stats['enable_requests'] += 1
        return self._need_supervisor().set_enabled(on, self.now_s())

    def quick_stop(self) -> None:
        """Stop every cylinder now."""
        self._need_supervisor().quick_stop(self.now_s())

    def recover(self) -> None:
        """Reset the latched faults; the legs stay disabled."""
        self._need_supervisor().recover(self.now_s())

    # -- the cycle ------------------------------------------------------------------------
    def tick(self, wall_s: float, velocities_m_per_s: Optional[Sequence[float]] = None
             ) -> Tick:
        """
        Run one cycle at wall time ``wall_s`` [s].

        As a CAN cycle does: the drives ran the last decision's velocities over the elapsed
        interval, then the sensors answer, then the supervisor decides the next interval
        (sense before decide: a late tick does not make this tick's samples look stale).
        Without a supervisor the drives' ``velocities_m_per_s`` are stepped instead.
        """
        step, late = tick_step_s(wall_s, self._last_tick_s, self.period_s, self.step_s)
        self.stats['overruns'] += int(late)
        self._last_tick_s = wall_s
        clock_ns: Optional[int] = None
        if self.clock is not None:
            step = self.clock.step_s         # the fixed step, whatever the wall time did
            clock_ns = self.clock.advance()
        now = self.now_s()
        sim, sup = self.simulator, self.supervisor
        faults = self._faults
        if sup is not None:
            if faults.drive_fault_leg:
                sup.drive_fault(faults.drive_fault_leg, 'injected (fault.drive_fault_leg)')
            if faults.heartbeat_lost_leg:
                sup.heartbeat_lost(faults.heartbeat_lost_leg)
            velocities_m_per_s = self._allowed
        elif velocities_m_per_s is None:
            raise ValueError('without a supervisor the tick needs the drive velocities')
        with self.lock:
            sim.step(step, velocities_m_per_s)
            forces = sim.force_sample(out=self._forces)
        events: Tuple[str, ...] = ()
        if sup is not None:
            events = self._supervise(sup, forces, now)
        imu_due = foot_due = False
        if self.clock is not None:
            imu_due = self._imu_gate.due(now)
            foot_due = self._foot_gate.due(now)
        self.stats['ticks'] += 1
        return Tick(step, clock_ns, now, forces, imu_due, foot_due, events)

    def _supervise(self, sup: LegSafetySupervisor, forces: np.ndarray,
                   now: float) -> Tuple[str, ...]:
        silent = self.simulator.force_model.silent
        for leg, force in zip(LEG_NUMBERS, forces.tolist()):
            if not silent[leg - 1]:       # a silent sensor sends nothing: it goes stale
                # The value too: the supervisor's range and stuck rules apply to it, as on
                # the CAN driver.
                finite = math.isfinite(force)
                sup.force_sample(leg, finite, now, force_n=force if finite else None)
        for leg, extension in zip(LEG_NUMBERS, self.simulator.rod_extension_m().tolist()):
            sup.rod_position(leg, extension)
        decision = sup.evaluate(now)
        self.last_decision = decision
        self._allowed = decision.velocities_m_per_s
        self.ever_enabled = self.ever_enabled or sup.enabled
        events: List[str] = []
        started = self.legs_enabled(sup.enabled)
        if started:
            events.append(started)
        if self.auto_enable_pending:
            ok, _ = sup.set_enabled(True, now)
            self.auto_enable_pending = not ok
            if ok:
                events.append('legs enabled automatically')
        if self.tare is not None:
            self.tare.feed(forces.tolist(), sup.enabled)
        return tuple(events)

    def legs_enabled(self, enabled: bool) -> Optional[str]:
        """
        Tell the core whether the legs are enabled; return an event to log, or None.

        With ``drive_after_enable`` the course clock starts ``start_delay_s`` after the
        first time they are. The topic face's core calls this itself every tick.
        """
        s = self.settings
        if enabled and s.drive_after_enable and not self.driving_scheduled:
            self.simulator.schedule_start(s.physics.start_delay_s)
            self.driving_scheduled = True
            return f'legs enabled: driving in {s.physics.start_delay_s:.1f} s'
        return None

    def auto_enabled(self) -> None:
        """Note that the legs were enabled automatically (the wire face's drivers did it)."""
        self.auto_enable_pending = False

    # -- samples --------------------------------------------------------------------------
    def imu_sample(self) -> ImuReading:
        """Return an IMU sample of the current state (counted in ``imu_samples``)."""
        with self.lock:
            reading = self.simulator.imu_sample()
        self.stats['imu_samples'] += 1
        return reading

    def foot_trajectory(self) -> Tuple[np.ndarray, np.ndarray]:
        """Return the preset rod extensions [m] and rates [m/s] now."""
        with self.lock:
            return self.simulator.foot_trajectory()

    # -- status ---------------------------------------------------------------------------
    def legs_status(self) -> LegsStatus:
        """
        Return the supervised legs' state and message (topic face).

        Waiting is not an error: before the first tick and while waiting for the enable
        (or, enabled, for the first command) the legs wait or run; STOPPED means a quick
        stop (a stream that was flowing stopped, a stop request) or a latched fault.
        """
        sup = self._need_supervisor()
        decision = self.last_decision
        if decision is None:
            return LegsStatus(LegsState.STARTING, 'starting: no tick yet')
        if decision.quick_stop or sup.faults():
            return LegsStatus(LegsState.STOPPED, '; '.join(decision.reasons[:4]) or 'stopped')
        if decision.enabled:
            if not self.stats['commands']:
                return LegsStatus(LegsState.ENABLED, 'enabled: waiting for the first command')
            return LegsStatus(LegsState.ENABLED, '; '.join(decision.reasons[:4])
                              if decision.reasons else 'moving')
        if decision.stop_all and decision.reasons[:1] != ['not enabled']:
            return LegsStatus(LegsState.STOPPING,
                              'stopping: ' + '; '.join(decision.reasons[:4]))
        if self.auto_enable_pending:
            return LegsStatus(LegsState.WAITING,
                              'waiting to enable automatically (every force sensor fresh)')
        if not self.ever_enabled:
            return LegsStatus(LegsState.WAITING, 'waiting for /legs/enable')
        return LegsStatus(LegsState.DISABLED, 'disabled')

    def state_values(self) -> Dict[str, object]:
        """Return the diagnostics values both faces report (course, clock, posture, counts)."""
        sim, s = self.simulator, self.stats
        return {
            'course': sim.course.name, 'sim_time_s': f'{sim.time_s:.3f}',
            'clock': 'sim (/clock)' if self.clock is not None else 'wall',
            'x_m': f'{sim.x_m:.3f}', 'roll_rad': f'{sim.roll_rad:.5f}',
            'pitch_rad': f'{sim.pitch_rad:.5f}', 'heave_m': f'{sim.heave_m:.4f}',
            'in_contact': ','.join(str(int(c)) for c in sim.in_contact()),
            'sim_per_wall': f'{self.sim_per_wall():.3f}', 'ticks': s['ticks'],
            'overruns': s['overruns'], 'imu_samples': s['imu_samples'],
            'rejected_commands': sim.rejected_commands, 'faults': self._faults.describe()}

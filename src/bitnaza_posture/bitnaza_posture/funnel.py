"""
Event-triggered funnel force controller of one leg (ROS-free core).

The law of the paper's Section III with the corrections of ``paper_errata.md``. With the
error e = F* - y, the time since the last event tau = t - t_k and the funnel
psi(tau) = a exp(-b tau) + xi::

    U_k = e / (psi(tau) - |e|)          U_s = e / (psi(0) - |e|)
    u   = +sat_Umax(U_k)                (erratum 1: u > 0 raises the force)
    U_bar = min(|U_k|, Umax) if |U_k| > varrho Umax else varrho Umax     (erratum 3)
    event (t_k := t) when |U_k - U_s| >= rho5 U_bar

Breach guard (erratum 4): |e| >= psi(tau) forces an event and the tick is re-evaluated with
psi(0); if still |e| >= psi(0) the output is Umax sgn(e) and the tick is flagged as a
funnel violation. At most one event per tick; sgn(0) = 0; non-finite inputs give a zero
output and a flag (erratum 9). The cylinder command is the rod velocity v = kp u / K,
clamped to the cylinders' top speed; a non-finite intermediate gives v = 0 and a flagged
numeric fault (never a clamp of NaN). A sample time earlier than the previous one resets the
funnel at that sample (counted), so a bad stamp can never freeze psi at psi(0).

Parameter validation is guarded arithmetic: every parameter has a physically meaningful hard
range (``PARAMETER_LIMITS``) and every derived quantity of the law and of the Theorem 1 check
is computed with explicit zero, underflow and overflow checks, so a rejected set comes back
as a reason, never as an exception.

Theorem 1's sup|d| is the terrain's: :func:`terrain_disturbance` derives it (and the force
steps at grade kinks) from a height profile and a speed, :func:`check_terrain` checks the
corrected Theorem 1 with it (docs/experiments.md: its meaning and estimation on the robot).

Plain Python (``math`` only): a step costs a few microseconds.
"""
import math
from dataclasses import asdict, dataclass, fields
from typing import Dict, List, Optional, Tuple

from bitnaza_msgs_py import contract, robot

# The three funnel sets [a, b, xi] of the paper's Tests 1-3; the first is the paper's best.
PAPER_FUNNEL_SETS = ((750.0, 7.20, 250.0), (750.0, 1.25, 250.0), (600.0, 7.20, 400.0))

# The paper's best funnel (Test 1) and the errata's consistent set.
DEFAULT_A_N, DEFAULT_B_PER_S, DEFAULT_XI_N = PAPER_FUNNEL_SETS[0]
DEFAULT_RHO5 = 0.2
DEFAULT_VARRHO = 0.4
DEFAULT_U_MAX = 2.0
DEFAULT_FORCE_RATE_BOUND_N_PER_S = 2000.0

# Hard ranges of every parameter: (low, high, low_open, high_open). Values outside are
# physically meaningless for a 436 kg robot with 1 t load cells (a funnel narrower than 1 N
# is below the sensor noise; a leg spring below 1 kN/m or above 10 MN/m, a force-loop gain
# below 10 N/s or above 1 MN/s is not this plant) and are where the arithmetic of the law
# and of Theorem 1 underflows or overflows. The node's descriptors use the same numbers.
PARAMETER_LIMITS: Dict[str, Tuple[float, float, bool, bool]] = {
    'a_n': (1.0, 1e5, False, False),
    'b_per_s': (1e-3, 1e3, False, False),
    'xi_n': (1.0, 1e5, False, False),
    'rho5': (1e-3, 1.0, False, True),
    'varrho': (1e-3, 1.0, False, True),
    'u_max': (1e-3, 1e3, False, False),
    'kp_n_per_s': (10.0, 1e6, False, False),
    'stiffness_n_per_m': (1e3, 1e7, False, False),
    'force_rate_bound_n_per_s': (0.0, 1e6, False, False),
    'disturbance_rate_bound_n_per_s': (0.0, 1e6, False, False),
}

# No rod velocity command ever exceeds the cylinders' top speed.
VELOCITY_LIMIT_M_PER_S = robot.CYLINDER_TOP_SPEED_M_PER_S


class NumericFault(ArithmeticError):
    """A zero denominator, an underflow to zero or a non-finite intermediate result."""


def _finite(value: float, what: str) -> float:
    """Return ``value`` if finite, else raise NumericFault naming ``what``."""
    if not math.isfinite(value):
        raise NumericFault(f'{what} is not finite ({value!r})')
    return value


def _positive(value: float, what: str) -> float:
    """Return ``value`` if finite and > 0 (no underflow to 0), else raise NumericFault."""
    if not (math.isfinite(value) and value > 0.0):
        raise NumericFault(f'{what} = {value!r} must be finite and > 0 (underflow or '
                           'overflow)')
    return value


def _ratio(numerator: float, denominator: float, what: str) -> float:
    """Return numerator / denominator, finite, or raise NumericFault (never ZeroDivision)."""
    if not (math.isfinite(denominator) and denominator != 0.0):
        raise NumericFault(f'{what}: denominator {denominator!r} is zero or not finite')
    return _finite(numerator / denominator, what)


def _range_text(low: float, high: float, low_open: bool, high_open: bool) -> str:
    return f'{"(" if low_open else "["}{low:g}, {high:g}{")" if high_open else "]"}'


def sign(x: float) -> float:
    """Return sgn(x) with sgn(0) = 0 (erratum 9); NaN gives 0."""
    if x > 0.0:
        return 1.0
    if x < 0.0:
        return -1.0
    return 0.0


def saturate(x: float, limit: float) -> float:
    """
    Return sat_limit(x) of eq. (8): x clipped to [-limit, limit].

    ``+-inf`` gives ``+-limit``; NaN gives 0 (the safe output), so the result is always
    finite for a finite ``limit``.

    :param x: the value to saturate
    :param limit: the positive bound (U-hat)
    :returns: the saturated value
    """
    if x != x:      # NaN
        return 0.0
    if x > limit:
        return float(limit)
    if x < -limit:
        return -float(limit)
    return float(x)


def funnel_ratio(error_n: float, psi_n: float) -> float:
    """
    Return e / (psi - |e|), the funnel gain U of eq. (10).

    Outside the funnel (|e| >= psi, zero or negative denominator) the formula would feed
    back with the wrong sign; this returns ``sgn(e) * inf`` there (0 for e = 0), so that
    :func:`saturate` gives the largest input in the direction of the error.

    :param error_n: the force error e [N]
    :param psi_n: the funnel boundary psi [N]
    :returns: U, possibly infinite, never NaN for finite inputs
    """
    denominator = psi_n - abs(error_n)
    if denominator <= 0.0:
        # sgn(0) * inf would be NaN.
        return sign(error_n) * math.inf if error_n != 0.0 else 0.0
    return error_n / denominator


@dataclass
class FunnelParameters:
    """
    Parameters of one leg's funnel controller and of the plant it assumes.

    Defaults: the paper's best funnel [a, b, xi] = [750 N, 7.20 1/s, 250 N] and the errata's
    consistent set (rho5 = 0.2, varrho = 0.4, U-hat = 2, kp = 5000 N/s, K = 36000 N/m,
    sup|dF*/dt| = 2000 N/s).
    """

    a_n: float = DEFAULT_A_N
    b_per_s: float = DEFAULT_B_PER_S
    xi_n: float = DEFAULT_XI_N
    rho5: float = DEFAULT_RHO5
    varrho: float = DEFAULT_VARRHO
    u_max: float = DEFAULT_U_MAX
    kp_n_per_s: float = robot.PLANT_KP_N_PER_S
    stiffness_n_per_m: float = robot.SPRING_STIFFNESS_N_PER_M
    force_rate_bound_n_per_s: float = DEFAULT_FORCE_RATE_BOUND_N_PER_S
    disturbance_rate_bound_n_per_s: float = 0.0

    @property
    def psi0_n(self) -> float:
        """Return psi(0) = a + xi [N], the funnel width right after an event."""
        return self.a_n + self.xi_n

    def validate(self) -> List[str]:
        """
        Return the reasons these parameters are invalid (empty list: valid).

        Each parameter must be finite and inside its hard range (``PARAMETER_LIMITS``); then
        every derived quantity the law uses at run time (psi(0), kp/K, kp U-hat, a b,
        rho5 varrho U-hat) must be finite and non-zero. Never raises.
        """
        reasons = []
        for name, (low, high, low_open, high_open) in PARAMETER_LIMITS.items():
            value = getattr(self, name)
            try:
                value = float(value)
            except (TypeError, ValueError):
                reasons.append(f'{name} must be a number, got {value!r}')
                continue
            inside = (math.isfinite(value) and (value > low if low_open else value >= low)
                      and (value < high if high_open else value <= high))
            if not inside:
                reasons.append(f'{name} must be finite and in '
                               f'{_range_text(low, high, low_open, high_open)}, got {value!r}')
        if reasons:
            return reasons
        try:
            _positive(self.a_n + self.xi_n, 'psi(0) = a + xi')
            _positive(_ratio(self.kp_n_per_s, self.stiffness_n_per_m, 'kp/K'), 'kp/K')
            _positive(self.kp_n_per_s * self.u_max, 'kp*Umax')
            _positive(self.a_n * self.b_per_s, 'L_psi = a*b')
            _positive(self.rho5 * self.varrho * self.u_max, 'rho5*varrho*Umax')
        except NumericFault as exc:
            reasons.append(str(exc))
        return reasons


def funnel_boundary(tau_s: float, params: FunnelParameters) -> float:
    """
    Return psi(tau) = a exp(-b tau) + xi [N] of eq. (6).

    Negative ``tau_s`` (a stamp older than the last event) is treated as 0, so psi never
    exceeds psi(0).

    :param tau_s: time since the last event [s]
    :param params: the funnel parameters
    :returns: the funnel boundary [N]
    """
    if not tau_s > 0.0:
        return params.a_n + params.xi_n
    return params.a_n * math.exp(-params.b_per_s * tau_s) + params.xi_n


def u_bar(u_k: float, params: FunnelParameters) -> float:
    """Return the trigger gain U-bar of eq. (12), on |U_k| (erratum 3)."""
    magnitude = abs(u_k)
    floor = params.varrho * params.u_max
    if magnitude > floor:
        return min(magnitude, params.u_max)
    return floor


def lipschitz_psi(params: FunnelParameters) -> float:
    """Return L_psi = a b [N/s], the largest slope of psi (reached right after an event)."""
    return params.a_n * params.b_per_s


def omega(params: FunnelParameters) -> float:
    """
    Return Omega = sup|dF*/dt| + sup|d| + L_psi [N/s] (erratum 2).

    sup|d| (``disturbance_rate_bound_n_per_s``) is the force rate the terrain imposes
    without any rod motion; :func:`terrain_disturbance` derives it from a course and speed.
    """
    return (params.force_rate_bound_n_per_s + params.disturbance_rate_bound_n_per_s
            + lipschitz_psi(params))


def _trigger_margin(error_n: float, psi_n: float, params: FunnelParameters) -> float:
    """Return |U_k - U_s| - rho5 U_bar for |e| = error_n < psi (>= 0: an event fires)."""
    u_k = funnel_ratio(error_n, psi_n)
    u_s = funnel_ratio(error_n, params.psi0_n)
    return abs(u_k - u_s) - params.rho5 * u_bar(u_k, params)


def event_threshold_error_n(params: FunnelParameters, tau_s: float = math.inf) -> float:
    """
    Return the smallest |e| [N] at which an event fires, tau_s after the last event.

    With the default ``tau_s = inf`` the funnel has converged (psi = xi): this is the
    threshold of erratum 7 (about 17 % of xi for [750, 7.20, 250] with rho5 = 0.2 and
    varrho U-hat = 0.8), i.e. the error at which the funnel reopens to psi(0) and the gain
    drops. At ``tau_s = 0`` no event can fire inside the funnel and psi(0) is returned.

    :param params: the funnel parameters
    :param tau_s: time since the last event [s]
    :returns: the threshold error [N], in (0, psi(tau)]
    """
    psi = funnel_boundary(tau_s, params)
    if psi >= params.psi0_n:
        return params.psi0_n
    # The margin is negative at e = 0 and tends to +inf as |e| -> psi; scan for the first
    # sign change (U_bar has kinks), then bisect.
    samples = 2000
    low = 0.0
    high = psi
    for i in range(1, samples):
        x = psi * i / samples
        if _trigger_margin(x, psi, params) >= 0.0:
            high = x
            break
        low = x
    for _ in range(60):
        mid = 0.5 * (low + high)
        if _trigger_margin(mid, psi, params) >= 0.0:
            high = mid
        else:
            low = mid
    return high


@dataclass
class FeasibilityReport:
    """The corrected Theorem 1 and Theorem 2 numbers of a parameter set."""

    feasible: bool
    reasons: List[str]
    omega_n_per_s: float
    lipschitz_psi_n_per_s: float
    max_force_rate_n_per_s: float
    rho5_bound: float
    varrho_u_max: float
    varpi_n: float
    delta_s: float
    event_threshold_n: float
    psi0_n: float

    def summary(self) -> str:
        """Return the report in one line, for logs and diagnostics."""
        verdict = 'feasible' if self.feasible else 'INFEASIBLE: ' + '; '.join(self.reasons)
        return (f'{verdict}; Omega = {self.omega_n_per_s:.1f} N/s, kp*Umax = '
                f'{self.max_force_rate_n_per_s:.1f} N/s, rho5 < {self.rho5_bound:.4f}, '
                f'varrho*Umax = {self.varrho_u_max:.3f}, varpi = {self.varpi_n:.2f} N, '
                f'delta = {self.delta_s * 1e3:.4f} ms, event threshold = '
                f'{self.event_threshold_n:.1f} N')

    def as_dict(self) -> Dict[str, object]:
        """Return the report as a plain dict."""
        return asdict(self)


def _infeasible(reasons: List[str]) -> FeasibilityReport:
    nan = math.nan
    return FeasibilityReport(False, reasons, nan, nan, nan, nan, nan, nan, nan, nan, nan)


def feasibility(params: FunnelParameters, initial_error_n: float = 0.0) -> FeasibilityReport:
    """
    Check the corrected Theorem 1 and compute varpi and the Theorem 2 dwell time delta.

    Conditions (erratum 2): kp U-hat > Omega, rho5 < 1 - Omega / (kp U-hat),
    varrho U-hat < 1, |e(0)| < psi(0). varpi = min{xi/2, kp (1 - rho5) xi / (2 Omega),
    psi(0) - |e(0)|}; delta = rho5 varrho U-hat varpi^2 / (a b (a + xi - varpi)) [s]
    (erratum 6).

    Guarded arithmetic: a zero denominator, an underflow to zero or a non-finite
    intermediate makes the set infeasible with a reason naming the quantity; this function
    never raises.

    :param params: the parameter set
    :param initial_error_n: e(0) [N] at the start (or at a reset)
    :returns: the report; ``feasible`` is False with reasons when a condition fails
    """
    reasons = list(params.validate())
    if reasons:
        return _infeasible(reasons)
    try:
        e0 = abs(_finite(float(initial_error_n), 'e(0)'))
        om = _positive(omega(params), 'Omega')
        l_psi = _positive(lipschitz_psi(params), 'L_psi = a*b')
        max_rate = _positive(params.kp_n_per_s * params.u_max, 'kp*Umax')
        rho5_bound = _finite(1.0 - _ratio(om, max_rate, 'Omega/(kp*Umax)'), 'rho5 bound')
        varrho_u = _positive(params.varrho * params.u_max, 'varrho*Umax')
        psi0 = _positive(params.psi0_n, 'psi(0)')
        if not max_rate > om:
            reasons.append(f'kp*Umax = {max_rate:.1f} N/s must exceed Omega = {om:.1f} N/s')
        if not params.rho5 < rho5_bound:
            reasons.append(f'rho5 = {params.rho5} must be < 1 - Omega/(kp*Umax) = '
                           f'{rho5_bound:.4f}')
        if not varrho_u < 1.0:
            reasons.append(f'varrho*Umax = {varrho_u:.3f} must be < 1')
        if not e0 < psi0:
            reasons.append(f'|e(0)| = {e0:.1f} N must be < psi(0) = {psi0:.1f} N')
        varpi = min(params.xi_n / 2.0,
                    _ratio(params.kp_n_per_s * (1.0 - params.rho5) * params.xi_n, 2.0 * om,
                           'kp(1 - rho5)xi/(2 Omega)'),
                    psi0 - e0)
        if varpi > 0.0:
            delta = _finite(_ratio(params.rho5 * varrho_u * varpi ** 2,
                                   l_psi * (psi0 - varpi), 'delta'), 'delta')
        else:
            delta = 0.0
        threshold = _finite(event_threshold_error_n(params), 'event threshold')
    except (ArithmeticError, ValueError) as exc:    # NumericFault is an ArithmeticError
        return _infeasible(reasons + [f'numeric fault in the feasibility check: {exc}'])
    return FeasibilityReport(not reasons, reasons, om, l_psi, max_rate, rho5_bound, varrho_u,
                             varpi, delta, threshold, psi0)


# ---------------------------------------------------------------------------------------
# The terrain's disturbance budget (Theorem 1's sup|d|)
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TerrainDisturbance:
    """
    The force-rate disturbance a terrain profile puts on one leg's force loop.

    A wheel driven at speed v over ground h(x) has its spring compressed at v dh/dx, so the
    leg force F = K S + B dS/dt changes at ``K v dh/dx`` without any rod motion: that is the
    disturbance d of the force loop dy/dt = kp u + d. Where the grade changes abruptly (the
    kinks of a ramp) the damper term ``B v dh/dx`` jumps by ``B v |change of dh/dx|``: a
    step of the force, not a rate, which Theorem 1 (continuous d) does not cover.

    :param rate_n_per_s: sup |d| = K v sup |dh/dx| [N/s]
    :param jump_n: the largest force step B v |change of dh/dx| at a kink [N]
    :param max_grade: sup |dh/dx| [1]
    :param speed_m_per_s: v [m/s]
    """

    rate_n_per_s: float
    jump_n: float
    max_grade: float
    speed_m_per_s: float


def terrain_disturbance(x_m, height_m, speed_m_per_s: float,
                        stiffness_n_per_m: float = robot.SPRING_STIFFNESS_N_PER_M,
                        damping_n_s_per_m: float = robot.SPRING_DAMPING_N_S_PER_M
                        ) -> TerrainDisturbance:
    """
    Return the disturbance budget of a wheel crossing the profile ``height_m(x_m)``.

    ``x_m`` is increasing (a fine sampling, e.g. 1 mm, catches every kink; a kink between
    two samples shows as the change of the grade across three samples). The smooth-curvature
    term B v^2 |d2h/dx2| of the rate is left out: on the courses it is below 1 % of
    K v |dh/dx| (the ramps are straight, the rough ground's curvature is small), and the
    kinks, where it is a Dirac, are the jumps.

    :param x_m: sample positions along the wheel's path [m], increasing, at least 3
    :param height_m: ground height at those positions [m]
    :param speed_m_per_s: the robot's speed v [m/s] (>= 0)
    :param stiffness_n_per_m: K of the leg spring [N/m]
    :param damping_n_s_per_m: B of the leg spring [N s/m]
    :returns: the budget
    :raises ValueError: fewer than 3 samples, non-increasing x, non-finite values
    """
    xs = [float(v) for v in x_m]
    hs = [float(v) for v in height_m]
    if len(xs) != len(hs) or len(xs) < 3:
        raise ValueError('need at least 3 (x, h) samples of equal count')
    if not all(math.isfinite(v) for v in xs + hs + [speed_m_per_s, stiffness_n_per_m,
                                                    damping_n_s_per_m]):
        raise ValueError('profile, speed, stiffness and damping must be finite')
    if speed_m_per_s < 0.0 or stiffness_n_per_m <= 0.0 or damping_n_s_per_m < 0.0:
        raise ValueError('need speed >= 0, stiffness > 0, damping >= 0')
    grades = []
    for i in range(len(xs) - 1):
        dx = xs[i + 1] - xs[i]
        if not dx > 0.0:
            raise ValueError('x_m must be strictly increasing')
        grades.append((hs[i + 1] - hs[i]) / dx)
    max_grade = max(abs(g) for g in grades)
    # Segment grades two apart: a kink that falls between samples splits its change
    # over two neighbouring segment pairs.
    change = max((abs(grades[i + 2] - grades[i]) for i in range(len(grades) - 2)),
                 default=abs(grades[-1] - grades[0]))
    v = float(speed_m_per_s)
    return TerrainDisturbance(rate_n_per_s=stiffness_n_per_m * v * max_grade,
                              jump_n=damping_n_s_per_m * v * change, max_grade=max_grade,
                              speed_m_per_s=v)


@dataclass(frozen=True)
class TerrainCheck:
    """
    The corrected Theorem 1 for one funnel set against a terrain's disturbance budget.

    ``inside`` holds when the rate conditions hold with sup|d| = the terrain's rate
    (``report.feasible``) and every force jump at a kink is smaller than varpi, the margin
    Theorem 1 keeps between |e| and psi (a smaller step cannot push e out of the funnel).
    """

    disturbance: TerrainDisturbance
    report: FeasibilityReport
    jump_inside: bool
    inside: bool
    reasons: Tuple[str, ...]


def check_terrain(params: FunnelParameters, disturbance: TerrainDisturbance) -> TerrainCheck:
    """
    Return whether ``params`` satisfy the corrected Theorem 1 with the terrain's budget.

    The parameters' own ``disturbance_rate_bound_n_per_s`` is replaced by the terrain's
    rate (the value the configuration would need on that course); never raises.

    :param params: the funnel set and plant
    :param disturbance: from :func:`terrain_disturbance`
    :returns: the check, with reasons when outside
    """
    with_d = FunnelParameters(**{**asdict(params),
                                 'disturbance_rate_bound_n_per_s': disturbance.rate_n_per_s})
    report = feasibility(with_d)
    reasons = list(report.reasons)
    jump_inside = bool(report.varpi_n > disturbance.jump_n) if math.isfinite(
        report.varpi_n) else False
    if not jump_inside:
        reasons.append(f'force jump at a kink {disturbance.jump_n:.1f} N is not below '
                       f'varpi = {report.varpi_n:.1f} N')
    return TerrainCheck(disturbance, report, jump_inside, report.feasible and jump_inside,
                        tuple(reasons))


@dataclass
class FunnelStep:
    """
    One controller tick: every field of ``contract.FUNNEL_STATE_FIELDS`` and more.

    ``u_k`` and ``u_s`` are the values the output was computed from (after the re-evaluation
    with psi(0) on an event tick); in a violation they are reported as U-hat sgn(e), the
    output used. ``breach`` is True when |e| >= psi(tau) before the guard acted;
    ``input_valid`` is False when an input was NaN or infinite (then the output is zero and
    the force fields hold the last valid values). ``numeric_fault`` is True when an
    intermediate result was not finite (the output and velocity are then zero);
    ``time_reset`` is True when the sample time went backwards and the funnel was reset at
    this sample.
    """

    time_s: float
    force_desired_n: float
    force_measured_n: float
    error_n: float
    funnel_n: float
    u: float
    u_k: float
    u_s: float
    u_bar: float
    event_time_s: float
    event_count: int
    violation: bool
    velocity_command_m_per_s: float
    event: bool
    breach: bool = False
    input_valid: bool = True
    numeric_fault: bool = False
    time_reset: bool = False

    def as_record(self) -> Dict[str, float]:
        """Return the contract's funnel-state record (for ``build_funnel_state``)."""
        return {name: float(getattr(self, name)) for name in contract.FUNNEL_STATE_NAMES}


FUNNEL_STEP_FIELDS = tuple(f.name for f in fields(FunnelStep))


@dataclass
class FunnelCounters:
    """Counters since construction (not cleared by ``reset``)."""

    steps: int = 0
    events: int = 0
    breaches: int = 0
    violations: int = 0
    invalid_inputs: int = 0
    resets: int = 0
    numeric_faults: int = 0
    time_reversals: int = 0


@dataclass
class _State:
    event_time_s: Optional[float] = None
    last_time_s: float = 0.0
    last_desired_n: float = 0.0
    last_measured_n: float = 0.0
    initial_error_n: float = 0.0


class FunnelController:
    """
    The event-triggered funnel controller of one leg.

    Call :meth:`reset` with the first measured force (erratum 8), then :meth:`step` once per
    force sample. A :meth:`step` before any reset resets at that sample.
    """

    def __init__(self, params: Optional[FunnelParameters] = None, law_sign: float = 1.0):
        """
        Create a controller.

        :param params: the parameters (default: ``FunnelParameters()``)
        :param law_sign: +1 (the corrected law, erratum 1). -1 reproduces the paper's printed
            u = -sat(U_k); it exists only for the test that pins the sign.
        :raises ValueError: invalid parameters
        """
        self._params = FunnelParameters()
        self.set_parameters(params if params is not None else FunnelParameters())
        self._sign = 1.0 if law_sign >= 0.0 else -1.0
        self._state = _State()
        self.counters = FunnelCounters()

    @property
    def params(self) -> FunnelParameters:
        """Return the parameters in use."""
        return self._params

    @property
    def event_time_s(self) -> Optional[float]:
        """Return t_k, the time of the last event (None before the first reset)."""
        return self._state.event_time_s

    @property
    def initial_error_n(self) -> float:
        """Return e(0) at the last reset [N]."""
        return self._state.initial_error_n

    def set_parameters(self, params: FunnelParameters) -> None:
        """
        Use new parameters from the next step on; t_k is kept.

        :raises ValueError: invalid parameters (the old ones stay in use)
        """
        reasons = params.validate()
        if reasons:
            raise ValueError('; '.join(reasons))
        self._params = FunnelParameters(**asdict(params))
        # validate() has checked that kp/K is finite and > 0.
        self._velocity_per_u = self._params.kp_n_per_s / self._params.stiffness_n_per_m

    def reset(self, t_s: float, force_desired_n: float, force_measured_n: float) -> bool:
        """
        Start (or restart) the funnel at time ``t_s`` from the measured force: t_k := t.

        :param t_s: time [s]
        :param force_desired_n: F* [N]
        :param force_measured_n: y [N], the measured force
        :returns: whether the initial condition |e(0)| < psi(0) holds (False also for
            non-finite inputs, which leave the controller unreset)
        """
        if not all(math.isfinite(v) for v in (t_s, force_desired_n, force_measured_n)):
            return False
        state = self._state
        state.event_time_s = float(t_s)
        state.last_time_s = float(t_s)
        state.last_desired_n = float(force_desired_n)
        state.last_measured_n = float(force_measured_n)
        state.initial_error_n = float(force_desired_n) - float(force_measured_n)
        self.counters.resets += 1
        return abs(state.initial_error_n) < self._params.psi0_n

    def _hold(self, t_s: float) -> FunnelStep:
        state = self._state
        self.counters.steps += 1
        self.counters.invalid_inputs += 1
        time_s = t_s if math.isfinite(t_s) else state.last_time_s
        event_time = state.event_time_s if state.event_time_s is not None else time_s
        return FunnelStep(time_s, state.last_desired_n, state.last_measured_n, 0.0,
                          funnel_boundary(time_s - event_time, self._params), 0.0, 0.0, 0.0,
                          self._params.varrho * self._params.u_max, event_time,
                          self.counters.events, False, 0.0, False, False, False)

    def step(self, t_s: float, force_desired_n: float, force_measured_n: float) -> FunnelStep:
        """
        Compute the control for one force sample.

        :param t_s: the sample time [s]
        :param force_desired_n: F* [N]
        :param force_measured_n: y [N]
        :returns: the tick's record; the output is always finite
        """
        if not (math.isfinite(t_s) and math.isfinite(force_desired_n)
                and math.isfinite(force_measured_n)):
            return self._hold(t_s)
        e = force_desired_n - force_measured_n
        if not math.isfinite(e):          # finite inputs whose difference overflows
            return self._hold(t_s)
        state = self._state
        time_reset = False
        if state.event_time_s is None:
            self.reset(t_s, force_desired_n, force_measured_n)
        elif t_s < state.last_time_s or t_s < state.event_time_s:
            time_reset = True
            self.counters.time_reversals += 1
            self.reset(t_s, force_desired_n, force_measured_n)
        assert state.event_time_s is not None     # reset() sets it
        p = self._params
        u_max = p.u_max
        psi0 = p.a_n + p.xi_n
        abs_e = abs(e)
        tau = t_s - state.event_time_s
        psi = p.a_n * math.exp(-p.b_per_s * tau) + p.xi_n if tau > 0.0 else psi0
        event = breach = violation = False
        if abs_e >= psi:
            # Erratum 4: outside the funnel the raw law feeds back positively. At tau = 0
            # (psi = psi(0) already, t_k = t) the forced event would not move t_k: it is a
            # violation tick, not an event.
            breach = True
            event = t_s != state.event_time_s
            state.event_time_s = t_s
            psi = psi0
            if abs_e >= psi0:
                violation = True
                u = u_max * sign(e)
                u_k = u_s = u
                ub = u_max
            else:
                u_k = u_s = e / (psi0 - abs_e)
                ub = u_bar(u_k, p)
                u = saturate(u_k, u_max)
        else:
            u_k = e / (psi - abs_e)
            u_s = e / (psi0 - abs_e)
            ub = u_bar(u_k, p)
            if abs(u_k - u_s) >= p.rho5 * ub:
                event = True
                state.event_time_s = t_s
                psi = psi0
                u_k = u_s
            u = saturate(u_k, u_max)
        u *= self._sign
        velocity = u * self._velocity_per_u
        numeric_fault = not (math.isfinite(u) and math.isfinite(velocity)
                             and math.isfinite(psi))
        if numeric_fault:
            # Never clamp a NaN into a full-speed command: zero output, flagged.
            u = velocity = 0.0
        elif velocity > VELOCITY_LIMIT_M_PER_S:
            velocity = VELOCITY_LIMIT_M_PER_S
        elif velocity < -VELOCITY_LIMIT_M_PER_S:
            velocity = -VELOCITY_LIMIT_M_PER_S
        counters = self.counters
        counters.steps += 1
        if event:
            counters.events += 1
        if breach:
            counters.breaches += 1
        if violation:
            counters.violations += 1
        if numeric_fault:
            counters.numeric_faults += 1
        state.last_time_s = t_s
        state.last_desired_n = force_desired_n
        state.last_measured_n = force_measured_n
        return FunnelStep(t_s, force_desired_n, force_measured_n, e, psi, u, u_k, u_s, ub,
                          state.event_time_s, counters.events, violation, velocity, event,
                          breach, True, numeric_fault, time_reset)


def make_parameters(a_n: float, b_per_s: float, xi_n: float, **kwargs) -> FunnelParameters:
    """Return ``FunnelParameters`` for a funnel [a, b, xi] and the default rest."""
    return FunnelParameters(a_n=a_n, b_per_s=b_per_s, xi_n=xi_n, **kwargs)

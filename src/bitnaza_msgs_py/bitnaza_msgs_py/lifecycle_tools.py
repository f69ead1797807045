"""
Managed (lifecycle) drivers that still start by themselves under ``ros2 run``.

A driver is an ``rclpy.lifecycle.LifecycleNode``: ``configure`` opens and checks its
devices, ``activate`` starts publishing and accepting commands, ``deactivate`` brings its
outputs to a safe stop, ``cleanup`` releases the devices. An orchestrator drives these
transitions through the standard services (``ros2 lifecycle set /leg_can_driver
configure`` calls ``/leg_can_driver/change_state``). Without one, :class:`AutoStart` walks
the node to *active* by itself: it tries ``configure`` every ``retry_period_s`` until it
succeeds (a device that is not there yet is waited for, as the drivers did before they were
managed), then ``activate``, and then stops for good, so that a later ``deactivate`` by an
operator is never undone.
"""
import enum
from typing import Callable, Optional

from lifecycle_msgs.srv import ChangeState
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.clock import Clock, ClockType
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn


class ManagedState(str, enum.Enum):
    """The primary lifecycle states a driver reports (on /diagnostics and in logs)."""

    UNCONFIGURED = 'unconfigured'
    INACTIVE = 'inactive'
    ACTIVE = 'active'
    FINALIZED = 'finalized'


def transition_result(ok: bool) -> TransitionCallbackReturn:
    """Return SUCCESS or FAILURE for a transition callback."""
    return TransitionCallbackReturn.SUCCESS if ok else TransitionCallbackReturn.FAILURE


class AutoStart:
    """
    Configure and activate a lifecycle node by itself, once, retrying ``configure``.

    ``state`` returns the node's current :class:`ManagedState` (the node tracks it in its
    transition callbacks). ``on_give_up`` is not needed: a node that never configures keeps
    trying, reports why on /diagnostics and publishes nothing.
    """

    def __init__(self, node: LifecycleNode, state: Callable[[], ManagedState],
                 retry_period_s: float = 1.0):
        self._node = node
        self._state = state
        self.attempts = 0
        self.done = False
        self.last_result: Optional[TransitionCallbackReturn] = None
        self._timer = node.create_timer(retry_period_s, self.step)

    def step(self) -> None:
        """Take the next transition towards *active*; stop the timer once it is reached."""
        if self.done:
            return
        state = self._state()
        if state is ManagedState.UNCONFIGURED:
            self.attempts += 1
            self.last_result = self._node.trigger_configure()
            state = self._state()
        if state is ManagedState.INACTIVE:
            self.last_result = self._node.trigger_activate()
            state = self._state()
        if state in (ManagedState.ACTIVE, ManagedState.FINALIZED):
            self.stop()

    def stop(self) -> None:
        """Stop walking the node (an orchestrator or an operator took over)."""
        self.done = True
        if self._timer is not None:
            self._node.destroy_timer(self._timer)
            self._timer = None


def refuse_invalid_transitions(node: LifecycleNode) -> None:
    """
    Answer ``change_state`` with ``success: false`` for a transition the state does not have.

    rclpy 7.1.5 (the Jazzy wheels) raises ``RCLError`` from the service callback instead
    (ros2/rclpy#1209, fixed upstream by ros2/rclpy#1319): the exception escapes the spin and
    ends the driver process, so one wrong request (``activate`` while unconfigured) would
    stop the IMU or the legs. The state machine is unchanged when it raises.
    """
    for service in node.services:
        if service.srv_type is not ChangeState:
            continue
        original = service.callback

        def guarded(request, response, original=original):
            try:
                return original(request, response)
            except _rclpy.RCLError as exc:
                node.get_logger().warning(
                    f'transition {request.transition.id} {request.transition.label!r} '
                    f'refused: {exc}', throttle_duration_sec=1.0)
                response.success = False
                return response
        service.callback = guarded


class DeviceDriverNode(LifecycleNode):
    """
    A driver whose ``cleanup``, ``shutdown`` and ``error`` transitions all release its devices.

    Subclasses implement ``_release(next_state)`` (stop what the devices do, close them, record
    ``next_state``) and set ``RELEASED`` to what the release means for the log (``'port
    closed'``); ``configure``, ``activate`` and ``deactivate`` stay theirs.
    """

    RELEASED = 'devices released'
    AUTOSTART_RETRY_S = 1.0

    def __init__(self, node_name: str, **kwargs):
        """Create the node unconfigured, touching no device."""
        super().__init__(node_name, **kwargs)
        self._managed = ManagedState.UNCONFIGURED
        self._autostart: Optional[AutoStart] = None
        self._first_start = None
        self._configure_error = ''          # why the last configure failed ('' if it did not)

    @property
    def configure_error(self) -> str:
        """Return why the last ``configure`` failed ('' when it did not)."""
        return self._configure_error

    def _configure_failed(self, reason: str) -> TransitionCallbackReturn:
        """Record and log why ``configure`` failed; return FAILURE (it stays unconfigured)."""
        self._configure_error = reason
        if self.autostarting:
            self.get_logger().warning(
                f'configure failed: {reason}; retrying in {self.AUTOSTART_RETRY_S:.1f} s',
                throttle_duration_sec=5.0)
        else:
            self.get_logger().error(f'configure failed: {reason}')
        return transition_result(False)

    @property
    def managed_state(self) -> ManagedState:
        """Return the lifecycle state (unconfigured, inactive, active or finalized)."""
        return self._managed

    @property
    def autostarting(self) -> bool:
        """Return whether autostart is still walking the node to active."""
        return self._autostart is not None and not self._autostart.done

    def start_managing(self, autostart: bool) -> None:
        """
        Refuse invalid transitions; with ``autostart``, walk to active from the first spin.

        The first attempt runs on the first spin, not in the constructor, so that building
        the node never touches the hardware (parameter snapshots, the config-file tests).
        """
        refuse_invalid_transitions(self)
        if autostart:
            self._autostart = AutoStart(self, lambda: self._managed, self.AUTOSTART_RETRY_S)
            self._first_start = self.create_timer(0.0, self._start_now,
                                                  clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _start_now(self) -> None:
        if self._first_start is not None:
            self._first_start.cancel()
        if self._autostart is not None:
            self._autostart.step()

    def _release(self, next_state: ManagedState) -> None:
        raise NotImplementedError

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Release the devices; the node is unconfigured again."""
        self._release(ManagedState.UNCONFIGURED)
        return transition_result(True)

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Release the devices (from any state); the node is finalized."""
        self._release(ManagedState.FINALIZED)
        return transition_result(True)

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Release the devices after a transition raised; the node goes back to unconfigured."""
        self.get_logger().error(f'a transition from {state.label} raised: {self.RELEASED}')
        self._release(ManagedState.UNCONFIGURED)
        return transition_result(True)

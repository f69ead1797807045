"""AutoStart walks a lifecycle node to active, retrying configure; services drive the rest."""
import pytest
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState
from rclpy.lifecycle import LifecycleNode

from bitnaza_msgs_py.lifecycle_tools import AutoStart, ManagedState, transition_result
from bitnaza_msgs_py.testing import call_service, node_with_probe, wait_for

pytestmark = pytest.mark.ros


class _Driver(LifecycleNode):
    def __init__(self, autostart: bool, **kwargs):
        super().__init__('toy_driver', **kwargs)
        self.device_present = False
        self.state = ManagedState.UNCONFIGURED
        self.log = []
        self.autostart = AutoStart(self, lambda: self.state, 0.05) if autostart else None

    def on_configure(self, state):
        self.log.append('configure')
        if not self.device_present:
            return transition_result(False)
        self.state = ManagedState.INACTIVE
        return transition_result(True)

    def on_activate(self, state):
        self.log.append('activate')
        self.state = ManagedState.ACTIVE
        return transition_result(True)

    def on_deactivate(self, state):
        self.log.append('deactivate')
        self.state = ManagedState.INACTIVE
        return transition_result(True)

    def on_cleanup(self, state):
        self.log.append('cleanup')
        self.state = ManagedState.UNCONFIGURED
        return transition_result(True)


def test_autostart_waits_for_the_device_then_activates_once(ros_context):
    node = _Driver(True, context=ros_context)
    with node_with_probe(node, ros_context) as (executor, probe):
        assert wait_for(executor, lambda: node.autostart.attempts >= 3, 10.0)
        assert node.state is ManagedState.UNCONFIGURED
        node.device_present = True
        assert wait_for(executor, lambda: node.state is ManagedState.ACTIVE, 10.0)
        assert node.autostart.done
        change = probe.create_client(ChangeState, '/toy_driver/change_state')
        assert change.wait_for_service(timeout_sec=10.0)
        reply = call_service(executor, change, ChangeState.Request(
            transition=Transition(id=Transition.TRANSITION_DEACTIVATE)))
        assert reply.success and node.state is ManagedState.INACTIVE
        executor.spin_once(timeout_sec=0.3)
        assert node.state is ManagedState.INACTIVE, 'autostart undid an operator deactivate'


def test_an_orchestrator_drives_every_transition_and_a_failing_configure(ros_context):
    node = _Driver(False, context=ros_context)
    with node_with_probe(node, ros_context) as (executor, probe):
        change = probe.create_client(ChangeState, '/toy_driver/change_state')
        get = probe.create_client(GetState, '/toy_driver/get_state')
        assert change.wait_for_service(timeout_sec=10.0) and get.wait_for_service(10.0)
        executor.spin_once(timeout_sec=0.3)
        assert node.log == [], 'without autostart nothing may happen by itself'

        def transition(tid):
            return call_service(executor, change,
                                ChangeState.Request(transition=Transition(id=tid)))

        assert not transition(Transition.TRANSITION_CONFIGURE).success   # no device
        state = call_service(executor, get, GetState.Request()).current_state
        assert state.label == 'unconfigured'
        node.device_present = True
        assert transition(Transition.TRANSITION_CONFIGURE).success
        assert transition(Transition.TRANSITION_ACTIVATE).success
        assert call_service(executor, get, GetState.Request()).current_state.label == 'active'
        assert transition(Transition.TRANSITION_DEACTIVATE).success
        assert transition(Transition.TRANSITION_CLEANUP).success
        assert node.log == ['configure', 'configure', 'activate', 'deactivate', 'cleanup']


def test_an_invalid_transition_is_refused_not_a_crash(ros_context):
    from bitnaza_msgs_py.lifecycle_tools import refuse_invalid_transitions
    node = _Driver(False, context=ros_context)
    refuse_invalid_transitions(node)
    with node_with_probe(node, ros_context) as (executor, probe):
        change = probe.create_client(ChangeState, '/toy_driver/change_state')
        assert change.wait_for_service(timeout_sec=10.0)
        reply = call_service(executor, change, ChangeState.Request(
            transition=Transition(id=Transition.TRANSITION_ACTIVATE)))   # unconfigured
        assert not reply.success
        assert node.log == [] and node.state is ManagedState.UNCONFIGURED
        node.device_present = True
        reply = call_service(executor, change, ChangeState.Request(
            transition=Transition(id=Transition.TRANSITION_CONFIGURE)))
        assert reply.success, 'the node must still serve transitions after a refusal'

"""
Workspace-wide pytest set-up.

Tests import the packages from src/ (so they run before and after ``colcon build``), and
every test gets DDS on loopback with a ROS_DOMAIN_ID of its own (``ros_domain`` fixture).
"""
import itertools
import os
import sys

import pytest

TOP = os.path.dirname(os.path.abspath(__file__))
for _pkg in ('bitnaza_msgs_py', 'bitnaza_posture', 'bitnaza_drivers'):
    _path = os.path.join(TOP, 'src', _pkg)
    if _path not in sys.path:
        sys.path.insert(0, _path)

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('ROS_DOMAIN_ID', '90')
os.environ.setdefault('MPLBACKEND', 'Agg')

# Domain ids 70..101 for tests, a different one per test; on Linux ROS recommends 0..101
# (higher ids reach the ephemeral port range). The demo uses 61, experiments 62,
# benchmarks 63-67, the integration crossings 20-24, scripts/env.sh 42.
# BITNAZA_TEST_DOMAINS=lo-hi narrows the range, so that two suites run side by side on one
# machine (developers working in parallel) never share a domain.
_low, _high = (int(v) for v in os.environ.get('BITNAZA_TEST_DOMAINS', '70-101').split('-'))
_domains = itertools.cycle(range(_low, _high + 1))


@pytest.fixture
def ros_domain():
    """Give the test a ROS_DOMAIN_ID of its own and DDS on loopback; return the id."""
    domain = next(_domains)
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    os.environ['ROS_DOMAIN_ID'] = str(domain)
    yield domain
    os.environ['ROS_DOMAIN_ID'] = '90'


@pytest.fixture
def ros_context(ros_domain):
    """Yield an rclpy Context of the test's own (own domain, loopback)."""
    from bitnaza_msgs_py.testing import ros_context as make_context
    with make_context() as context:
        yield context


@pytest.fixture
def config_dir():
    """Return the workspace's config/ folder."""
    return os.path.join(TOP, 'config')

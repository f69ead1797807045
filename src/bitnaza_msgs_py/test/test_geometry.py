"""Rotation conversions: known rotations, round trips, the degrees flag, degenerate input."""
import math
import random

import pytest

from bitnaza_msgs_py.geometry import (matrix_to_quaternion, normalised, quaternion_conjugate,
                                      quaternion_multiply, quaternion_to_matrix,
                                      quaternion_to_rpy, rpy_to_quaternion)

H = math.sqrt(0.5)


def _same_rotation(a, b, tol=1e-12):
    """Return whether two unit quaternions are the same rotation (q and -q are)."""
    dot = abs(sum(x * y for x, y in zip(a, b)))
    return dot == pytest.approx(1.0, abs=tol)


def _random_quaternion(rng):
    return normalised([rng.gauss(0.0, 1.0) for _ in range(4)])


def test_known_rotations():
    assert rpy_to_quaternion(0.0, 0.0, math.pi / 2) == pytest.approx((H, 0.0, 0.0, H))
    assert rpy_to_quaternion(math.pi / 2, 0.0, 0.0) == pytest.approx((H, H, 0.0, 0.0))
    rows = quaternion_to_matrix((H, 0.0, 0.0, H))
    assert [v for row in rows for v in row] == pytest.approx([0, -1, 0, 1, 0, 0, 0, 0, 1])
    # Yaw after pitch after roll: R = Rz(yaw) Ry(pitch) Rx(roll).
    q = quaternion_multiply(rpy_to_quaternion(0.0, 0.0, 0.3),
                            quaternion_multiply(rpy_to_quaternion(0.0, -0.2, 0.0),
                                                rpy_to_quaternion(0.1, 0.0, 0.0)))
    assert q == pytest.approx(rpy_to_quaternion(0.1, -0.2, 0.3))


def test_degrees_flag_is_the_same_conversion_in_degrees():
    rng = random.Random(1)
    for _ in range(200):
        deg = (rng.uniform(-180, 180), rng.uniform(-89, 89), rng.uniform(-180, 180))
        rad = tuple(math.radians(v) for v in deg)
        q = rpy_to_quaternion(*deg, degrees=True)
        assert q == pytest.approx(rpy_to_quaternion(*rad), abs=1e-15)
        assert quaternion_to_rpy(*q, degrees=True) == pytest.approx(deg, abs=1e-9)
        assert quaternion_to_rpy(*q) == pytest.approx(rad, abs=1e-11)


def test_multiply_and_conjugate():
    rng = random.Random(2)
    identity = (1.0, 0.0, 0.0, 0.0)
    for _ in range(100):
        a, b, c = (_random_quaternion(rng) for _ in range(3))
        assert quaternion_multiply(a, quaternion_conjugate(a)) == pytest.approx(identity)
        assert quaternion_multiply(identity, a) == pytest.approx(a)
        assert quaternion_multiply(quaternion_multiply(a, b), c) == pytest.approx(
            quaternion_multiply(a, quaternion_multiply(b, c)))
    # Not commutative: x then y differs from y then x.
    x, y = rpy_to_quaternion(0.5, 0.0, 0.0), rpy_to_quaternion(0.0, 0.5, 0.0)
    assert quaternion_multiply(x, y) != pytest.approx(quaternion_multiply(y, x))


def test_matrix_round_trip_on_every_branch():
    rng = random.Random(3)
    # Rotations by about pi around x, y and z reach the three negative-trace branches.
    cases = [rpy_to_quaternion(3.1, 0.0, 0.0), rpy_to_quaternion(0.0, 0.0, 3.1),
             (0.01, 0.0, 0.99995, 0.0)] + [_random_quaternion(rng) for _ in range(300)]
    for q in cases:
        q = normalised(q)
        back = matrix_to_quaternion(quaternion_to_matrix(q))
        assert back[0] >= 0.0
        assert _same_rotation(back, q, tol=1e-9), (q, back)


def test_degenerate_input_raises_value_error():
    for bad in ((0.0, 0.0, 0.0, 0.0), (math.nan, 0.0, 0.0, 1.0), (math.inf, 0.0, 0.0, 0.0)):
        with pytest.raises(ValueError, match='not a rotation'):
            normalised(bad)
        with pytest.raises(ValueError):
            quaternion_to_rpy(*bad)
    with pytest.raises(ValueError):
        matrix_to_quaternion(((math.nan, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)))
    assert normalised((2.0, 0.0, 0.0, 0.0)) == (1.0, 0.0, 0.0, 0.0)

"""Quaternion and Euler-angle conversions (pure Python, REP-103 conventions)."""
import math
from typing import Tuple


def rpy_to_quaternion(roll: float, pitch: float, yaw: float) -> Tuple[float, float, float, float]:
    """
    Return (w, x, y, z) of R = Rz(yaw) Ry(pitch) Rx(roll), angles in radians.

    :param roll: rotation about x [rad]
    :param pitch: rotation about y [rad]
    :param yaw: rotation about z [rad]
    :returns: unit quaternion (w, x, y, z)
    """
    cr, sr = math.cos(roll / 2.0), math.sin(roll / 2.0)
    cp, sp = math.cos(pitch / 2.0), math.sin(pitch / 2.0)
    cy, sy = math.cos(yaw / 2.0), math.sin(yaw / 2.0)
    return (cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy)


def quaternion_to_rpy(w: float, x: float, y: float, z: float) -> Tuple[float, float, float]:
    """
    Return (roll, pitch, yaw) [rad] of a quaternion, the inverse of rpy_to_quaternion.

    :raises ValueError: for a zero or non-finite quaternion
    """
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    if not math.isfinite(norm) or norm < 1e-9:
        raise ValueError(f'not a rotation quaternion: {(w, x, y, z)!r}')
    w, x, y, z = w / norm, x / norm, y / norm, z / norm
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    sin_pitch = max(-1.0, min(1.0, 2.0 * (w * y - z * x)))
    pitch = math.asin(sin_pitch)
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw

"""
Rotations as quaternions (w, x, y, z), matrices and Euler angles (pure Python, REP-103).

One function per conversion. Euler angles are roll, pitch, yaw of
R = Rz(yaw) Ry(pitch) Rx(roll), in radians unless ``degrees=True`` (the Xsens Euler output
is in degrees). Matrices are given as rows. A zero or non-finite quaternion or matrix raises
``ValueError``.
"""
import math
from typing import Sequence, Tuple

Quaternion = Tuple[float, float, float, float]
Matrix = Tuple[Tuple[float, float, float], Tuple[float, float, float],
               Tuple[float, float, float]]

_MIN_NORM = 1e-9


def normalised(q: Sequence[float]) -> Quaternion:
    """
    Return ``q`` scaled to a unit quaternion.

    :raises ValueError: for a zero or non-finite quaternion
    """
    w, x, y, z = q
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    if not math.isfinite(norm) or norm < _MIN_NORM:
        raise ValueError(f'not a rotation quaternion: {tuple(q)!r}')
    return w / norm, x / norm, y / norm, z / norm


def quaternion_multiply(a: Sequence[float], b: Sequence[float]) -> Quaternion:
    """Return the Hamilton product a * b (the rotation b, then a)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def quaternion_conjugate(q: Sequence[float]) -> Quaternion:
    """Return the conjugate (the inverse rotation of a unit quaternion)."""
    return (q[0], -q[1], -q[2], -q[3])


def rpy_to_quaternion(roll: float, pitch: float, yaw: float,
                      degrees: bool = False) -> Quaternion:
    """
    Return (w, x, y, z) of R = Rz(yaw) Ry(pitch) Rx(roll).

    :param roll: rotation about x [rad, or deg with ``degrees``]
    :param pitch: rotation about y [rad, or deg with ``degrees``]
    :param yaw: rotation about z [rad, or deg with ``degrees``]
    :param degrees: the angles are given in degrees
    :returns: unit quaternion (w, x, y, z)
    """
    if degrees:
        roll, pitch, yaw = math.radians(roll), math.radians(pitch), math.radians(yaw)
    cr, sr = math.cos(roll / 2.0), math.sin(roll / 2.0)
    cp, sp = math.cos(pitch / 2.0), math.sin(pitch / 2.0)
    cy, sy = math.cos(yaw / 2.0), math.sin(yaw / 2.0)
    return (cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy)


def quaternion_to_rpy(w: float, x: float, y: float, z: float,
                      degrees: bool = False) -> Tuple[float, float, float]:
    """
    Return (roll, pitch, yaw) of a quaternion, the inverse of rpy_to_quaternion.

    :param degrees: return the angles in degrees instead of radians
    :raises ValueError: for a zero or non-finite quaternion
    """
    w, x, y, z = normalised((w, x, y, z))
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    sin_pitch = max(-1.0, min(1.0, 2.0 * (w * y - z * x)))
    pitch = math.asin(sin_pitch)
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    if degrees:
        return math.degrees(roll), math.degrees(pitch), math.degrees(yaw)
    return roll, pitch, yaw


def matrix_to_quaternion(m: Sequence[Sequence[float]]) -> Quaternion:
    """
    Return the unit quaternion (w >= 0) of a rotation matrix given as rows.

    :raises ValueError: for a degenerate or non-finite matrix
    """
    trace = m[0][0] + m[1][1] + m[2][2]
    q: Sequence[float]
    if trace > 0.0:
        s = 2.0 * math.sqrt(trace + 1.0)
        q = (0.25 * s, (m[2][1] - m[1][2]) / s, (m[0][2] - m[2][0]) / s,
             (m[1][0] - m[0][1]) / s)
    elif m[0][0] > m[1][1] and m[0][0] > m[2][2]:
        s = 2.0 * math.sqrt(max(1e-30, 1.0 + m[0][0] - m[1][1] - m[2][2]))
        q = ((m[2][1] - m[1][2]) / s, 0.25 * s, (m[0][1] + m[1][0]) / s,
             (m[0][2] + m[2][0]) / s)
    elif m[1][1] > m[2][2]:
        s = 2.0 * math.sqrt(max(1e-30, 1.0 + m[1][1] - m[0][0] - m[2][2]))
        q = ((m[0][2] - m[2][0]) / s, (m[0][1] + m[1][0]) / s, 0.25 * s,
             (m[1][2] + m[2][1]) / s)
    else:
        s = 2.0 * math.sqrt(max(1e-30, 1.0 + m[2][2] - m[0][0] - m[1][1]))
        q = ((m[1][0] - m[0][1]) / s, (m[0][2] + m[2][0]) / s, (m[1][2] + m[2][1]) / s,
             0.25 * s)
    return normalised(q if q[0] >= 0.0 else tuple(-v for v in q))


def quaternion_to_matrix(q: Sequence[float]) -> Matrix:
    """Return the rotation matrix (rows) of a unit quaternion."""
    w, x, y, z = q
    return ((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
            (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
            (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)))

"""
BITNAZA's physical constants and leg geometry, shared by the planner and the mock robot.

Body frame ``base_link``: origin at the centre of gravity (COG), x forward, y left, z up
(REP-103). The six wheel-legs stand at the vertices of a regular hexagon of circumradius
``HEXAGON_RADIUS_M`` at angles +30, -30, -90, -150, +150, +90 degrees, numbered clockwise
seen from above: leg_1 front-left, leg_2 front-right, leg_3 right, leg_4 rear-right,
leg_5 rear-left, leg_6 left. Legs are vertical in the body frame at the working extension.
Plain Python and numpy; no ROS import.
"""
import math
from dataclasses import dataclass, field
from typing import Tuple

import numpy as np

GRAVITY_M_PER_S2 = 9.81
BODY_MASS_KG = 436.0
BODY_SIZE_M = (1.6, 1.6, 1.2)            # length (x), width (y), height (z)
HEXAGON_RADIUS_M = 0.8                   # circumradius = side length of the hexagon
LEG_ANGLES_RAD: Tuple[float, ...] = tuple(math.radians(a) for a in (30, -30, -90, -150, 150, 90))
ATTACHMENT_HEIGHT_M = -0.35              # body attachment P_i below the COG
WHEEL_RADIUS_M = 0.15
WORKING_EXTENSION_M = 0.080              # rod extension at the working position
STROKE_M = (0.0, 0.160)                  # rod extension limits
LEG_LENGTH_AT_ZERO_EXTENSION_M = 0.35    # P_i to wheel centre with the rod retracted

# Spring-dampers per leg (errata note's consistent set) and the force-loop plant.
SPRING_STIFFNESS_N_PER_M = 36000.0
SPRING_DAMPING_N_S_PER_M = 1000.0
PLANT_KP_N_PER_S = 5000.0                # force rate per unit u
STATIC_LEG_FORCE_N = BODY_MASS_KG * GRAVITY_M_PER_S2 / 6.0   # 712.86 N

# Hardware limits that no parameter may exceed (plausibility checks and hard bounds).
CYLINDER_TOP_SPEED_M_PER_S = 0.3         # the electric cylinders' top rod speed
FORCE_SENSOR_RANGE_N = (-10000.0, 10000.0)  # rated range of the leg load cells (1 t class)
# Xsens MTi-300 measuring ranges (data sheet: accelerometer +-20 g, gyroscope +-450 deg/s).
IMU_ACCELERATION_RANGE_M_PER_S2 = 200.0
IMU_ANGULAR_RATE_RANGE_RAD_PER_S = math.radians(450.0)


def box_inertia_kg_m2(mass_kg: float = BODY_MASS_KG,
                      size_m: Tuple[float, float, float] = BODY_SIZE_M) -> np.ndarray:
    """Return the diagonal inertia tensor [kg m^2] of a solid box about its centre."""
    lx, ly, lz = size_m
    return np.diag([mass_kg * (ly ** 2 + lz ** 2) / 12.0,
                    mass_kg * (lx ** 2 + lz ** 2) / 12.0,
                    mass_kg * (lx ** 2 + ly ** 2) / 12.0])


@dataclass(frozen=True)
class LegGeometry:
    """
    Attachment points of the six legs, relative to the COG in the body frame [m].

    ``body_points_m[i]`` is P_i (on the body), ``wheel_points_m[i]`` is B_i (wheel end).
    """

    body_points_m: np.ndarray = field(default_factory=lambda: hexagon_points(
        HEXAGON_RADIUS_M, ATTACHMENT_HEIGHT_M))
    wheel_points_m: np.ndarray = field(default_factory=lambda: hexagon_points(
        HEXAGON_RADIUS_M,
        ATTACHMENT_HEIGHT_M - LEG_LENGTH_AT_ZERO_EXTENSION_M - WORKING_EXTENSION_M))


def hexagon_points(radius_m: float, height_m: float,
                   angles_rad: Tuple[float, ...] = LEG_ANGLES_RAD) -> np.ndarray:
    """Return the 6x3 points at ``radius_m`` and ``angles_rad``, at height ``height_m``."""
    return np.array([[radius_m * math.cos(a), radius_m * math.sin(a), height_m]
                     for a in angles_rad])

"""Tests of the terrain courses and the preset foot trajectory (ROS-free)."""
import dataclasses
import os

import numpy as np
import pytest
import yaml

from bitnaza_drivers.mock.courses import (Course, course_from_dict, COURSE_NAMES, CourseError,
                                          courses_dir, load_course, RoughGround, Slope)
from bitnaza_drivers.mock.physics import RobotSimulator
from bitnaza_msgs_py import robot

LEFT_Y, RIGHT_Y = 0.4, -0.4


def test_every_course_file_loads():
    for name in COURSE_NAMES:
        course = load_course(name)
        assert course.name == name
        assert course.end_x_m > course.start_x_m
    assert sorted(COURSE_NAMES) == sorted(
        f[:-5] for f in os.listdir(courses_dir()) if f.endswith('.yaml'))


def test_slope_is_a_trapezoid():
    slope = Course('s', [Slope(0.11, 1.5, 0.3, 0.5, -1.5, -0.1)])
    x = np.array([1.0, 1.5, 1.65, 1.8, 2.0, 2.3, 2.45, 2.6, 3.0])
    height, grad = slope.height_and_slope(x, np.full(x.shape, RIGHT_Y))
    assert height == pytest.approx([0, 0, 0.055, 0.11, 0.11, 0.11, 0.055, 0, 0], abs=1e-12)
    g = 0.11 / 0.3
    assert grad == pytest.approx([0, g / 2, g, g / 2, 0, g / 2 * -1, -g, -g / 2, 0], abs=1e-6)
    # Outside its band of y, nothing.
    assert slope.height_m(np.array([2.0]), np.array([LEFT_Y])) == pytest.approx([0.0])


def test_paper_courses_put_the_slopes_under_the_right_legs():
    parallel = load_course('parallel')
    x = np.array([2.0, 2.0])
    y = np.array([LEFT_Y, RIGHT_Y])
    assert parallel.height_m(x, y) == pytest.approx([0.050, 0.110])
    separated = load_course('separated')
    assert separated.height_m(x, y) == pytest.approx([0.050, 0.0])
    assert separated.height_m(x + 2.0, y) == pytest.approx([0.0, 0.110])
    assert load_course('flat').height_m(x, y) == pytest.approx([0.0, 0.0])


def test_rough_ground_is_seeded_and_has_its_rms():
    a = load_course('rough')
    b = load_course('rough')
    c = load_course('rough', seed=99)
    xs = np.linspace(2.0, 9.0, 2000)
    ys = np.full(xs.shape, 0.3)
    assert np.array_equal(a.height_m(xs, ys), b.height_m(xs, ys))
    assert not np.array_equal(a.height_m(xs, ys), c.height_m(xs, ys))
    ground = RoughGround(rms_height_m=0.015, seed=3)
    assert np.sqrt(np.mean(ground.grid[20:-20] ** 2)) == pytest.approx(0.015, rel=0.2)
    # Faded to zero at the start: the robot starts on flat ground.
    assert a.height_m(np.array([0.5, 1.0]), np.array([0.0, 0.0])) == pytest.approx([0, 0])
    # The gradient is the derivative of the height.
    h, dh = a.height_and_slope(xs, ys)
    numeric = np.gradient(h, xs)
    assert np.median(np.abs(numeric - dh)) < 0.02 * np.abs(dh).max()


def _perfect_map(course):
    course.foot_spec = dataclasses.replace(course.foot_spec, map_x_error_m=0.0,
                                           map_height_scale=1.0)
    return course


def test_foot_trajectory_keeps_the_body_level_over_the_terrain():
    sim = RobotSimulator(course=_perfect_map(load_course('parallel')))
    points = robot.LegGeometry().body_points_m
    times = np.arange(0.0, sim.course_duration_s(), 0.01)
    ext = np.array([sim.foot_trajectory(t)[0] for t in times])
    rate = np.array([sim.foot_trajectory(t)[1] for t in times])
    # Extension + ground = working extension + planned body raise, for every leg.
    for k, t in enumerate(times[::50]):
        x = sim.course_x_at(t)
        ground = sim.course.height_m(x + points[:, 0], points[:, 1])
        lift, _ = sim.course.foot_spec.raise_at(x)
        assert ext[k * 50] + ground == pytest.approx(0.080 + lift, abs=1e-9)
    assert ext[0] == pytest.approx([0.080] * 6)        # starts at the working extension
    assert ext.min() >= 0.0 and ext.max() <= 0.160      # within the stroke
    assert ext[:, 1].min() == pytest.approx(0.080 + 0.040 - 0.110)   # right legs on 110 mm
    # The rate is the time derivative of the extension.
    numeric = np.gradient(ext, times, axis=0)
    assert np.median(np.abs(numeric - rate)) < 1e-6
    assert np.abs(numeric - rate).max() < 0.06           # only at the ramp kinks


def test_foot_trajectory_follows_the_terrain_map_with_its_error():
    course = load_course('parallel')
    spec = course.foot_spec
    assert (spec.map_x_error_m, spec.map_height_scale) == (0.05, 1.10)
    points = robot.LegGeometry().body_points_m
    for x in (0.0, 1.0, 1.3, 1.8, 2.4, 3.0):
        ext, _ = course.foot_trajectory(x, 0.3, points[:, :2])
        mapped = 1.10 * course.height_m(x + points[:, 0] - 0.05, points[:, 1])
        lift, _ = spec.raise_at(x)
        np.testing.assert_allclose(ext, np.clip(0.080 + lift - mapped, 0.0, 0.160), atol=1e-12)


def test_bad_course_descriptions_raise_course_error():
    with pytest.raises(CourseError):
        load_course('no_such_course')
    with pytest.raises(CourseError):
        course_from_dict({'features': [{'type': 'crater'}]})
    with pytest.raises(CourseError):
        course_from_dict({'features': [{'type': 'slope', 'height_m': 'high',
                                        'start_x_m': 1.0}]})
    with pytest.raises(CourseError):
        course_from_dict({'features': [{'type': 'slope', 'height_m': 0.05, 'start_x_m': 1.0,
                                        'ramp_length_m': 0.0}]})
    with pytest.raises(CourseError):
        course_from_dict({'features': [{'type': 'slope', 'height_m': 0.05, 'start_x_m': 1.0,
                                        'ramp_m': 0.3}]})


def test_course_from_a_path(tmp_path):
    path = tmp_path / 'bump.yaml'
    path.write_text(yaml.safe_dump({'course': {
        'name': 'bump', 'features': [{'type': 'slope', 'height_m': 0.02, 'start_x_m': 1.0}]}}))
    course = load_course(str(path))
    assert course.name == 'bump'
    assert course.height_m(np.array([1.5]), np.array([0.0])) == pytest.approx([0.02])

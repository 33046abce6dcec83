"""Line-following robot of thesis §6.3 (15 cm/s on a square)."""

import numpy as np
import pytest

from lps.conventions import euler_from_rotation
from lps.errors import ConfigError
from lps.world.robot import LineFollowingRobot, thesis_robot


def test_outer_square_lap():
    r = thesis_robot("outer")
    assert r.length_m == pytest.approx(12.0) and r.lap_time_s == pytest.approx(80.0)
    t = np.linspace(0, 160, 2001)
    p = r.position_m(t)
    assert p.shape == (2001, 3) and np.allclose(p[:, 2], 0.15)
    assert np.allclose(r.nearest_point_distance(p[:, :2]), 0.0, atol=1e-12)  # always on the line
    steps = np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1)
    assert np.all(steps <= 0.15 * (t[1] - t[0]) + 1e-12)  # speed bound (corners cut the chord)
    assert np.allclose(r.position_m(80.0), r.position_m(0.0))  # closed: laps
    assert p[:, :2].min() == pytest.approx(0.5) and p[:, :2].max() == pytest.approx(3.5)


def test_heading_and_rotation():
    r = thesis_robot("inner")
    t = np.array([1.0, 14.0, 27.0, 40.0])  # one point per side of the 2 m square
    assert np.allclose(r.heading_rad(t), [0, np.pi / 2, np.pi, -np.pi / 2])
    R = r.rotation(t)
    for Ri, g in zip(R, r.heading_rad(t)):
        assert np.allclose(euler_from_rotation(Ri), [0, 0, g], atol=1e-12)
    assert np.allclose(r.R(1.0), np.eye(3))


def test_nearest_point_distance():
    r = LineFollowingRobot.square(2.0, centre_xy=(0.0, 0.0))
    assert r.nearest_point_distance([0.0, 0.0]) == pytest.approx(1.0)
    assert r.nearest_point_distance([2.0, 2.0]) == pytest.approx(np.sqrt(2.0))
    assert np.allclose(r.nearest_point_distance(np.array([[0.5, -1.2, 9.0], [1.1, 0.3, 0.0]])), [0.2, 0.1])


def test_open_line_stops_and_bad_input():
    r = LineFollowingRobot([[0, 0], [1, 0]], speed_m_s=0.5, closed=False)
    assert np.allclose(r.position_m(10.0), [1, 0, 0])
    with pytest.raises(ConfigError):
        LineFollowingRobot([[0, 0]])
    with pytest.raises(ConfigError):
        LineFollowingRobot([[0, 0], [0, 0], [1, 1]])
    with pytest.raises(ConfigError):
        thesis_robot("middle")

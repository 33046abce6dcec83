"""Line-following robot on a closed polyline (the moving target of thesis §6.3).

The IR and US receivers ride a line-following robot at 15 cm/s (average) on the room floor, on two
trajectories: a 3 m square (outer) and one within 2 x 2 m (inner). The robot runs at constant speed
along the line, level, heading along the current segment (``R = Rz(gamma)``, lps.conventions), and
turns on the spot at the vertices. :meth:`LineFollowingRobot.nearest_point_distance` is the thesis'
error metric: the distance from an estimate to the nearest point of the ground-truth path ([Pé19]).

Examples
--------
>>> robot = LineFollowingRobot.square(3.0, centre_xy=(2.0, 2.0), height_m=0.15)
>>> robot.length_m, round(robot.lap_time_s, 1)
(12.0, 80.0)
>>> robot.position_m(10.0).round(3).tolist()
[2.0, 0.5, 0.15]
>>> float(robot.nearest_point_distance([2.0, 0.6]).round(12))
0.1
"""

from __future__ import annotations

import numpy as np

from lps import constants as K
from lps.conventions import rot_z
from lps.errors import ConfigError

__all__ = ["LineFollowingRobot", "thesis_robot"]


class LineFollowingRobot:
    """Constant-speed motion along a polyline.

    Parameters
    ----------
    waypoints_m : (P, 2) array
        Vertices of the line on the floor (x, y), in the order travelled; P >= 2.
    speed_m_s : float
        Speed along the line (thesis: 15 cm/s).
    height_m : float
        Height of the receivers above the floor (z of ``position_m``).
    closed : bool
        The line returns to the first vertex (laps); otherwise the robot stops at the last one.
    start_offset_m : float
        Arc length at t = 0.
    """

    def __init__(self, waypoints_m, speed_m_s: float = K.ROBOT_SPEED_M_S, height_m: float = 0.0,
                 closed: bool = True, start_offset_m: float = 0.0):
        w = np.asarray(waypoints_m, dtype=float)
        if w.ndim != 2 or w.shape[1] != 2 or w.shape[0] < 2 or not np.all(np.isfinite(w)):
            raise ConfigError("waypoints_m", f"expected a finite (P >= 2, 2) array, got shape {w.shape}")
        if not np.isfinite(speed_m_s) or speed_m_s <= 0:
            raise ConfigError("speed_m_s", f"must be positive, got {speed_m_s!r}")
        verts = np.vstack([w, w[:1]]) if closed else w
        seg = np.diff(verts, axis=0)
        seg_len = np.linalg.norm(seg, axis=1)
        if np.any(seg_len <= 0):
            raise ConfigError("waypoints_m", "consecutive waypoints must differ")
        self.waypoints_m = w
        self.speed_m_s = float(speed_m_s)
        self.height_m = float(height_m)
        self.closed = bool(closed)
        self.start_offset_m = float(start_offset_m)
        self._verts = verts
        self._seg = seg
        self._seg_len = seg_len
        self._cum = np.concatenate([[0.0], np.cumsum(seg_len)])

    @classmethod
    def square(cls, side_m: float, centre_xy=(0.0, 0.0), **kwargs) -> LineFollowingRobot:
        """Closed square path of ``side_m``, counter-clockwise from its (min x, min y) corner."""
        if not side_m > 0:
            raise ConfigError("side_m", f"must be positive, got {side_m!r}")
        c = np.asarray(centre_xy, dtype=float)
        h = 0.5 * float(side_m)
        w = c + np.array([[-h, -h], [h, -h], [h, h], [-h, h]])
        return cls(w, closed=True, **kwargs)

    @property
    def length_m(self) -> float:
        """Length of one lap (closed) or of the whole line (open)."""
        return float(self._cum[-1])

    @property
    def lap_time_s(self) -> float:
        return self.length_m / self.speed_m_s

    def _arc(self, t_s) -> np.ndarray:
        s = self.start_offset_m + self.speed_m_s * np.asarray(t_s, dtype=float)
        if self.closed:
            return np.mod(s, self.length_m)
        return np.clip(s, 0.0, self.length_m)

    def _segment(self, s) -> np.ndarray:
        return np.clip(np.searchsorted(self._cum, s, side="right") - 1, 0, self._seg.shape[0] - 1)

    def position_m(self, t_s) -> np.ndarray:
        """Receiver position (3,) for a scalar time, (n, 3) for an array of times."""
        s = self._arc(t_s)
        i = self._segment(s)
        frac = (s - self._cum[i]) / self._seg_len[i]
        xy = self._verts[i] + frac[..., None] * self._seg[i]
        return np.concatenate([xy, np.full(xy.shape[:-1] + (1,), self.height_m)], axis=-1)

    def heading_rad(self, t_s) -> np.ndarray:
        """Heading gamma (radians, from +X toward +Y) of the current segment."""
        i = self._segment(self._arc(t_s))
        return np.arctan2(self._seg[i, 1], self._seg[i, 0])

    def rotation(self, t_s) -> np.ndarray:
        """Receiver-to-world rotation ``Rz(gamma)`` (level receiver): (3, 3) or (n, 3, 3)."""
        g = self.heading_rad(t_s)
        if np.ndim(g) == 0:
            return rot_z(float(g))
        return np.array([rot_z(float(a)) for a in g])

    R = rotation  # the world.Trajectory contract names it R(t)

    def nearest_point_distance(self, xy) -> np.ndarray:
        """Horizontal distance (m) from points (2,) or (n, 2) to the nearest point of the path.

        Only x and y are used (a (n, 3) input is accepted and its z ignored).
        """
        q = np.asarray(xy, dtype=float)
        scalar = q.ndim == 1
        q = np.atleast_2d(q)[:, :2]
        a = self._verts[:-1]                       # (S, 2) segment starts
        d = self._seg                              # (S, 2)
        t = np.einsum("nsk,sk->ns", q[:, None, :] - a[None], d) / (self._seg_len**2)[None]
        t = np.clip(t, 0.0, 1.0)
        closest = a[None] + t[..., None] * d[None]
        dist = np.linalg.norm(q[:, None, :] - closest, axis=2).min(axis=1)
        return dist[0] if scalar else dist

    def path_points(self, spacing_m: float = 0.01) -> np.ndarray:
        """Points (M, 2) along the path every ``spacing_m`` (for plots)."""
        s = np.arange(0.0, self.length_m, spacing_m)
        i = self._segment(s)
        frac = (s - self._cum[i]) / self._seg_len[i]
        return self._verts[i] + frac[:, None] * self._seg[i]


def thesis_robot(path: str = "outer", room_size_m=K.SCENARIO2_ROOM_SIZE_M, height_m: float = 0.15,
                 speed_m_s: float = K.ROBOT_SPEED_M_S) -> LineFollowingRobot:
    """The robot of §6.3.3 in scenario no. 2 (a 4 x 4 m room, origin at a floor corner).

    ``"outer"``: a 3 m square centred in the room (thesis). ``"inner"``: the thesis only says the
    trajectory lies within 2 x 2 m; we take the 2 m square centred in the room.
    The receiver height ``height_m`` on the robot is our assumption.
    """
    cx, cy = 0.5 * float(room_size_m[0]), 0.5 * float(room_size_m[1])
    if path == "outer":
        side = K.ROBOT_OUTER_SQUARE_M
    elif path == "inner":
        side = K.ROBOT_INNER_AREA_M
    else:
        raise ConfigError("path", f"must be 'outer' or 'inner', got {path!r}")
    return LineFollowingRobot.square(side, centre_xy=(cx, cy), height_m=height_m, speed_m_s=speed_m_s)

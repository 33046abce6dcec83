"""Foxglove channels derived from the bus messages, written by the recorder beside the ``lps.v1`` ones.

A recording then shows the scene in tools that know Foxglove's schemas but not ours: Foxglove's 3D,
Log and Plot panels (layout ``deploy/foxglove/lps.json``) and rerun's own MCAP import
(``rerun FILE.mcap``, ``rerun mcap convert``), which turns ``foxglove.FrameTransform`` into
``Transform3D``, ``foxglove.PointCloud`` into ``Points3D``, ``foxglove.PoseInFrame`` into
``InstancePoses3D`` and ``foxglove.Log`` into ``TextLog`` (rerun 0.41 does not import
``foxglove.SceneUpdate``: the point clouds are what it draws).

Channels (topics start with ``foxglove/``; ``lps replay`` does not publish them, they are derived):

=====================================  =====================  ==========================================
topic                                  schema                 from
=====================================  =====================  ==========================================
``foxglove/cell/<cell>/scene``         foxglove.SceneUpdate   CellConfig: room edges, beacons (spheres
                                                              and labels), beam cones (half-power angle)
``foxglove/cell/<cell>/beacons``       foxglove.PointCloud    CellConfig: beacon positions (for rerun)
``foxglove/cell/<cell>/outline``       foxglove.PointCloud    CellConfig: room edges and cone outlines
                                                              sampled every ``OUTLINE_STEP_M`` (for rerun)
``foxglove/rx/<rx>/tf/<method>``       foxglove.FrameTransform  Fix: ``world`` → ``<rx>/<method>``
``foxglove/rx/<rx>/odom/<method>``     foxglove.Odometry      Fix: pose with its 6×6 covariance over
                                                              (x, y, z, rotation about the world's x, y, z)
``foxglove/rx/<rx>/scene``             foxglove.SceneUpdate   Fix: each method's 95 % position ellipsoid
``foxglove/rx/<rx>/trail/<method>``    foxglove.PointCloud    Fix: the last ``trail`` positions
``foxglove/rx/<rx>/alternatives/<m>``  foxglove.PosesInFrame  Fix: the other poses of an ambiguous fix
``foxglove/rx/<rx>/tf/truth``, ``…/trail/truth``              GroundTruth (simulation): ``<rx>/truth``
``foxglove/target/<t>/…``              (as for ``rx``)        a centralized target's Fix: ``<t>/<method>``
``foxglove/log``                       foxglove.Log           Event, and a fix method's status changes
=====================================  =====================  ==========================================

Frames: ``world`` (:mod:`lps.conventions`: metres, Z up) and, per receiver and method, the child
frame ``<rx>/<method>`` (receiver frame: Z along the boresight); ``<rx>/truth`` for the simulator's
truth. Times: each message's ``timestamp`` is the frame's acquisition time; its MCAP log time the
source message's.

The orientation covariance: ``lps.v1.Fix.covariance`` is over the Euler angles (α, β, γ) of
``R = Rz(γ)·Ry(β)·Rx(α)``; Foxglove's (and ROS's ``PoseWithCovariance``) is over small rotations
about the fixed axes of the parent frame, ``R' = exp([δθ]×)·R``. First order,
``δθ = J·(δα, δβ, δγ)`` with ``J = [Rz·Ry·e_x, Rz·e_y, e_z]`` (:func:`euler_jacobian_world`), so the
pose covariance becomes ``T·Σ·Tᵀ``, ``T = diag(I₃, J)`` (:func:`pose_covariance_rotvec`).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.Odometry_pb2 import Odometry
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

from lps.constants import IR_LED_BEAM_ANGLE_DEG, VISIBLE_LED_BEAM_ANGLE_DEG
from lps.conventions import quaternion_xyzw, rotation_from_euler

__all__ = [
    "FOXGLOVE_PREFIX",
    "FoxgloveDeriver",
    "euler_jacobian_world",
    "point_cloud_xyz",
    "pose_covariance_rotvec",
    "read_point_cloud_xyz",
]

FOXGLOVE_PREFIX = "foxglove/"
WORLD = "world"
LOG_TOPIC = "foxglove/log"
OUTLINE_STEP_M = 0.10          # spacing of the sampled room edges and cone outlines (for rerun)
CONE_SLANT_M = 0.5             # drawn length of a beam cone's generators (as the rerun viewer)
ELLIPSOID_PROBABILITY = 0.95   # the position ellipsoid drawn around each fix

_FIX_OK, _FIX_NO_FIX, _FIX_AMBIGUOUS, _FIX_INVALID = 4, 1, 2, 3   # lps.v1.FixStatus
_LIGHT_VISIBLE = 1
_LOG_LEVEL = {0: Log.INFO, 1: Log.WARNING, 2: Log.ERROR}          # lps.v1.EventLevel -> foxglove.Log.Level
_FIX_STATUS_NAME = {0: "unspecified", 4: "ok", 1: "no_fix", 2: "ambiguous", 3: "invalid"}

# The same colours as the rerun viewer (lps.viewer.logger), without importing rerun.
PALETTE = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
           (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207))
METHOD_COLORS = {
    "aoa": (31, 119, 180), "epnp": (255, 127, 14), "ippe": (148, 103, 189), "rpnp": (227, 119, 194),
    "ml": (214, 39, 40), "us": (23, 190, 207), "fused": (255, 215, 0), "ml-level": (140, 86, 75),
    "track": (188, 189, 34), "track-level": (127, 127, 0), "truth": (44, 200, 44),
}
_ROOM_COLOR = (150, 150, 150)


def _ellipsoid_scale(p: float = ELLIPSOID_PROBABILITY) -> float:
    """sqrt of the χ²₃ quantile ``p`` (2.796 for 95 %): the Mahalanobis radius of the ellipsoid."""
    from scipy.special import chdtri      # inverse survival function of χ² (lighter than scipy.stats)

    return math.sqrt(float(chdtri(3, 1.0 - p)))


# One definition of the Euler -> world-axis rotation-vector Jacobian (ROS's and Foxglove's covariance
# convention are the same): lps.ros2.covariance, which derives it and is checked against the exact map.
from lps.ros2.covariance import euler_to_rotvec_jacobian as euler_jacobian_world  # noqa: E402


def pose_covariance_rotvec(cov_euler: np.ndarray, rotation_rad) -> np.ndarray:
    """6×6 covariance over (x, y, z, δθx, δθy, δθz) (world-axis small rotations) from ours over
    (x, y, z, α, β, γ): ``T·Σ·Tᵀ`` with ``T = diag(I₃, J)`` (:func:`lps.ros2.covariance.covariance_to_ros`)."""
    from lps.ros2.covariance import covariance_to_ros

    return covariance_to_ros(cov_euler, [float(v) for v in rotation_rad])


def point_cloud_xyz(frame_id: str, points_m, colors, stamp_ns: int) -> PointCloud:
    """A ``foxglove.PointCloud``: float32 x, y, z and uint8 red, green, blue, alpha per point (16 bytes)."""
    pts = np.asarray(points_m, dtype=np.float32).reshape(-1, 3)
    rgba = np.asarray(colors, dtype=np.uint8).reshape(-1, 4)
    if rgba.shape[0] == 1 and pts.shape[0] != 1:
        rgba = np.repeat(rgba, pts.shape[0], axis=0)
    rec = np.zeros(pts.shape[0], dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"),
                                        ("blue", "u1"), ("alpha", "u1")])
    rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    rec["red"], rec["green"], rec["blue"], rec["alpha"] = rgba.T
    msg = PointCloud(frame_id=frame_id, point_stride=16, data=rec.tobytes())
    msg.timestamp.FromNanoseconds(int(stamp_ns))
    msg.pose.orientation.w = 1.0
    for i, name in enumerate(("x", "y", "z")):
        msg.fields.add(name=name, offset=4 * i, type=PackedElementField.FLOAT32)
    for i, name in enumerate(("red", "green", "blue", "alpha")):
        msg.fields.add(name=name, offset=12 + i, type=PackedElementField.UINT8)
    return msg


def read_point_cloud_xyz(msg: PointCloud) -> np.ndarray:
    """(N, 3) float positions of a cloud written by :func:`point_cloud_xyz` (reads its field offsets)."""
    off = {f.name: f.offset for f in msg.fields}
    raw = np.frombuffer(msg.data, dtype=np.uint8).reshape(-1, msg.point_stride)
    return np.stack([raw[:, off[k]:off[k] + 4].copy().view("<f4")[:, 0] for k in ("x", "y", "z")], axis=1).astype(float)


def _quat_z_to(d: np.ndarray) -> tuple[float, float, float, float]:
    """Quaternion (x, y, z, w) of the shortest rotation taking e_z to the unit vector ``d``."""
    z = np.array([0.0, 0.0, 1.0])
    w = 1.0 + float(z @ d)
    if w < 1e-9:                     # d = -e_z: half a turn about x
        return 1.0, 0.0, 0.0, 0.0
    x, y, zz = np.cross(z, d)
    n = math.sqrt(x * x + y * y + zz * zz + w * w)
    return x / n, y / n, zz / n, w / n


def _set_pose(pose, position, q) -> None:
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in position)
    pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = (float(v) for v in q)


def _color(c, rgb, alpha: float = 1.0) -> None:
    c.r, c.g, c.b, c.a = rgb[0] / 255.0, rgb[1] / 255.0, rgb[2] / 255.0, alpha


def _vec(v) -> np.ndarray:
    return np.array([v.x, v.y, v.z], dtype=float)


def _box_edges(lo: np.ndarray, hi: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    corners = [np.array([x, y, z]) for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
    edges = []
    for i in range(8):
        for j in range(i + 1, 8):
            if int(np.sum(corners[i] != corners[j])) == 1:
                edges.append((corners[i], corners[j]))
    return edges


def _sample_segment(a: np.ndarray, b: np.ndarray, step: float) -> np.ndarray:
    n = max(2, int(math.ceil(np.linalg.norm(b - a) / step)) + 1)
    return a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)


@dataclass
class _RxState:
    trails: dict[str, deque] = field(default_factory=dict)
    trail_sent_ns: dict[str, int] = field(default_factory=dict)
    pose_sent_ns: dict[str, int] = field(default_factory=dict)
    status: dict[str, int] = field(default_factory=dict)
    ambiguous: set[str] = field(default_factory=set)


class FoxgloveDeriver:
    """Turn recorded bus messages into Foxglove messages (pure: no zenoh, no files).

    Parameters
    ----------
    room_m : ((3,), (3,)) or None
        The room box (low and high corners, metres); None: a box around the beacons (0.5 m margin,
        floor at z = 0), as the rerun viewer draws it.
    trail : int
        Positions kept per method in the ``trail`` point clouds (0: no trails).
    trail_rate_hz : float
        At most this many trail clouds per second per method and receiver, by message stamp (every fix
        still joins the trail). A cloud re-sends the whole trail, so one per fix costs O(trail) per
        message: at fleet rates that was most of the recorder's time; 0: one per fix.
    pose_rate_hz : float
        At most this many ``tf`` / ``odom`` / ``scene`` messages per second per method and receiver (and
        ``tf/truth`` per receiver), by message stamp; 0 (default): one per fix. A fleet's fixes at 20 Hz
        derive ~7 messages per receiver frame, most of the recorder's time; the ``lps.v1`` fixes are recorded
        whole either way (a recording made with ``[recorder] foxglove = false`` gets one per fix afterwards
        from ``lps export --foxglove``, :func:`add_foxglove_channels`).
        Status changes (``foxglove/log``), a lost fix's ellipsoid deletion and the alternatives of an
        ambiguous fix are never skipped.

    ``derive(topic, msg, log_ns)`` returns ``[(topic, message), …]`` to write beside ``msg``
    (any ``lps.v1`` message; the ones it does not use give ``[]``).
    """

    def __init__(self, room_m=None, trail: int = 120, trail_rate_hz: float = 0.0, pose_rate_hz: float = 0.0):
        self.room_m = None if room_m is None else (np.asarray(room_m[0], float), np.asarray(room_m[1], float))
        self.trail = int(trail)
        self.trail_period_ns = int(1e9 / trail_rate_hz) if trail_rate_hz > 0 else 0
        self.pose_period_ns = int(1e9 / pose_rate_hz) if pose_rate_hz > 0 else 0
        self.skipped = 0          # fixes / truths whose pose channels the rate limit skipped
        self.n_sigma = _ellipsoid_scale()
        self._rx: dict[str, _RxState] = {}
        self._outline_version: dict[str, int] = {}
        self.derived = 0

    def derive(self, topic: str, msg, log_ns: int) -> list[tuple[str, object]]:
        name = msg.DESCRIPTOR.full_name
        if name == "lps.v1.Fix":
            out = self._fix(topic, msg)
        elif name == "lps.v1.GroundTruth":
            out = self._truth(topic, msg)
        elif name == "lps.v1.CellConfig":
            out = self._cell(msg, log_ns)
        elif name == "lps.v1.Event":
            out = self._event(msg, log_ns)
        else:
            return []
        self.derived += len(out)
        return out

    # -- cell ------------------------------------------------------------------------------------

    def _room(self, beacons: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.room_m is not None:
            return self.room_m
        margin = 0.5
        lo = np.array([beacons[:, 0].min() - margin, beacons[:, 1].min() - margin, min(0.0, beacons[:, 2].min())])
        hi = np.array([beacons[:, 0].max() + margin, beacons[:, 1].max() + margin,
                       max(beacons[:, 2].max(), lo[2] + 0.1)])
        return lo, hi

    def _cell(self, msg, log_ns: int) -> list[tuple[str, object]]:
        fixed = [b for b in msg.beacons if not b.target_id]
        if not fixed:
            return []
        cell = msg.cell_id or "cell"
        stamp = int(msg.header.stamp_ns or log_ns)
        pos = np.array([_vec(b.position_m) for b in fixed])
        lo, hi = self._room(pos)
        scene = SceneUpdate()
        room = scene.entities.add(frame_id=WORLD, id=f"{cell}/room")
        room.timestamp.FromNanoseconds(stamp)
        line = room.lines.add(type=LinePrimitive.LINE_LIST, thickness=2.0, scale_invariant=True)
        line.pose.orientation.w = 1.0
        _color(line.color, _ROOM_COLOR, 1.0)
        outline, outline_colors = [], []
        for a, b in _box_edges(lo, hi):
            for p in (a, b):
                line.points.add(x=float(p[0]), y=float(p[1]), z=float(p[2]))
            seg = _sample_segment(a, b, OUTLINE_STEP_M)
            outline.append(seg)
            outline_colors += [(*_ROOM_COLOR, 255)] * len(seg)
        colors = []
        for i, (b, p) in enumerate(zip(fixed, pos)):
            rgb = PALETTE[i % len(PALETTE)]
            colors.append((*rgb, 255))
            ent = scene.entities.add(frame_id=WORLD, id=f"{cell}/beacon/{b.id}")
            ent.timestamp.FromNanoseconds(stamp)
            sph = ent.spheres.add()
            _set_pose(sph.pose, p, (0.0, 0.0, 0.0, 1.0))
            sph.size.x = sph.size.y = sph.size.z = 0.08
            _color(sph.color, rgb)
            txt = ent.texts.add(billboard=True, font_size=14.0, scale_invariant=True, text=b.id)
            _set_pose(txt.pose, p + np.array([0.0, 0.0, 0.08]), (0.0, 0.0, 0.0, 1.0))
            _color(txt.color, (255, 255, 255))
            # the beam cone: apex at the LED, opening along the boresight, half-angle = half the beam angle
            beam = b.beam_angle_deg or (VISIBLE_LED_BEAM_ANGLE_DEG if b.light == _LIGHT_VISIBLE
                                        else IR_LED_BEAM_ANGLE_DEG)
            half = math.radians(beam) / 2.0
            d = _vec(b.boresight) if b.HasField("boresight") else np.array([0.0, 0.0, -1.0])
            nd = np.linalg.norm(d)
            d = np.array([0.0, 0.0, -1.0]) if not np.isfinite(nd) or nd < 1e-12 else d / nd
            h, r = CONE_SLANT_M * math.cos(half), CONE_SLANT_M * math.sin(half)
            cyl = ent.cylinders.add(bottom_scale=1.0, top_scale=0.0)     # top (+z) is the apex
            _set_pose(cyl.pose, p + 0.5 * h * d, _quat_z_to(-d))
            cyl.size.x = cyl.size.y = 2.0 * r
            cyl.size.z = h
            _color(cyl.color, rgb, 0.15)
            # its outline for rerun: the base circle and eight generators
            u = np.cross(d, [1.0, 0.0, 0.0] if abs(d[0]) < 0.9 else [0.0, 1.0, 0.0])
            u /= np.linalg.norm(u)
            v = np.cross(d, u)
            centre = p + h * d
            n_circle = max(8, int(math.ceil(2 * math.pi * r / OUTLINE_STEP_M)))
            a = np.linspace(0.0, 2 * math.pi, n_circle, endpoint=False)
            pts = [centre + r * (np.cos(a)[:, None] * u + np.sin(a)[:, None] * v)]
            for g in np.linspace(0.0, 2 * math.pi, 8, endpoint=False):
                pts.append(_sample_segment(p, centre + r * (math.cos(g) * u + math.sin(g) * v), OUTLINE_STEP_M))
            pts = np.concatenate(pts)
            outline.append(pts)
            outline_colors += [(*rgb, 160)] * len(pts)
        out: list[tuple[str, object]] = [(f"foxglove/cell/{cell}/scene", scene),
                                         (f"foxglove/cell/{cell}/beacons", point_cloud_xyz(WORLD, pos, colors, stamp))]
        out.append((f"foxglove/cell/{cell}/outline",
                    point_cloud_xyz(WORLD, np.concatenate(outline), outline_colors, stamp)))
        return out

    # -- fixes -----------------------------------------------------------------------------------

    def _state(self, rx: str) -> _RxState:
        st = self._rx.get(rx)
        if st is None:
            st = self._rx[rx] = _RxState()
        return st

    @staticmethod
    def _rx_method(topic: str, msg) -> tuple[str, str, str]:
        """("rx" | "target", its id, method) of ``lps/v1/rx/<rx>/fix/<method>`` or
        ``lps/v1/target/<target>/fix[/<method>]`` (centralized: the target's pose, not a receiver's)."""
        parts = topic.split("/")
        if len(parts) > 3 and parts[2] == "target":
            return "target", parts[3], msg.method or (parts[5] if len(parts) > 5 else "fix")
        rx = msg.frame.receiver_id or (parts[3] if len(parts) > 3 and parts[2] == "rx" else "") or msg.target_id or "rx"
        return "rx", rx, msg.method or (parts[5] if len(parts) > 5 else "fix")

    def _trail(self, st: _RxState, rx: str, name: str, position: np.ndarray, stamp: int, kind: str = "rx") -> list:
        if self.trail <= 0:
            return []
        tr = st.trails.get(name)
        if tr is None:
            tr = st.trails[name] = deque(maxlen=self.trail)
        tr.append(position)
        if self.trail_period_ns:
            last = st.trail_sent_ns.get(name)
            if last is not None and 0 <= stamp - last < self.trail_period_ns:
                return []
            st.trail_sent_ns[name] = stamp
        rgb = METHOD_COLORS.get(name, (200, 200, 200))
        return [(f"foxglove/{kind}/{rx}/trail/{name}", point_cloud_xyz(WORLD, np.array(tr), [(*rgb, 255)], stamp))]

    def _due(self, st: _RxState, name: str, stamp: int) -> bool:
        """Whether ``name``'s pose channels are due at ``stamp`` (``pose_rate_hz``); marks them sent."""
        if not self.pose_period_ns:
            return True
        last = st.pose_sent_ns.get(name)
        if last is not None and 0 <= stamp - last < self.pose_period_ns:
            self.skipped += 1
            return False
        st.pose_sent_ns[name] = stamp
        return True

    def _fix(self, topic: str, msg) -> list[tuple[str, object]]:
        kind, rx, method = self._rx_method(topic, msg)
        st = self._state(f"{kind}/{rx}")
        stamp = int(msg.frame.acq_time_ns or msg.header.stamp_ns)
        status = int(msg.status)
        out: list[tuple[str, object]] = []
        prev = st.status.get(method)
        if prev != status and not (prev is None and status == _FIX_OK):
            level = Log.INFO if status in (_FIX_OK, _FIX_AMBIGUOUS) else Log.WARNING
            log = Log(level=level, name=f"fix/{rx}/{method}",
                      message=f"{rx} {method}: {_FIX_STATUS_NAME.get(status, status)}"
                              + (f" ({msg.reason})" if msg.reason else ""))
            log.timestamp.FromNanoseconds(stamp)
            out.append((LOG_TOPIC, log))
        st.status[method] = status
        pm, rm = msg.position_m, msg.rotation_rad
        xyz, abg = (pm.x, pm.y, pm.z), (rm.x, rm.y, rm.z)   # plain floats first: most fixes end here at fleet rates
        scene_topic = f"foxglove/{kind}/{rx}/scene"
        ent_id = f"{rx}/{method}/covariance"
        if status not in (_FIX_OK, _FIX_AMBIGUOUS) or not all(map(math.isfinite, xyz + abg)):
            if prev in (_FIX_OK, _FIX_AMBIGUOUS):          # the method lost its fix: clear its ellipsoid
                upd = SceneUpdate()
                dele = upd.deletions.add(id=ent_id, type=0)   # MATCHING_ID
                dele.timestamp.FromNanoseconds(stamp)
                out.append((scene_topic, upd))
            return out
        if not (len(msg.alternatives) or method in st.ambiguous) and not self._due(st, method, stamp):
            return out + self._trail(st, rx, method, xyz, stamp, kind)
        position, rot = np.array(xyz), np.array(abg)
        R = rotation_from_euler(*rot)
        q = quaternion_xyzw(R)
        child = f"{rx}/{method}"
        tf = FrameTransform(parent_frame_id=WORLD, child_frame_id=child)
        tf.timestamp.FromNanoseconds(stamp)
        tf.translation.x, tf.translation.y, tf.translation.z = (float(v) for v in position)
        tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w = q
        out.append((f"foxglove/{kind}/{rx}/tf/{method}", tf))
        odom = Odometry(frame_id=WORLD, body_frame_id=child)
        odom.timestamp.FromNanoseconds(stamp)
        _set_pose(odom.pose, position, q)
        cov = np.asarray(msg.covariance, dtype=float)
        have_cov = cov.size == 36 and bool(np.all(np.isfinite(cov)))
        if have_cov:
            odom.pose_covariance.extend(pose_covariance_rotvec(cov, rot).ravel().tolist())
        odom.metadata.add(key="method", value=method)
        odom.metadata.add(key="status", value=_FIX_STATUS_NAME.get(status, str(status)))
        out.append((f"foxglove/{kind}/{rx}/odom/{method}", odom))
        if have_cov:
            c3 = cov.reshape(6, 6)[:3, :3]
            w, V = np.linalg.eigh(0.5 * (c3 + c3.T))
            if np.linalg.det(V) < 0:
                V[:, 2] = -V[:, 2]
            upd = SceneUpdate()
            ent = upd.entities.add(frame_id=WORLD, id=ent_id)
            ent.timestamp.FromNanoseconds(stamp)
            ent.metadata.add(key="probability", value=f"{ELLIPSOID_PROBABILITY:g}")
            sph = ent.spheres.add()
            _set_pose(sph.pose, position, quaternion_xyzw(V))
            d = 2.0 * self.n_sigma * np.sqrt(np.clip(w, 0.0, None))
            sph.size.x, sph.size.y, sph.size.z = (float(v) for v in d)
            _color(sph.color, METHOD_COLORS.get(method, (200, 200, 200)), 0.3)
            out.append((scene_topic, upd))
        out += self._trail(st, rx, method, position, stamp, kind)
        alt_topic = f"foxglove/{kind}/{rx}/alternatives/{method}"
        if len(msg.alternatives) or method in st.ambiguous:
            poses = PosesInFrame(frame_id=WORLD)
            poses.timestamp.FromNanoseconds(stamp)
            for a in msg.alternatives:
                _set_pose(poses.poses.add(), _vec(a.position_m), quaternion_xyzw(rotation_from_euler(*_vec(a.rotation_rad))))
            out.append((alt_topic, poses))     # an empty one clears the display when the ambiguity ends
            if len(msg.alternatives):
                st.ambiguous.add(method)
            else:
                st.ambiguous.discard(method)
        return out

    def _truth(self, topic: str, msg) -> list[tuple[str, object]]:
        parts = topic.split("/")
        if len(parts) < 4 or parts[2] != "rx":
            return []                        # targets' truth (centralized): not a receiver frame
        rx = msg.frame.receiver_id or parts[3]
        pm, rm = msg.position_m, msg.rotation_rad
        xyz, abg = (pm.x, pm.y, pm.z), (rm.x, rm.y, rm.z)
        if not all(map(math.isfinite, xyz + abg)):
            return []
        stamp = int(msg.frame.acq_time_ns or msg.header.stamp_ns)
        st = self._state(f"rx/{rx}")
        if not self._due(st, "truth", stamp):
            return self._trail(st, rx, "truth", xyz, stamp)
        position, rot = np.array(xyz), np.array(abg)
        tf = FrameTransform(parent_frame_id=WORLD, child_frame_id=f"{rx}/truth")
        tf.timestamp.FromNanoseconds(stamp)
        tf.translation.x, tf.translation.y, tf.translation.z = (float(v) for v in position)
        tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w = quaternion_xyzw(rotation_from_euler(*rot))
        return [(f"foxglove/rx/{rx}/tf/truth", tf), *self._trail(st, rx, "truth", position, stamp)]

    # -- events ----------------------------------------------------------------------------------

    @staticmethod
    def _event(msg, log_ns: int) -> list[tuple[str, object]]:
        log = Log(level=_LOG_LEVEL.get(int(msg.level), Log.INFO), message=msg.text,
                  name=msg.source or msg.header.source)
        log.timestamp.FromNanoseconds(int(msg.header.stamp_ns or log_ns))
        return [(LOG_TOPIC, log)]


def add_foxglove_channels(path, out_path, *, room_m=None, trail: int = 60) -> dict:
    """Copy a recording to ``out_path`` with the Foxglove channels added (what the recorder writes live
    with ``[recorder] foxglove = true``): every original message with its exact bytes and log time,
    the metadata and attachments, and the derived messages after their source message. A recording
    that already has them is copied as it is (no second set). Returns counts."""
    from lps.recording.meta import read_embedded
    from lps.recording.reader import RecordReader
    from lps.recording.writer import McapRecorder

    emb = read_embedded(path)
    reader = RecordReader(path)
    has_foxglove = any(r.topic.startswith(FOXGLOVE_PREFIX) for r in reader.records())
    deriver = None if has_foxglove else FoxgloveDeriver(room_m=room_m, trail=trail)
    copied = derived = 0
    atts = [(n, emb.media_types.get(n, "application/octet-stream"), d) for n, d in emb.attachments.items()]
    with McapRecorder(path=out_path, metadata=emb.metadata, attachments=atts) as w:
        for rec in reader.records():
            w.write(rec.topic, rec.type_name, rec.payload, rec.log_time_ns, rec.publish_time_ns)
            copied += 1
            if deriver is not None and not rec.topic.startswith(FOXGLOVE_PREFIX):
                for topic, m in deriver.derive(rec.topic, rec.decode(), rec.log_time_ns):
                    w.write_message(topic, m, rec.log_time_ns, rec.log_time_ns)
                    derived += 1
    return {"copied": copied, "derived": derived, "truncated_input": reader.truncated}

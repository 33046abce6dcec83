"""Coverage of a cell: the maximum receiver height at which enough beacons are received (Fig. 4.6).

A level receiver (``R = Rz(yaw)``) at floor point (x, y) and height z receives beacon i when

1. it is inside the LED's beam cone: the angle between the LED's axis (straight down) and the
   LED -> receiver direction is at most ``beam_angle_deg / 2``; and
2. the beacon's spot lets the image point be estimated, by ``criterion``:

   * ``"all_quadrants"`` (default): the spot lights all four quadrants
     (``geometry.lights_all_quadrants`` of the spot centre ``s`` that the simulator's forward
     model ``geometry.spot_centre_from_image_point`` gives for the ideal image point). With
     ``delta = 0`` and ``c = 0`` that is ``h_ap tan(theta_x), h_ap tan(theta_y) < lam l / 2``
     per axis: a 7.8 mm aperture tolerates offsets up to 3.9 mm (56 deg at h_ap = 2.6 mm), a
     2.75 mm one up to 1.375 mm (28 deg).
   * ``"inside_disc"``: also every ray through the aperture lands on the photodiode (the thesis'
     restrictive case, Fig. 4.6.b; only possible for ``l < r sqrt(2)``).
   * ``"centre_ray"``: only the ray through the aperture centre must land on the photodiode,
     ``|s| < r`` (the thesis' general case, Fig. 4.6.a).
   * ``"linear"``: the spot centre is inside the linear model's region (Eq. 4.23,
     ``geometry.linear_half_width_mm``).

   ``"all_quadrants"`` and ``"linear"`` are ``geometry.in_field_of_view`` ("nonlinear" / "linear"), the
   gate the estimator (``lps.image_points``) and the simulator's truth (``lps.world``) use.

Moving the receiver up shrinks ``bz - z``, so the incidence angles grow and the spots move out
from the photodiode centre: that, not the beam, is what limits the height for the Table 3.1 cell
(the 150 deg beam accepts 75 deg, more than either aperture). The maximum height is the largest
height of ``z_grid_m`` at which at least ``n_required`` beacons are received.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lps.constants import IR_LED_BEAM_ANGLE_DEG
from lps.conventions import rot_z
from lps.errors import ConfigError
from lps.qada.geometry import Intrinsics, in_field_of_view, spot_centre_from_image_point, spot_inside_disc

__all__ = ["CRITERIA", "CoverageMap", "coverage_map_png", "max_receiver_height", "received"]

CRITERIA = ("all_quadrants", "inside_disc", "centre_ray", "linear")


@dataclass
class CoverageMap:
    """xy_m (M, 2) floor points; max_height_m (M,): highest receiver height received (0.0 where
    ``covered`` is False); covered (M,) bool: received at some height of the grid."""

    xy_m: np.ndarray
    max_height_m: np.ndarray
    covered: np.ndarray

    def mean_height_m(self) -> float:
        """Mean maximum height over the floor, counting uncovered points as 0 m."""
        return float(np.where(self.covered, self.max_height_m, 0.0).mean())


def received(beacons_m, positions_m, intr: Intrinsics, beam_angle_deg: float = IR_LED_BEAM_ANGLE_DEG,
             criterion: str = "all_quadrants", yaw_rad: float = 0.0) -> np.ndarray:
    """(P, N) bool: beacon n is received by a level receiver at position p (see module notes)."""
    if criterion not in CRITERIA:
        raise ConfigError("coverage.criterion", f"must be one of {', '.join(CRITERIA)}, got {criterion!r}")
    if not 0.0 < beam_angle_deg < 360.0:
        raise ConfigError("coverage.beam_angle_deg", f"must be in (0, 360), got {beam_angle_deg!r}")
    b = np.atleast_2d(np.asarray(beacons_m, dtype=float))
    t = np.atleast_2d(np.asarray(positions_m, dtype=float))
    d = b[None, :, :] - t[:, None, :]                       # receiver -> beacon, world
    q = d @ rot_z(yaw_rad)                                  # receiver frame, as lps.conventions
    above = q[..., 2] > 0.0
    zq = np.where(above, q[..., 2], 1.0)
    u = -intr.h_ap_mm * q[..., :2] / zq[..., None]          # lps.conventions.project
    in_beam = d[..., 2] >= np.linalg.norm(d, axis=-1) * math.cos(math.radians(beam_angle_deg / 2.0))
    s = spot_centre_from_image_point(u.reshape(-1, 2), intr)
    if criterion == "centre_ray":
        ok = np.einsum("ni,ni->n", s, s) < intr.radius_mm**2
    else:
        ok = in_field_of_view(s, intr, "linear" if criterion == "linear" else "nonlinear")
        if criterion == "inside_disc":
            ok &= spot_inside_disc(s, intr.side_mm, intr.radius_mm, intr.delta_rad)
    return above & in_beam & ok.reshape(above.shape)


def max_receiver_height(beacons_m, xy_m, intr: Intrinsics, beam_angle_deg: float = IR_LED_BEAM_ANGLE_DEG,
                        n_required: int = 4, z_grid_m=None, criterion: str = "all_quadrants",
                        yaw_rad: float = 0.0) -> CoverageMap:
    """Maximum height of a level receiver over each floor point at which >= n_required beacons are
    received (Fig. 4.6).

    Parameters
    ----------
    beacons_m : (N, 3) beacon positions.
    xy_m : (M, 2) floor points.
    intr : receiver intrinsics (h_ap, aperture side, ...).
    beam_angle_deg : full beam angle of the LEDs (150 deg for the IR LEDs).
    n_required : beacons needed (4 in Fig. 4.6).
    z_grid_m : heights to test; default every 1 cm from 0 to below the lowest beacon.
    criterion, yaw_rad : see the module notes.

    Examples
    --------
    >>> from lps.constants import TABLE_3_1_BEACONS_M
    >>> cov = max_receiver_height(TABLE_3_1_BEACONS_M, [[1.0, 1.0]], Intrinsics(side_mm=7.8))
    >>> round(float(cov.max_height_m[0]), 2)
    3.17
    """
    b = np.atleast_2d(np.asarray(beacons_m, dtype=float))
    xy = np.atleast_2d(np.asarray(xy_m, dtype=float))
    if b.ndim != 2 or b.shape[1] != 3 or xy.shape[1] != 2:
        raise ConfigError("coverage", f"beacons_m must be (N, 3) and xy_m (M, 2), got {b.shape}, {xy.shape}")
    if not 1 <= int(n_required) <= b.shape[0]:
        raise ConfigError("coverage.n_required", f"must be in 1..{b.shape[0]}, got {n_required!r}")
    if z_grid_m is None:
        z_grid_m = np.arange(0.0, b[:, 2].min() - 1e-9, 0.01)
    z = np.asarray(z_grid_m, dtype=float).ravel()
    if z.size == 0:
        raise ConfigError("coverage.z_grid_m", "is empty")
    M, Z = xy.shape[0], z.size
    pos = np.concatenate([np.repeat(xy, Z, axis=0), np.tile(z, M)[:, None]], axis=1)
    n_rx = received(b, pos, intr, beam_angle_deg, criterion, yaw_rad).sum(axis=1).reshape(M, Z)
    ok = n_rx >= int(n_required)
    covered = ok.any(axis=1)
    best = np.where(ok, z[None, :], -np.inf).max(axis=1)
    return CoverageMap(xy_m=xy, max_height_m=np.where(covered, best, 0.0), covered=covered)


def coverage_map_png(path, beacons_m, intr: Intrinsics, x_range_m=(0.0, 2.0), y_range_m=(0.0, 2.0),
                     step_m: float = 0.05, title: str | None = None, **kwargs) -> CoverageMap:
    """Write the Fig. 4.6 map (maximum height over the floor) as a PNG; returns the map.

    ``kwargs`` go to ``max_receiver_height``. Needs matplotlib (Agg backend, no display).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    xs = np.arange(x_range_m[0], x_range_m[1] + step_m / 2, step_m)
    ys = np.arange(y_range_m[0], y_range_m[1] + step_m / 2, step_m)
    X, Y = np.meshgrid(xs, ys)
    cov = max_receiver_height(beacons_m, np.stack([X.ravel(), Y.ravel()], axis=1), intr, **kwargs)
    H = np.ma.masked_array(cov.max_height_m.reshape(X.shape), mask=~cov.covered.reshape(X.shape))
    b = np.atleast_2d(np.asarray(beacons_m, dtype=float))
    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    im = ax.pcolormesh(X, Y, H, shading="nearest", cmap="viridis")
    fig.colorbar(im, ax=ax, label="maximum receiver height (m)")
    ax.plot(b[:, 0], b[:, 1], "kx", markersize=10, mew=2)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal")
    ax.set_title(title or f"l = {intr.side_mm:g} mm, h_ap = {intr.h_ap_mm:g} mm")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return cov

"""PnP solvers from OpenCV (thesis §4.3.2): EPnP, IPPE (both planar solutions) and SQPnP.

OpenCV's camera model is ``x_c = R_cv b + t_cv`` and ``u = f X_c / Z_c``; ours (lps.conventions) is
``q = R.T (b - t)`` and ``p = -f X / Z``: the QADA image is inverted. So the points are negated before
OpenCV sees them (REFERENCES §5: fed raw, the position is right but the rotation is off by Rz(pi)),
``K = [[f, 0, 0], [0, f, 0], [0, 0, 1]]`` with f = h_ap in mm (image points stay in mm), and the answer is
mapped back with ``R = R_cv.T``, ``t = -R_cv.T t_cv``. Flags are used by their symbolic names only (their
integer values differ between OpenCV 4 and 5).

Two OpenCV behaviours found by the noise-free round-trip tests (tests/test_pose_roundtrip.py):

* IPPE is given the beacons in their own plane's frame (centroid origin, plane normal as z): fed world
  points on a plane z = 2.5 m, OpenCV's IPPE returned poses metres off for about a third of random
  noise-free layouts; in the plane frame it is exact.
* OpenCV's EPnP is not exact for coplanar points (no planar variant: the control-point basis is
  degenerate) nor for exactly 4 non-coplanar points (it solves only kernel dimensions 1-3). Raw EPnP is
  exact for N >= 5 non-coplanar points. :func:`solve_epnp` therefore polishes by default with
  ``cv2.solvePnPRefineLM`` (the EPnP paper and thesis §4.3.2 follow EPnP with a Gauss-Newton
  refinement); ``refine=False`` gives the raw OpenCV answer (reported separately in
  docs/pose_efficiency.md).

Point counts: OpenCV's EPnP and IPPE need at least 4 points (IPPE also needs them coplanar); SQPnP works
from 3. The callers (:func:`lps.pose.solve`) answer ``no_fix`` with that reason rather than switch method.
"""

from __future__ import annotations

import cv2
import numpy as np

from lps.errors import LpsError
from lps.pose._result import PoseCandidate, candidate

__all__ = ["MIN_POINTS", "solve_epnp", "solve_ippe", "solve_sqpnp"]

MIN_POINTS = {"epnp": 4, "ippe": 4, "sqpnp": 3}


def _camera_matrix(h_ap_mm: float) -> np.ndarray:
    return np.array([[h_ap_mm, 0.0, 0.0], [0.0, h_ap_mm, 0.0], [0.0, 0.0, 1.0]])


def _cv_error(name, exc):
    return LpsError(f"{name}: OpenCV could not solve: {str(exc).strip().splitlines()[-1]}")


def _generic(beacons_m, image_points_mm, h_ap_mm, flag, name, frame=None, refine=False):
    """Run ``solvePnPGeneric``; ``frame = (origin, B)`` gives the object points as ``(b - origin) @ B``."""
    b = np.asarray(beacons_m, float)
    origin, B = (np.zeros(3), np.eye(3)) if frame is None else frame
    obj = np.ascontiguousarray(((b - origin) @ B).reshape(-1, 1, 3))
    img = np.ascontiguousarray(-np.asarray(image_points_mm, float).reshape(-1, 1, 2))
    K = _camera_matrix(h_ap_mm)
    try:
        n, rvecs, tvecs, _ = cv2.solvePnPGeneric(obj, img, K, None, flags=flag)
        if refine:
            crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-15)
            pairs = [cv2.solvePnPRefineLM(obj, img, K, None, np.array(rv, float), np.array(tv, float), crit)
                     for rv, tv in zip(rvecs[:n], tvecs[:n])]
            rvecs, tvecs = [p[0] for p in pairs], [p[1] for p in pairs]
    except cv2.error as exc:  # OpenCV refuses degenerate input with an exception
        raise _cv_error(name, exc) from exc
    out = []
    for rv, tv in zip(rvecs[:n], tvecs[:n]):
        Rcv, _ = cv2.Rodrigues(np.asarray(rv, float))
        # q = Rcv (b - origin) @ B + tv  =>  world-from-receiver R = B Rcv.T, t = origin - R tv
        R = B @ Rcv.T
        t = origin - R @ np.asarray(tv, float).reshape(3)
        if np.all(np.isfinite(R)) and np.all(np.isfinite(t)):
            out.append(candidate(beacons_m, image_points_mm, t, R, h_ap_mm, name))
    if not out:
        raise LpsError(f"{name}: OpenCV returned no solution")
    return sorted(out, key=lambda c: c.residual_rms_mm)


def solve_ippe(beacons_m, image_points_mm, h_ap_mm) -> list[PoseCandidate]:
    """Both IPPE solutions (the planar two-fold ambiguity), best reprojection first. N >= 4, coplanar."""
    b = np.asarray(beacons_m, float)
    origin = b.mean(axis=0)
    _, _, Vt = np.linalg.svd(b - origin)
    B = Vt.T.copy()  # columns: in-plane axes, then the normal
    if np.linalg.det(B) < 0:
        B[:, 2] = -B[:, 2]
    # OpenCV's IPPE needs exactly coplanar points: solve on the best-fit plane, score on the real beacons.
    flat = origin + ((b - origin) @ B[:, :2]) @ B[:, :2].T
    cands = _generic(flat, image_points_mm, h_ap_mm, cv2.SOLVEPNP_IPPE, "ippe", frame=(origin, B))
    return sorted((candidate(b, image_points_mm, c.position_m, c.R, h_ap_mm, "ippe") for c in cands),
                  key=lambda c: c.residual_rms_mm)


def solve_epnp(beacons_m, image_points_mm, h_ap_mm, refine: bool = True) -> list[PoseCandidate]:
    """EPnP (Lepetit et al. 2009) via OpenCV, N >= 4; polished by ``solvePnPRefineLM`` unless ``refine=False``."""
    return _generic(beacons_m, image_points_mm, h_ap_mm, cv2.SOLVEPNP_EPNP, "epnp", refine=refine)


def solve_sqpnp(beacons_m, image_points_mm, h_ap_mm) -> list[PoseCandidate]:
    """SQPnP (Terzakis & Lourakis 2020) via OpenCV; N >= 3."""
    return _generic(beacons_m, image_points_mm, h_ap_mm, cv2.SOLVEPNP_SQPNP, "sqpnp")

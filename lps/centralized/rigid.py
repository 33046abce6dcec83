"""The target's pose from its LEDs' positions: rigid-body alignment (thesis §5.1-5.2).

"Once the 3D coordinates are estimated, the rotation angles (α, β, γ) can be estimated by knowing the geometry of
the beacons on the mobile robot/drone. Note that at least 3 beacons are needed": with the LEDs' body-frame layout
``p_i`` and their estimated world positions ``b_i``, find ``R, t`` minimising ``Σ w_i |R p_i + t - b_i|²`` —
Kabsch/Umeyama, solved by ``scipy.spatial.transform.Rotation.align_vectors`` on the centred point sets.

* 3 or more non-collinear LEDs: the full pose (x, y, z, α, β, γ).
* 2 LEDs: position and heading (x, y, z, γ) of a target that stays level (α = β = 0, a robot on the floor).
* 1 LED: the position (x, y, z) of a level target with known heading (γ = 0): ``t = b_1 - p_1``.

``R`` maps body to world (the same ``Rz(γ) Ry(β) Rx(α)`` convention as receivers, :mod:`lps.conventions`).

Examples
--------
>>> import numpy as np
>>> from lps.conventions import rotation_from_euler
>>> body = np.array([[0.05, 0.05, 0], [-0.05, 0.05, 0], [-0.05, -0.05, 0], [0.05, -0.05, 0]])
>>> R = rotation_from_euler(0.1, -0.2, 1.0)
>>> pose = align(body, body @ R.T + [1.0, 2.0, 0.5])
>>> pose.status, np.round(pose.rotation_rad, 9).tolist(), np.round(pose.position_m, 9).tolist()
('ok', [0.1, -0.2, 1.0], [1.0, 2.0, 0.5])
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from lps.conventions import euler_from_rotation, rot_z

__all__ = ["TargetPose", "align"]


@dataclass
class TargetPose:
    """``status`` "ok" or "no_fix" (``reason``); ``dof`` the degrees of freedom estimated (3, 4 or 6)."""

    status: str
    position_m: np.ndarray | None = None
    R: np.ndarray | None = None
    rms_m: float = 0.0
    dof: int = 0
    reason: str = ""

    @property
    def rotation_rad(self) -> np.ndarray | None:
        return None if self.R is None else euler_from_rotation(self.R)


def align(body_m, world_m, weights=None, collinear_tol_m: float = 1e-4) -> TargetPose:
    """Rigid transform body → world from matched LED positions (module docstring).

    Parameters
    ----------
    body_m, world_m : (N, 3) the layout and the estimates of the same LEDs.
    weights : (N,) optional weights (e.g. inverse variances).
    collinear_tol_m : below this spread off the LEDs' best line, 3+ LEDs are treated as collinear (no roll).
    """
    P = np.asarray(body_m, dtype=float).reshape(-1, 3)
    B = np.asarray(world_m, dtype=float).reshape(-1, 3)
    if P.shape != B.shape:
        return TargetPose("invalid", reason=f"layout has {P.shape[0]} LEDs, estimates {B.shape[0]}")
    N = P.shape[0]
    if N == 0:
        return TargetPose("no_fix", reason="no LED position")
    if not (np.all(np.isfinite(P)) and np.all(np.isfinite(B))):
        return TargetPose("invalid", reason="non-finite LED positions")
    w = np.ones(N) if weights is None else np.asarray(weights, dtype=float).reshape(N)
    w = w / w.sum()
    if N == 1:
        t = B[0] - P[0]
        return TargetPose("ok", t, np.eye(3), 0.0, 3)
    pc = w @ P
    bc = w @ B
    P0, B0 = P - pc, B - bc
    spread = np.linalg.svd(P0 * np.sqrt(w)[:, None], compute_uv=False)
    if N == 2 or spread[1] < collinear_tol_m:
        # heading only: rotate the horizontal projection of the layout onto the estimate's (alpha = beta = 0)
        a = np.arctan2(B0[:, 1], B0[:, 0])
        c = np.arctan2(P0[:, 1], P0[:, 0])
        r = np.hypot(P0[:, 0], P0[:, 1]) * np.hypot(B0[:, 0], B0[:, 1]) * w
        if r.sum() <= 0:
            return TargetPose("no_fix", reason="LEDs are vertical above each other: heading undetermined")
        gamma = float(np.arctan2(np.sum(r * np.sin(a - c)), np.sum(r * np.cos(a - c))))
        R = rot_z(gamma)
        t = bc - R @ pc
        rms = float(np.sqrt(np.sum(w * np.sum((P @ R.T + t - B) ** 2, axis=1))))
        return TargetPose("ok", t, R, rms, 4)
    rot, _ = Rotation.align_vectors(B0, P0, weights=w)
    R = rot.as_matrix()
    t = bc - R @ pc
    rms = float(np.sqrt(np.sum(w * np.sum((P @ R.T + t - B) ** 2, axis=1))))
    return TargetPose("ok", t, R, rms, 6)

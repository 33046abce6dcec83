"""Cramér-Rao bound of the receiver pose from image points (REFERENCES §4).

The measurement model is the pin-hole projection of :mod:`lps.conventions`,
``p_i = -h_ap * (X_i / Z_i, Y_i / Z_i)`` with ``(X, Y, Z)_i = R.T @ (b_i - t)`` (thesis §4.3.2), and
Gaussian image noise with covariance ``Sigma_i`` (2 x 2, mm^2) per beacon. The Fisher information over
the pose ``theta = (x, y, z, alpha, beta, gamma)`` [m, rad] is

    J = sum_i G_i.T @ inv(Sigma_i) @ G_i,    G_i = d p_i / d theta  (2 x 6),

and the bound is ``inv(J)``. The same Jacobian gives the covariance of the maximum-likelihood estimate
(:mod:`lps.pose.ml`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from lps.conventions import euler_from_rotation, rot_x, rot_y, rot_z
from lps.errors import ConfigError, LpsError

__all__ = ["fisher_information", "image_jacobian", "information_matrices", "pose_crb"]

POSE_PARAMETERS = ("x_m", "y_m", "z_m", "alpha_rad", "beta_rad", "gamma_rad")


def _drot(a: float, axis: str) -> np.ndarray:
    """Derivative of the elementary rotation about ``axis`` with respect to its angle."""
    c, s = np.cos(a), np.sin(a)
    if axis == "x":
        return np.array([[0.0, 0.0, 0.0], [0.0, -s, -c], [0.0, c, -s]])
    if axis == "y":
        return np.array([[-s, 0.0, c], [0.0, 0.0, 0.0], [-c, 0.0, -s]])
    return np.array([[-s, -c, 0.0], [c, -s, 0.0], [0.0, 0.0, 0.0]])


def image_jacobian(beacons_m, position_m, R, h_ap_mm: float) -> np.ndarray:
    """Jacobian ``d p_i / d (x, y, z, alpha, beta, gamma)`` of every image point, shape (N, 2, 6).

    Rows are in mm, columns per metre (position) and per radian (Euler angles of
    ``R = Rz(gamma) Ry(beta) Rx(alpha)``).

    Examples
    --------
    >>> import numpy as np
    >>> G = image_jacobian([[0.0, 0.0, 2.0]], [0, 0, 0], np.eye(3), 2.6)
    >>> np.round(G[0, :, :3], 3).tolist()  # moving right moves the image of an overhead beacon right
    [[1.3, 0.0, 0.0], [0.0, 1.3, 0.0]]
    """
    b = np.atleast_2d(np.asarray(beacons_m, dtype=float))
    t = np.asarray(position_m, dtype=float)
    a, be, g = euler_from_rotation(R)
    Rx, Ry, Rz = rot_x(a), rot_y(be), rot_z(g)
    Rm = Rz @ Ry @ Rx
    dRs = (Rz @ Ry @ _drot(a, "x"), Rz @ _drot(be, "y") @ Rx, _drot(g, "z") @ Ry @ Rx)
    d = b - t
    q = d @ Rm  # rows R.T @ (b - t)
    X, Y, Z = q[:, 0], q[:, 1], q[:, 2]
    # d p / d q = -f / Z * [[1, 0, -X/Z], [0, 1, -Y/Z]]
    dp_dq = np.zeros((b.shape[0], 2, 3))
    dp_dq[:, 0, 0] = 1.0
    dp_dq[:, 1, 1] = 1.0
    dp_dq[:, 0, 2] = -X / Z
    dp_dq[:, 1, 2] = -Y / Z
    dp_dq *= (-h_ap_mm / Z)[:, None, None]
    dq = np.zeros((b.shape[0], 3, 6))
    dq[:, :, :3] = -Rm.T[None, :, :]
    for k, dR in enumerate(dRs):
        dq[:, :, 3 + k] = d @ dR  # rows dR.T @ (b - t)
    return dp_dq @ dq


def _elementary(a: np.ndarray, axis: str, derivative: bool = False) -> np.ndarray:
    """Elementary rotations (or their derivatives, :func:`_drot`) about ``axis`` for angles (F,), (F, 3, 3)."""
    c, s = np.cos(a), np.sin(a)
    M = np.zeros(a.shape + (3, 3))
    k = "xyz".index(axis)
    i, j = [m for m in range(3) if m != k]
    if derivative:
        c, s = -s, c
    else:
        M[..., k, k] = 1.0
    sgn = -1.0 if axis != "y" else 1.0   # Ry has +sin above the diagonal
    M[..., i, i], M[..., j, j] = c, c
    M[..., i, j], M[..., j, i] = sgn * s, -sgn * s
    return M


def image_jacobians(beacons_m, position_m, R, h_ap_mm: float) -> np.ndarray:
    """:func:`image_jacobian` for a stack of poses: beacons (N, 3) or (F, N, 3), positions (F, 3), rotations
    (F, 3, 3); returns (F, N, 2, 6). The same arithmetic vectorised over frames (equal to ~1e-15)."""
    t = np.asarray(position_m, dtype=float).reshape(-1, 3)
    F = t.shape[0]
    Rin = np.asarray(R, dtype=float).reshape(F, 3, 3)
    b = np.broadcast_to(np.asarray(beacons_m, dtype=float), (F,) + np.shape(beacons_m)[-2:])
    e = np.array([euler_from_rotation(r) for r in Rin]).reshape(F, 3)
    Rx, Ry, Rz = _elementary(e[:, 0], "x"), _elementary(e[:, 1], "y"), _elementary(e[:, 2], "z")
    Rm = Rz @ Ry @ Rx
    dRs = (Rz @ Ry @ _elementary(e[:, 0], "x", True), Rz @ _elementary(e[:, 1], "y", True) @ Rx,
           _elementary(e[:, 2], "z", True) @ Ry @ Rx)
    d = b - t[:, None, :]
    q = d @ Rm
    X, Y, Z = q[..., 0], q[..., 1], q[..., 2]
    n = b.shape[1]
    dp_dq = np.zeros((F, n, 2, 3))
    dp_dq[..., 0, 0] = 1.0
    dp_dq[..., 1, 1] = 1.0
    dp_dq[..., 0, 2] = -X / Z
    dp_dq[..., 1, 2] = -Y / Z
    dp_dq *= (-h_ap_mm / Z)[..., None, None]
    dq = np.zeros((F, n, 3, 6))
    dq[..., :3] = -np.swapaxes(Rm, 1, 2)[:, None]
    for k, dR in enumerate(dRs):
        dq[..., 3 + k] = d @ dR
    return dp_dq @ dq


def invert_free_batch(J: np.ndarray, fixed: Sequence[int] = ()) -> list:
    """:func:`invert_free` for a stack (F, 6, 6): a list of (6, 6) covariances, None where unobservable."""
    free = [k for k in range(J.shape[-1]) if k not in set(fixed)]
    Jf = J[:, free][:, :, free]
    d = np.sqrt(np.clip(np.einsum("fii->fi", Jf), 0.0, None))
    ok = np.all(d > 0, axis=1)
    ds = np.where(ok[:, None], d, 1.0)
    Jn = Jf / (ds[:, :, None] * ds[:, None, :])
    ok &= np.all(np.isfinite(Jn), axis=(1, 2))
    Jn[~ok] = np.eye(len(free))
    ok &= np.linalg.cond(Jn) <= 1e12
    Jn[~ok] = np.eye(len(free))
    Cf = np.linalg.inv(Jn) / (ds[:, :, None] * ds[:, None, :])
    out = []
    for f in range(J.shape[0]):
        if not ok[f]:
            out.append(None)
            continue
        C = np.zeros(J.shape[1:])
        C[np.ix_(free, free)] = 0.5 * (Cf[f] + Cf[f].T)
        out.append(C)
    return out


def information_matrices(sigma_mm, n: int) -> np.ndarray:
    """Inverse image-noise covariances (n, 2, 2) [1/mm^2] from a scalar sigma, one per point, or (n, 2, 2).

    Raises :class:`lps.errors.ConfigError` (key ``sigma_mm``) for a wrong shape, a non-finite value or a
    covariance that is not positive definite.
    """
    from lps.pose import memo

    s = np.asarray(sigma_mm, dtype=float)
    if memo.active():   # the methods of one frame ask for the same matrices (read-only when shared)
        return memo.cached("information", _information_matrices, s, int(n))
    return _information_matrices(s, n)


def _information_matrices(s: np.ndarray, n: int) -> np.ndarray:
    if not np.all(np.isfinite(s)):
        raise ConfigError("sigma_mm", "must be finite")
    if s.ndim == 0 or s.shape == (n,):
        if np.any(s <= 0):
            raise ConfigError("sigma_mm", "standard deviations must be > 0")
        var = np.broadcast_to(s**2, (n,))
        return _frozen(np.eye(2)[None, :, :] / var[:, None, None])
    if s.shape == (n, 2, 2):
        # written out for 2 x 2 (the same tests as allclose / eigvalsh / inv, without their overhead per frame)
        a, b_, c_, d = s[:, 0, 0], s[:, 0, 1], s[:, 1, 0], s[:, 1, 1]
        if not np.all(np.abs(b_ - c_) <= 1e-9 * np.abs(c_)):
            raise ConfigError("sigma_mm", "2x2 covariances must be symmetric")
        det = a * d - c_ * c_                            # eigvalsh reads the lower triangle
        if not np.all((a > 0) & (d > 0) & (det > 0)):
            raise ConfigError("sigma_mm", "2x2 covariances must be positive definite")
        det = a * d - b_ * c_
        out = np.empty_like(s)
        out[:, 0, 0], out[:, 0, 1], out[:, 1, 0], out[:, 1, 1] = d / det, -b_ / det, -c_ / det, a / det
        return _frozen(out)
    raise ConfigError("sigma_mm", f"expected a scalar, ({n},) or ({n}, 2, 2); got shape {s.shape}")


def _frozen(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


def fisher_information(beacons_m, position_m, R, h_ap_mm: float, sigma_mm) -> np.ndarray:
    """Fisher information (6, 6) of (x, y, z, alpha, beta, gamma) [m, rad] for image noise ``sigma_mm``."""
    G = image_jacobian(beacons_m, position_m, R, h_ap_mm)
    W = information_matrices(sigma_mm, G.shape[0])
    return np.einsum("nai,nab,nbj->ij", G, W, G)


def invert_free(J: np.ndarray, fixed: Sequence[int] = ()) -> np.ndarray:
    """Inverse of the information over the free parameters, embedded in (6, 6) with zeros where fixed.

    Raises :class:`lps.errors.LpsError` when the free block is singular (an unobservable pose).
    """
    free = [k for k in range(J.shape[0]) if k not in set(fixed)]
    Jf = J[np.ix_(free, free)]
    # symmetric scaling keeps the condition test meaningful across m / rad units
    d = np.sqrt(np.clip(np.diag(Jf), 0.0, None))
    if np.any(d <= 0):
        raise LpsError("pose is unobservable: a free parameter has zero Fisher information")
    Jn = Jf / np.outer(d, d)
    if np.linalg.cond(Jn) > 1e12:
        raise LpsError("pose is unobservable: the Fisher information is singular")
    Cf = np.linalg.inv(Jn) / np.outer(d, d)
    C = np.zeros_like(J)
    C[np.ix_(free, free)] = 0.5 * (Cf + Cf.T)
    return C


def pose_crb(beacons_m, position_m, R, h_ap_mm: float, sigma_mm, known_rotation: bool = False,
             fixed: Sequence[int] = ()) -> np.ndarray:
    """Cramér-Rao bound (6, 6) on (x, y, z, alpha, beta, gamma) [m, rad] from image points.

    Parameters
    ----------
    beacons_m : (N, 3) beacon positions seen by the receiver.
    position_m, R : the true pose (aperture centre; receiver-to-world rotation).
    h_ap_mm : aperture height (focal length) in mm.
    sigma_mm : image noise: a scalar, one standard deviation per point (N,), or (N, 2, 2) covariances (mm²).
    known_rotation : if True, the rotation is known: the bound on the position is ``inv(J_tt)`` and the
        rotation rows/columns are zero.
    fixed : further parameter indices (0..5) treated as known (e.g. ``(3, 4)`` for a level receiver,
        ``(2,)`` for a known height); their rows and columns are zero.

    Examples
    --------
    The REFERENCES §4 case (16.0 mm; per axis 11.2, 11.0, 2.9 mm): four LEDs at the corners of a 1 m
    square 2.5 m above a level receiver at (0.10, 0.35) m from the square's centre, sigma = 1 um,
    f = 2.6 mm (the layout is not stated there; this one reproduces all three figures):

    >>> import numpy as np
    >>> b = [[0.5, 0.5, 2.5], [-0.5, 0.5, 2.5], [-0.5, -0.5, 2.5], [0.5, -0.5, 2.5]]
    >>> C = pose_crb(b, [0.10, 0.35, 0.0], np.eye(3), 2.6, 1e-3)
    >>> round(float(np.sqrt(np.trace(C[:3, :3]))) * 1e3, 1)  # mm RMS
    16.0
    """
    fx = set(int(k) for k in fixed)
    if known_rotation:
        fx |= {3, 4, 5}
    J = fisher_information(beacons_m, position_m, R, h_ap_mm, sigma_mm)
    return invert_free(J, sorted(fx))

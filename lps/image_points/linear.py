"""Linear image points from the ratios (thesis section 4.2.2, Eqs. 4.23-4.39).

For an aperture with ``l <= r / sqrt(2)`` the lit areas stay on the photodiode and the spot centre
is linear in the ratios, ``s = -(l/2) cos(delta) p`` (Eq. 4.23; see ``lps.qada.geometry`` for the
exact ``cos(delta)`` of a rotated spot), and the image point follows from Eq. 4.39,
``u = A s + c``. The whole map ``p -> u`` is affine, so the covariance is propagated exactly by
its matrix.
"""

from __future__ import annotations

import numpy as np

from lps.errors import LpsError
from lps.qada.geometry import Intrinsics, linear_gain_mm, mixing_matrix

__all__ = ["linear_image_points", "linear_matrix", "linear_spot_centres"]


def linear_matrix(intr: Intrinsics) -> np.ndarray:
    """``du/dp = -(l/2) cos(delta) * lam * [[1, delta], [-delta, 1]]`` (Eq. 4.39)."""
    return -linear_gain_mm(intr.side_mm, intr.delta_rad) * mixing_matrix(intr)


def linear_spot_centres(p, intr: Intrinsics) -> np.ndarray:
    """Spot centres ``s = -(l/2) cos(delta) p`` (N, 2) mm (Eq. 4.23)."""
    return -linear_gain_mm(intr.side_mm, intr.delta_rad) * _as_p(p)


def _as_p(p) -> np.ndarray:
    p = np.asarray(p, dtype=float)
    if p.ndim == 1 and p.shape[0] == 2:
        p = p[None, :]
    if p.ndim != 2 or p.shape[1] != 2:
        raise LpsError(f"image points: expected ratios of shape (N, 2), got {p.shape}")
    return p


def linear_image_points(p, intr: Intrinsics, cov_p=None) -> tuple[np.ndarray, np.ndarray]:
    """Image points ``u`` (N, 2) mm and covariances (N, 2, 2) mm^2 from ratios ``p`` (Eq. 4.39).

    ``cov_u = M cov_p M^T`` with ``M = linear_matrix(intr)``; zeros when ``cov_p`` is None.

    Examples
    --------
    >>> u, _ = linear_image_points([[0.2, -0.4]], Intrinsics())   # Eqs. 4.40-4.41: u = -11/8 p
    >>> np.allclose(u, [[-0.275, 0.55]])
    True
    """
    p = _as_p(p)
    M = linear_matrix(intr)
    u = p @ M.T + intr.centre_mm
    cov_u = np.zeros((p.shape[0], 2, 2))
    if cov_p is not None:
        cov_p = np.asarray(cov_p, dtype=float)
        if cov_p.shape != (p.shape[0], 2, 2):
            raise LpsError(f"linear_image_points: cov_p must be ({p.shape[0]}, 2, 2), got {cov_p.shape}")
        cov_u = M @ cov_p @ M.T
    return u, cov_u

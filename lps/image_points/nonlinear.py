"""Non-linear image points from the ratios (thesis section 4.2.1, Eqs. 4.12-4.18).

For an aperture larger than ``r / sqrt(2)`` (``l = 7.8 mm`` in the thesis) the spot leaves the
photodiode and the ratios are non-linear in the spot centre. The spot centre is found by
Gauss-Newton on the ratio tables of ``lps.qada.geometry`` (which store ``sign(p) sqrt(|p|)``,
Fig. 4.8.b), with the one-sided finite differences of Eqs. 4.13-4.16 (``n = 1 µm``), starting at
(0, 0), stopping when the update is below 1 µm or after 100 iterations, with every look-up
readdressed inside the table. The intrinsics are then applied to the spot centre exactly as in the
linear case (``image_point_from_spot_centre``, Eq. 4.39).
"""

from __future__ import annotations

import numpy as np

from lps.errors import LpsError
from lps.qada.geometry import (
    Intrinsics,
    RatioTables,
    image_point_from_spot_centre,
    mixing_matrix,
    ratio_tables,
    sign_sqrt,
)

__all__ = ["RatioTables", "nonlinear_image_points", "solve_spot_centres"]

TOL_MM = 0.001      # u of section 4.2.1: 1 µm
MAX_ITERATIONS = 100


def _solve2(J: np.ndarray, e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Row-wise ``J^-1 e`` for (N, 2, 2) / (N, 2), with a mask of the rows where J is singular.

    For a square J the Gauss-Newton update ``(J^T J)^-1 J^T e`` of Eq. 4.18 is ``J^-1 e``.
    """
    a, b, c, d = J[:, 0, 0], J[:, 0, 1], J[:, 1, 0], J[:, 1, 1]
    det = a * d - b * c
    scale = np.maximum(np.abs(J).reshape(-1, 4).max(axis=1) ** 2, 1e-300)
    ok = np.abs(det) > 1e-12 * scale
    inv_det = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    x = inv_det * (d * e[:, 0] - b * e[:, 1])
    y = inv_det * (-c * e[:, 0] + a * e[:, 1])
    return np.stack([x, y], axis=1), ok


def solve_spot_centres(p, tables: RatioTables, tol_mm: float = TOL_MM,
                       max_iterations: int = MAX_ITERATIONS,
                       max_halvings: int = 12, edge_tol_mm: float = 5 * TOL_MM,
                       polish_iterations: int = 3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Spot centres (N, 2) mm from ratios ``p`` (N, 2) by the Gauss-Newton of Eqs. 4.12-4.18.

    The update direction is Eq. 4.18 on the ``sign(p) sqrt(|p|)`` tables. The transform that
    gives the large aperture its slope at the centre (where ``p ~ s^1.5``) puts a square-root
    cusp wherever a ratio crosses zero with a non-zero slope, on which plain Newton steps bounce
    between ``+x`` and ``-x`` forever; so each update is halved until the residual norm of
    Eq. 4.17 decreases (a backtracking line search, at most ``max_halvings`` times). A row
    converges when its full Gauss-Newton update (the predicted distance to the solution) is
    below ``tol_mm``, or, for a solution within ``edge_tol_mm`` beyond the edge of the lit region
    (where iterates are readdressed), when the readdressed update is below ``tol_mm``. Returns ``(s_mm, converged (N,), iterations (N,))``; a row with a singular
    Jacobian, non-finite ratios or no convergence after ``max_iterations`` is not converged (its
    ``s`` is the last iterate, inside the table).
    """
    p = np.asarray(p, dtype=float)
    if p.ndim != 2 or p.shape[1] != 2:
        raise LpsError(f"solve_spot_centres: expected p of shape (N, 2), got {p.shape}")
    N = p.shape[0]
    finite = np.all(np.isfinite(p), axis=1)
    p = np.where(finite[:, None], p, 0.0)
    s = np.zeros((N, 2))
    iterations = np.zeros(N, dtype=int)
    converged = _gauss_newton(s, sign_sqrt(p), "g", np.flatnonzero(finite), tables, tol_mm, max_iterations,
                              max_halvings, edge_tol_mm, iterations)
    if polish_iterations > 0:
        # The cusp of the square-root transform where a ratio crosses zero limits the accuracy of
        # the table search to a few µm; a few Gauss-Newton steps on p itself (smooth there) from the
        # converged point remove it. Iterations counted separately (not part of Eq. 4.18).
        polish = np.zeros(N, dtype=int)
        _gauss_newton(s, p, "p", np.flatnonzero(converged), tables, 1e-3 * tol_mm, polish_iterations,
                      max_halvings, edge_tol_mm, polish)
    return s, converged, iterations


def _gauss_newton(s, target, quantity, active, tables, tol_mm, max_iterations, max_halvings, edge_tol_mm,
                  iterations) -> np.ndarray:
    """Gauss-Newton with backtracking on rows ``active`` of ``s`` (updated in place)."""
    converged = np.zeros(s.shape[0], dtype=bool)

    def value(x):
        return tables.lookup(x, quantity)

    for _ in range(max_iterations):
        if active.size == 0:
            break
        s_a = tables.readdress(s[active])
        g, J = tables.jacobian(s_a, quantity)
        e = target[active] - g                                  # Eq. 4.17
        step, ok = _solve2(J, e)                                # Eq. 4.18
        iterations[active] += 1
        # converged: the update is below tol; or, on the edge of the lit region (readdressed), the
        # readdressed update is below tol and the solution lies less than edge_tol beyond it
        size = np.hypot(*step.T)
        moved = np.hypot(*(tables.readdress(s_a + step) - s_a).T)
        done = ok & ((size < tol_mm) | ((moved < tol_mm) & (size < edge_tol_mm)))
        # backtracking: halve the update of the rows whose residual does not decrease
        e0 = np.einsum("ni,ni->n", e, e)
        alpha = np.ones(active.size)
        trial = tables.readdress(s_a + step)
        todo = np.flatnonzero(ok)
        for _h in range(max_halvings):
            if todo.size == 0:
                break
            r = target[active[todo]] - value(trial[todo])
            worse = np.einsum("ni,ni->n", r, r) > e0[todo]
            todo = todo[worse]
            alpha[todo] *= 0.5
            trial[todo] = tables.readdress(s_a[todo] + alpha[todo, None] * step[todo])
        if todo.size:      # no decrease found along the update: take it whole (plain Gauss-Newton)
            trial[todo] = tables.readdress(s_a[todo] + step[todo])
        s[active] = np.where(ok[:, None], trial, s_a)
        converged[active[done]] = True
        active = active[~done & ok]
    return converged


def nonlinear_image_points(p, intr: Intrinsics, tables: RatioTables | None = None, cov_p=None,
                           tol_mm: float = TOL_MM, max_iterations: int = MAX_ITERATIONS):
    """Image points from ratios with the non-linear estimator of section 4.2.1.

    Parameters
    ----------
    p : (N, 2) ratios ``(p_x, p_y)`` (Eqs. 4.3-4.4).
    intr : receiver intrinsics; the spot is solved on tables for ``(side, radius, delta)``.
    tables : ratio tables to use; by default the cached ``ratio_tables`` for ``intr``.
    cov_p : optional (N, 2, 2) covariance of ``p``.

    Returns
    -------
    u_mm : (N, 2) image points ``A s + c`` (Eq. 4.39 applied to the solved spot centre).
    cov_u : (N, 2, 2) ``A J_p^-1 cov_p J_p^-T A^T`` with ``J_p = dp/ds`` at the solution (zeros
        when ``cov_p`` is None or the row did not converge).
    converged : (N,) bool.
    iterations : (N,) int.

    Examples
    --------
    >>> import numpy as np
    >>> from lps.qada.geometry import Intrinsics, ratios
    >>> intr = Intrinsics(side_mm=7.8)
    >>> t = RatioTables(7.8, grid_mm=None)          # exact on-demand look-ups: no build time
    >>> u, _, ok, _ = nonlinear_image_points(ratios([[1.0, -2.0]], intr), intr, tables=t)
    >>> bool(ok[0]), bool(np.allclose(u, [[1.0, -2.0]], atol=5e-3))
    (True, True)
    """
    p = np.asarray(p, dtype=float)
    if p.ndim == 1 and p.shape[0] == 2:
        p = p[None, :]
    if p.ndim != 2 or p.shape[1] != 2:
        raise LpsError(f"nonlinear_image_points: expected p of shape (N, 2), got {p.shape}")
    if tables is None:
        tables = ratio_tables(intr.side_mm, intr.radius_mm, delta_rad=intr.delta_rad)
    elif (abs(tables.side_mm - intr.side_mm) > 1e-12 or abs(tables.radius_mm - intr.radius_mm) > 1e-12
          or abs(tables.delta_rad - intr.delta_rad) > 1e-12):
        raise LpsError("nonlinear_image_points: tables were built for another side/radius/delta than intr")
    s, converged, iterations = solve_spot_centres(p, tables, tol_mm, max_iterations)
    u = image_point_from_spot_centre(s, intr)
    cov_u = np.zeros((p.shape[0], 2, 2))
    if cov_p is not None:
        cov_p = np.asarray(cov_p, dtype=float)
        if cov_p.shape != (p.shape[0], 2, 2):
            raise LpsError(f"nonlinear_image_points: cov_p must be ({p.shape[0]}, 2, 2), got {cov_p.shape}")
        # dp/ds by the same one-sided differences on p itself: finite even at s = 0, where the
        # large aperture's p ~ s^1.5 makes the covariance large but not infinite at this step.
        _, Jp = tables.jacobian(s, quantity="p")
        a, b, c, d = Jp[:, 0, 0], Jp[:, 0, 1], Jp[:, 1, 0], Jp[:, 1, 1]
        det = a * d - b * c
        ok = converged & (np.abs(det) > 0.0)
        det = np.where(ok, det, 1.0)
        inv = np.stack([np.stack([d, -b], -1), np.stack([-c, a], -1)], -2) / det[:, None, None]
        M = mixing_matrix(intr) @ inv                      # du/dp
        cov = M @ cov_p @ np.swapaxes(M, 1, 2)
        cov_u[ok] = cov[ok]
        converged = converged & ok
    return u, cov_u, converged, iterations

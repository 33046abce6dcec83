"""Error floors that no image noise can lower: the pose error a beacon survey error causes on its own.

Thesis §4.3.2 (Fig. 4.31) moves one transmitter with Gaussian noise σ = 1 cm per axis and reports the
same IPPE errors as without it (x, y < 10 cm, z 3 cm, α, β < 1.5°, γ < 0.2° in 90 % of cases). If the
estimator uses the surveyed (nominal) position while the beacon sits elsewhere, the image points are
exact for the true layout and the pose that best fits them on the nominal layout is off by an amount
set by projective geometry alone. :func:`survey_error_floor` measures it: noise-free image points of the
true layout, solved on the perturbed one.

Examples
--------
>>> import numpy as np
>>> from lps.constants import TABLE_3_1_BEACONS_M
>>> p90 = survey_error_floor(TABLE_3_1_BEACONS_M, [(1.0, 1.0, 0.0)], [0.0], sigma_m=0.0, draws=2)["ippe"]
>>> bool(np.all(p90 < 1e-6))
True
"""

from __future__ import annotations

import numpy as np

from lps.conventions import euler_from_rotation, project, rotation_from_euler, wrap_angle
from lps.errors import LpsError
from lps.pose import solve

__all__ = ["survey_error_floor"]

COLUMNS = ("x_cm", "y_cm", "z_cm", "alpha_deg", "beta_deg", "gamma_deg")


def survey_error_floor(beacons_m, points_m, gammas_deg, sigma_m: float = 0.01, beacon_index: int | None = None,
                       methods=("ippe", "ml"), h_ap_mm: float = 2.6, max_image_mm: float | None = 1.375,
                       draws: int = 6, seed: int = 1) -> dict[str, np.ndarray]:
    """90th percentiles of |pose error| caused by a survey error on one beacon, without image noise.

    Parameters
    ----------
    beacons_m : (N, 3) the surveyed beacon positions (m, world).
    points_m : receiver positions (m); the receiver is level, rotated ``gammas_deg`` about Z.
    sigma_m : standard deviation (m, per axis) of the true position around the surveyed one.
    beacon_index : the beacon that is off; None: a random one per draw.
    methods : lps.pose methods.
    h_ap_mm, max_image_mm : aperture height; poses with an image point beyond ``max_image_mm`` (the linear
        range l/2 of the 2.75 mm aperture) are skipped, as the simulator would not image them linearly.
    draws : perturbations per pose.

    Returns
    -------
    dict
        ``{method: (6,) array}``: p90 of |x|, |y|, |z| (cm) and |α|, |β|, |γ| (deg) over the solved poses.

    Raises
    ------
    LpsError
        When a method solves none of the poses.
    """
    b0 = np.asarray(beacons_m, dtype=float)
    rng = np.random.default_rng(seed)
    errs: dict[str, list] = {m: [] for m in methods}
    for t in np.asarray(points_m, dtype=float).reshape(-1, 3):
        for g in np.radians(np.asarray(gammas_deg, dtype=float)):
            R = rotation_from_euler(0.0, 0.0, float(g))
            for _ in range(int(draws)):
                k = int(rng.integers(len(b0))) if beacon_index is None else int(beacon_index)
                true = b0.copy()
                true[k] += rng.normal(0.0, sigma_m, 3)
                ip = project(true, t, R, h_ap_mm)
                if max_image_mm is not None and np.max(np.abs(ip)) > max_image_mm:
                    continue
                for m in methods:
                    r = solve(b0, ip, h_ap_mm, method=m)
                    if r.position_m is None or r.R is None:
                        continue
                    da = np.abs(wrap_angle(euler_from_rotation(np.asarray(r.R)) - np.array([0.0, 0.0, g])))
                    errs[m].append(np.r_[np.abs(np.asarray(r.position_m) - t) * 100.0, np.degrees(da)])
    empty = [m for m, v in errs.items() if not v]
    if empty:
        raise LpsError(f"survey_error_floor: no pose solved by {', '.join(empty)} (points outside the "
                       f"linear range |image| <= {max_image_mm} mm, or a degenerate layout)")
    return {m: np.percentile(np.array(v), 90, axis=0) for m, v in errs.items()}

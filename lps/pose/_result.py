"""The answer of every pose solver: :class:`PoseResult` (and :class:`PoseCandidate` for alternatives)."""

from __future__ import annotations

import functools

import math
from dataclasses import dataclass, field

import numpy as np

from lps.conventions import euler_from_rotation, project

__all__ = [
    "AMBIGUITY_LEVEL",
    "AMBIGUITY_RATIO",
    "LEVEL_TEST_ALPHA",
    "STATUSES",
    "ambiguity_limits",
    "PoseCandidate",
    "PoseResult",
    "candidate",
    "invalid",
    "level_rejected",
    "level_test",
    "no_fix",
    "reprojection_rms_mm",
    "rotation_distance_rad",
]

STATUSES = ("ok", "no_fix", "ambiguous", "invalid")
# Two distinct poses are tied (status "ambiguous") when the likelihood cannot tell them apart: the second
# lies inside the best one's likelihood-ratio confidence region of level AMBIGUITY_LEVEL (Wilks: under "the
# second is the truth", c_2 - c_min ~ chi2_d, d the pose's unknowns), i.e. c_2 - c_best <= chi2_d(0.95) for
# the Mahalanobis costs c = sum_i e_i' W_i e_i -- the level lps.pose.uncertainty encloses other minima at.
# Without the noise (no sigma) the residual variance is estimated from the best fit's 2N - d degrees of
# freedom and the test is the F test of nested least squares: c_2 / c_best <= 1 + d/(2N - d) F_{d, 2N-d}(0.95),
# the RMS ratio limit ambiguity_limits() returns. AMBIGUITY_RATIO is that limit's value for the thesis'
# case (N = 4 beacons, d = 6) only, kept for its name: choose() derives its limit per call.
AMBIGUITY_LEVEL = 0.95
# Goodness of fit of the level-receiver model (aoa, ml with {"level": True}; issue 14): after the level fit the
# Mahalanobis cost c_min = sum_i e_i' W_i e_i (W_i the image points' own information) of a correct model is
# chi2 with 2n - d degrees of freedom (n used points, d = pose_dof: 4 for x, y, z, gamma; 3 with a known
# height); the level model is rejected (status no_fix, "not level: ...") when c_min > chi2_{2n-d}(1 - alpha).
# alpha is the false-alarm rate on a level receiver: the same 1e-3 as the image-point gate
# (lps.image_points.GATE_ALPHA). See level_test().
LEVEL_TEST_ALPHA = 1e-3
# floor (mm) under which two reprojection residuals are both "exact" (noise-free data)
RESIDUAL_FLOOR_MM = 1e-9


@dataclass(frozen=True)
class PoseCandidate:
    """One candidate pose with its reprojection residual (RMS over the used points, mm)."""

    position_m: np.ndarray
    R: np.ndarray
    residual_rms_mm: float
    method: str = ""

    @property
    def rotation_rad(self) -> np.ndarray:
        return euler_from_rotation(self.R)


@dataclass
class PoseResult:
    """Pose of the receiver (thesis §4.3): position of the aperture centre and receiver-to-world rotation.

    Attributes
    ----------
    status : "ok" | "no_fix" | "ambiguous" | "invalid". For "ambiguous" the pose is the best-scoring
        candidate and ``alternatives`` holds the others; for "no_fix"/"invalid" the pose fields are None.
    position_m : (3,) metres, or None.
    R : (3, 3) receiver-to-world rotation ``Rz(gamma) Ry(beta) Rx(alpha)``, or None.
    rotation_rad : (alpha, beta, gamma) from :func:`lps.conventions.euler_from_rotation`, or None.
    covariance : (6, 6) over (x, y, z, alpha, beta, gamma) [m, rad], or None when the method gives none.
        Parameters held fixed by a constraint have zero rows and columns.
    reason : why there is no fix / why it is ambiguous / notes ("" when there is nothing to say).
    used : (N,) bool, the beacons that entered the solution.
    residual_rms_mm : sqrt(mean_i |p_i - p_hat_i|^2) over the used points (mm), or None.
    method : the solver that produced the pose.
    alternatives : the other candidates (IPPE's second solution, other P3P roots...), best first.
    """

    status: str
    position_m: np.ndarray | None = None
    R: np.ndarray | None = None
    rotation_rad: np.ndarray | None = None
    covariance: np.ndarray | None = None
    reason: str = ""
    used: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    residual_rms_mm: float | None = None
    method: str = ""
    alternatives: list[PoseCandidate] = field(default_factory=list)

    def __post_init__(self):
        if self.status not in STATUSES:
            raise ValueError(f"status must be one of {STATUSES}, got {self.status!r}")

    @property
    def has_pose(self) -> bool:
        return self.status in ("ok", "ambiguous")

    @property
    def rotation_deg(self) -> np.ndarray | None:
        return None if self.rotation_rad is None else np.degrees(self.rotation_rad)


def _f64(x) -> np.ndarray:
    """``x`` as a C-contiguous float64 array, without a copy (or a call) when it already is one."""
    if type(x) is np.ndarray and x.dtype == np.float64 and x.flags.c_contiguous:
        return x
    return np.ascontiguousarray(x, dtype=float)


def reprojection_rms_mm(beacons_m, image_points_mm, position_m, R, h_ap_mm) -> float:
    """RMS over points of the Euclidean reprojection error (mm); inf if a beacon is behind the receiver."""
    from lps.pose import fast

    b = _f64(beacons_m)
    if fast.BACKEND != "numpy" and b.ndim == 2 and b.shape[1] == 3 and len(b):   # compiled (lps.pose._kernels)
        from lps.pose._kernels import reprojection_rms

        return float(reprojection_rms(b, _f64(image_points_mm), _f64(position_m).reshape(3),
                                      _f64(R).reshape(3, 3), float(h_ap_mm)))
    p = project(beacons_m, position_m, R, h_ap_mm)
    if not np.all(np.isfinite(p)):
        return float("inf")
    e = p - np.asarray(image_points_mm, dtype=float)
    return float(np.sqrt(np.mean(np.sum(e * e, axis=1))))


def rotation_distance_rad(R1, R2) -> float:
    """Geodesic angle between two rotations (rad): ``arccos((trace(R1.T R2) - 1) / 2)`` (the clip and arccos
    on a Python float: the same number as numpy's, without the array calls)."""
    c = float((np.trace(np.asarray(R1).T @ np.asarray(R2)) - 1.0) / 2.0)
    return math.nan if math.isnan(c) else math.acos(min(1.0, max(-1.0, c)))   # NaN in, NaN out (np.arccos)


def candidate(beacons_m, image_points_mm, position_m, R, h_ap_mm, method="") -> PoseCandidate:
    t = _f64(position_m).reshape(3)
    Rm = _f64(R).reshape(3, 3)
    return PoseCandidate(t, Rm, reprojection_rms_mm(beacons_m, image_points_mm, t, Rm, h_ap_mm), method)


def no_fix(reason: str, used=None, method: str = "") -> PoseResult:
    u = np.zeros(0, dtype=bool) if used is None else np.asarray(used, dtype=bool)
    return PoseResult("no_fix", reason=reason, used=u, method=method)


def invalid(reason: str, n: int = 0, method: str = "") -> PoseResult:
    return PoseResult("invalid", reason=reason, used=np.zeros(n, dtype=bool), method=method)


def same_pose(a: PoseCandidate, b: PoseCandidate, tol_m: float = 1e-6, tol_rad: float = 1e-6) -> bool:
    d = a.position_m - b.position_m
    return math.sqrt(float(d @ d)) <= tol_m and rotation_distance_rad(a.R, b.R) <= tol_rad


def prior_pose(prior):
    """(position_m, R) of a prior given as a PoseResult / PoseCandidate or a (position, R) pair, or None."""
    if prior is None:
        return None
    if isinstance(prior, (PoseResult, PoseCandidate)):
        if prior.position_m is None or prior.R is None:
            return None
        return np.asarray(prior.position_m, float), np.asarray(prior.R, float)
    t, R = prior
    t = np.asarray(t, dtype=float).reshape(3)
    R = np.asarray(R, dtype=float).reshape(3, 3)
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(R))):
        return None
    return t, R


@functools.lru_cache(maxsize=256)     # scipy's quantiles cost ~0.1 ms; choose() asks for a few (dof, n) only
def ambiguity_limits(dof: int, n_points: int) -> tuple[float, float]:
    """``(delta_cost, rms_ratio)``: the tie limits of :func:`choose` for a ``dof``-unknown pose from
    ``n_points`` image points (module constants): the chi-square quantile of the Mahalanobis cost difference,
    and the F-test limit of the reprojection RMS ratio when the noise is unknown (inf without redundancy,
    ``2 n_points <= dof``: every root reprojects exactly, none can be excluded).

    >>> [round(v, 2) for v in ambiguity_limits(6, 4)]
    [12.59, 7.68]
    >>> [round(v, 2) for v in ambiguity_limits(4, 4)]
    [9.49, 2.72]
    """
    from scipy.stats import chi2, f as fdist

    d, m = int(dof), 2 * int(n_points)
    dc = float(chi2.ppf(AMBIGUITY_LEVEL, d))
    if m <= d:
        return dc, float("inf")
    return dc, float(np.sqrt(1.0 + d / (m - d) * fdist.ppf(AMBIGUITY_LEVEL, d, m - d)))


# the F-test limit for the thesis' case, 4 beacons and a 6-DoF pose (7.68): the default of choose()
AMBIGUITY_RATIO = ambiguity_limits(6, 4)[1]


def choose(cands: list[PoseCandidate], prior=None, ambiguous_if_tied: bool = True, costs=None,
           dof: int = 6, n_points: int | None = None):
    """Pick among candidates: best fit; ties (the likelihood cannot tell them apart) go to the prior's rotation.

    ``costs`` (one per candidate): their Mahalanobis reprojection costs ``sum_i e_i' W_i e_i`` (known image
    noise); a candidate is tied with the best when its cost exceeds the best's by at most the chi-square
    ``AMBIGUITY_LEVEL`` quantile with ``dof`` degrees of freedom (:func:`ambiguity_limits`). Without costs
    the reprojection RMS ratio is tested against the F-test limit for ``n_points`` points (default: tied
    within the thesis' ``AMBIGUITY_RATIO``). Returns ``(best, others, status, reason)``; ``status`` is
    "ambiguous" when a distinct candidate ties with the best and there is no prior to break the tie.
    """
    if costs is not None:
        cmap = {id(c): float(k) for c, k in zip(cands, costs)}
        cands = [c for c in cands if np.isfinite(cmap[id(c)])]
    cands = [c for c in cands if np.isfinite(c.residual_rms_mm)]
    cands.sort(key=(lambda c: cmap[id(c)]) if costs is not None else (lambda c: c.residual_rms_mm))
    uniq: list[PoseCandidate] = []
    for c in cands:
        if not any(same_pose(c, u, 1e-6 * max(1.0, np.linalg.norm(u.position_m)), 1e-6) for u in uniq):
            uniq.append(c)
    if not uniq:
        return None, [], "no_fix", "no candidate pose with every beacon in front of the receiver"
    best = uniq[0]
    dc, ratio = ambiguity_limits(dof, n_points) if n_points is not None else (None, AMBIGUITY_RATIO)
    if costs is not None:
        tied = [c for c in uniq if cmap[id(c)] - cmap[id(best)] <= dc]
        crit = f"Mahalanobis cost within chi2_{int(dof)}({AMBIGUITY_LEVEL:g}) = {dc:.3g} of the best"
    else:
        limit = ratio * max(best.residual_rms_mm, RESIDUAL_FLOOR_MM)
        tied = [c for c in uniq if c.residual_rms_mm <= limit]
        crit = f"reprojection within {ratio:.3g}x of the best"
    pp = prior_pose(prior)
    status, reason = "ok", ""
    if len(tied) > 1:
        if pp is not None:
            best = min(tied, key=lambda c: rotation_distance_rad(c.R, pp[1]))
            reason = f"{len(tied)} candidates fit equally well; chose the one closest to the prior"
        elif ambiguous_if_tied:
            status = "ambiguous"
            reason = (f"{len(tied)} distinct poses fit alike ({crit}; RMS "
                      f"{', '.join(f'{c.residual_rms_mm:.3g}' for c in tied)} mm); give a prior to choose")
    others = [c for c in uniq if c is not best]
    return best, others, status, reason


LEVEL_REJECT_PREFIX = "not level"


@functools.lru_cache(maxsize=256)
def _level_quantile(dof: int, alpha: float) -> float:
    from scipy.stats import chi2

    return float(chi2.isf(alpha, dof))


def level_test(cost: float, dof: int, alpha: float = LEVEL_TEST_ALPHA) -> str | None:
    """The level-receiver model's goodness-of-fit test (issue 14): ``None`` when it holds, else the reason.

    ``cost``: the level fit's minimum Mahalanobis reprojection cost ``c_min = sum_i e_i' W_i e_i`` over the
    used points, with their own covariances (the ML cost of thesis §4.3.2 with alpha = beta = 0, the
    receiver of §4.3.1); ``dof`` = 2n - d, n points and d the level pose's unknowns
    (:func:`lps.pose.pose_dof`: x, y, z, gamma). With the model right and the image noise Gaussian with the
    stated covariances, ``c_min`` ~ chi2_dof (the minimum of a least-squares cost linear near the
    truth), so ``c_min > chi2_dof(1 - alpha)`` rejects a level receiver with probability alpha. A tilted
    receiver adds a residual the 4 unknowns cannot absorb (a tilt moves the image points as a lateral shift
    does only to first order: the perspective differences remain), whose non-centrality grows with the
    SNR: at 50 dB a 1.7 deg tilt is far beyond any quantile, at 10 dB small tilts are within the noise.

    The noise estimate (``BeaconPeak.noise_dof`` = nu): with an estimated noise scale shared by the
    frame the cost is ``m F(m, nu)`` (Hotelling), not chi2_m. The image points reach the pose stage already
    inflated by ``3 F_{3,nu}(0.95) / chi2_3(0.95)`` (:func:`lps.pose.uncertainty.noise_estimate_factor`, in
    lps.pipeline) and without nu (lps.v1.ImagePoint does not carry it), so the chi2 quantile is applied to
    the inflated cost: for nu = 67 its false-alarm rate is 1.4e-3 (m = 2) to 2.3e-3 (m = 8) instead of 1e-3,
    for nu = 200 1.1-1.4e-3 (the F quantile would need nu in the ImagePoints message).

    No redundancy (``dof <= 0``: 2 points for the 4 unknowns) leaves no residual to test: ``None`` (solve()
    answers ``no_fix`` for fewer than 3 points anyway).

    >>> level_test(10.0, 4) is None, level_test(30.0, 4)
    (True, 'not level: chi2 = 30 > 18.5 (dof 4, alpha 0.001): the level-receiver model does not fit the image points')
    """
    dof = int(dof)
    if dof <= 0 or not np.isfinite(cost):
        return None
    q = _level_quantile(dof, float(alpha))
    if cost <= q:
        return None
    return (f"{LEVEL_REJECT_PREFIX}: chi2 = {cost:.3g} > {q:.3g} (dof {dof}, alpha {alpha:g}): the level-receiver "
            "model does not fit the image points")


def level_rejected(result) -> bool:
    """True for a result whose level model :func:`level_test` rejected (a no_fix that the level tracker coasts
    through rather than updates from)."""
    return (result is not None and result.status == "no_fix"
            and (result.reason or "").startswith(LEVEL_REJECT_PREFIX))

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
    "ATTITUDES",
    "LEVEL_TEST_ALPHA",
    "NOT_DECLARED_LEVEL",
    "STATUSES",
    "ambiguity_limits",
    "check_attitude",
    "frame_noise_dof",
    "frames_noise_dof",
    "is_level_method",
    "level_quantile",
    "undeclared_level",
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
    if not np.isfinite(p).all():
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
    if not (np.isfinite(t).all() and np.isfinite(R).all()):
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

# The receiver's declared attitude (issue 14): "level" (the thesis' robot case, alpha = beta = 0 by the mount:
# the level methods apply, their covariance a promise conditional on it) or "free" (any tilt: the level
# methods answer no_fix). No test can stand in for the declaration: at 10 dB a 2 deg tilt moves the image
# points of a narrow field of view as a lateral shift does, within the noise, and the level fix is then
# decimetres off with a centimetre covariance. Deployment: [receivers.<id>] attitude (default "level");
# scenario: [receiver] attitude (default from its rotations).
ATTITUDES = ("level", "free")
NOT_DECLARED_LEVEL = "level method on a receiver not declared level (attitude = free)"


def check_attitude(value, key: str = "attitude", source: str | None = None) -> str:
    """``value`` if it is one of :data:`ATTITUDES`, else a ConfigError naming ``key``."""
    if not isinstance(value, str) or value not in ATTITUDES:
        from lps.errors import ConfigError

        raise ConfigError(key, f"expected one of {', '.join(ATTITUDES)} (the receiver's declared mount: "
                               f"level methods need \"level\"), got {value!r}", source)
    return value


def is_level_method(method: str, constraints=None) -> bool:
    """True for a solver call that assumes a level receiver: ``aoa``, or ``ml`` with ``{"level": True}``."""
    return method == "aoa" or bool((constraints or {}).get("level"))


def undeclared_level(attitude, method: str, constraints=None, used=None) -> PoseResult | None:
    """The ``no_fix`` a level method answers on a receiver declared ``"free"`` (:data:`NOT_DECLARED_LEVEL`,
    no position, no beacon used), else None (``attitude`` "level" or None, or a method that does not assume
    a level receiver). An attitude outside :data:`ATTITUDES` raises ConfigError."""
    if attitude is None or check_attitude(attitude) == "level" or not is_level_method(method, constraints):
        return None
    n = 0 if used is None else len(used)
    return no_fix(NOT_DECLARED_LEVEL, np.zeros(n, dtype=bool), method)


def frames_noise_dof(noise_dof, F: int) -> list:
    """``noise_dof`` of a stack of F frames (None, one per frame, or (F, N) per point) as one entry per frame
    (None: the noise is known), for :func:`frame_noise_dof` frame by frame."""
    if noise_dof is None:
        return [None] * F
    return list(np.broadcast_to(np.asarray(noise_dof, float), (F,) + np.shape(noise_dof)[1:]))


def frame_noise_dof(noise_dof, used=None) -> float:
    """The degrees of freedom of the noise estimate behind a frame's used image points (``ImagePoint.noise_dof``,
    one per point or one for the frame), for :func:`level_test`: the smallest of the used points' (the
    heaviest-tailed; with the default band-passed templates the estimate is pooled over the frame and every
    point has the same, the case :func:`level_test` is exact for). With independent per-beacon estimates
    (unfiltered templates, ``lps.correlation.peaks``) the shared-scale limit is conservative: for nu = 56.5,
    m = 4, Monte Carlo of independent scales per point pair gives 0.78e-3 for alpha = 1e-3. ``inf`` (no
    estimate: the chi-square test) when not given or when a used point's is unknown (0: its covariance was
    not inflated either)."""
    if noise_dof is None:
        return math.inf
    nu = np.atleast_1d(np.asarray(noise_dof, dtype=float))
    if used is not None and nu.shape == np.shape(used):
        nu = nu[np.asarray(used, dtype=bool)]
    if nu.size == 0 or not (np.isfinite(nu) & (nu > 0.0)).all():
        return math.inf
    return float(nu.min())


@functools.lru_cache(maxsize=512)
def _level_quantile(dof: int, alpha: float, nu: float) -> tuple[float, float]:
    from scipy.stats import chi2
    from scipy.stats import f as fdist

    if not math.isfinite(nu):
        return float(chi2.isf(alpha, dof)), 1.0
    from lps.pose.uncertainty import noise_estimate_factor

    infl = float(noise_estimate_factor(nu))
    return float(dof * fdist.isf(alpha, dof, nu) / infl), infl


def level_quantile(dof: int, alpha: float = LEVEL_TEST_ALPHA, noise_dof: float = math.inf) -> float:
    """The rejection limit of :func:`level_test` for the cost of the image points as the pose stage gets them:
    ``chi2_dof(1 - alpha)`` with the noise known (``noise_dof`` inf), else ``dof F_{dof, nu}(1 - alpha) / f``
    with ``f = 3 F_{3, nu}(0.95) / chi2_3(0.95)`` the inflation already applied to their covariances
    (:func:`lps.pose.uncertainty.noise_estimate_factor`; derivation in :func:`level_test`).

    >>> round(level_quantile(4), 2), round(level_quantile(4, noise_dof=67.0), 2)
    (18.47, 19.87)
    """
    return _level_quantile(int(dof), float(alpha), float(noise_dof))[0]


def level_test(cost: float, dof: int, alpha: float = LEVEL_TEST_ALPHA, noise_dof: float = math.inf) -> str | None:
    """The level-receiver model's goodness-of-fit test (issue 14): ``None`` when it holds, else the reason.

    ``cost``: the level fit's minimum Mahalanobis reprojection cost ``c_min = sum_i e_i' W_i e_i`` over the
    used points, with their own covariances (the ML cost of thesis §4.3.2 with alpha = beta = 0, the
    receiver of §4.3.1); ``dof`` = m = 2n - d, n points and d the level pose's unknowns
    (:func:`lps.pose.pose_dof`: x, y, z, gamma). With the model right and the image noise Gaussian with the
    stated covariances, ``c_min`` ~ chi2_m (the minimum of a least-squares cost linear near the
    truth), so ``c_min > chi2_m(1 - alpha)`` rejects a level receiver with probability alpha. A tilted
    receiver adds a residual the 4 unknowns cannot absorb (a tilt moves the image points as a lateral shift
    does only to first order: the perspective differences remain), whose non-centrality grows with the
    SNR: at 50 dB a 1.7 deg tilt is far beyond any quantile, at 10 dB small tilts are within the noise --
    which is why a level method also needs the receiver *declared* level (:data:`ATTITUDES`).

    The noise estimate (``noise_dof`` = nu, ``BeaconPeak.noise_dof`` carried to the pose stage as
    ``ImagePoint.noise_dof``; :func:`frame_noise_dof`): the image-point covariances rest on the frame's
    estimated noise covariance, one estimate shared by the frame's beacons, so to first order they are
    ``s C_i`` with ``s ~ chi2_nu / nu`` independent of the errors (the noise lags lie outside the peaks' main
    lobes), and lps.pipeline has multiplied them by ``f = 3 F_{3,nu}(0.95) / chi2_3(0.95)``
    (:func:`lps.pose.uncertainty.noise_estimate_factor`, for the fixes' 95 % ellipsoids). A common scale of
    the weights does not move the minimiser, so the cost the pose stage computes is
    ``c = c_true / (f s)``, with ``c_true ~ chi2_m``: ``f c = chi2_m / (chi2_nu / nu) = m F(m, nu)`` (the
    one-dimensional-scale case of Hotelling's T^2), and the exact limit for false-alarm rate alpha is
    ``m F_{m,nu}(1 - alpha) / f`` (:func:`level_quantile`). The chi2 limit on the inflated cost gave
    1.4e-3 (m = 2) to 2.3e-3 (m = 8) for nu = 67. Measured (``lps simulate`` of
    deploy/scenarios/beyond-ls4-level-3.6m.toml with aoa and ml-level, 2000 trials: 20000 level frames per
    SNR, 4 beacons, m = 4, nu = 56.5 from the pooled noise estimate): the chi2 limit refused 32 (10 dB) and
    33 (50 dB) frames, 1.6e-3 (1.82e-3 expected); this limit 18 and 23, 0.9e-3 and 1.15e-3 (Binomial(20000,
    1e-3) 95 %: 12-29). Seed 2, 15000 frames per SNR: chi2 15 and 18, this limit 8 and 9 (95 %: 8-23).

    No redundancy (``dof <= 0``: 2 points for the 4 unknowns) leaves no residual to test: ``None`` (solve()
    answers ``no_fix`` for fewer than 3 points anyway).

    >>> level_test(10.0, 4) is None, level_test(30.0, 4)
    (True, 'not level: chi2 = 30 > 18.5 (dof 4, alpha 0.001): the level-receiver model does not fit the image points')
    >>> level_test(19.0, 4) is None, level_test(19.0, 4, noise_dof=67.0) is None   # chi2_4: 18.47; nu = 67: 19.87
    (False, True)
    """
    dof = int(dof)
    if dof <= 0 or not np.isfinite(cost):
        return None
    nu = float(noise_dof) if noise_dof is not None and np.isfinite(noise_dof) and noise_dof > 0 else math.inf
    q, infl = _level_quantile(dof, float(alpha), nu)
    if cost <= q:
        return None
    if math.isfinite(nu):
        return (f"{LEVEL_REJECT_PREFIX}: cost = {cost:.3g} > {q:.3g} (dof {dof}, noise dof {nu:.3g}: the "
                f"{dof} F({dof}, nu) quantile over the inflation {infl:.4g}, alpha {alpha:g}): the level-receiver "
                "model does not fit the image points")
    return (f"{LEVEL_REJECT_PREFIX}: chi2 = {cost:.3g} > {q:.3g} (dof {dof}, alpha {alpha:g}): the level-receiver "
            "model does not fit the image points")


def level_rejected(result) -> bool:
    """True for a result whose level model :func:`level_test` rejected (a no_fix that the level tracker coasts
    through rather than updates from)."""
    return (result is not None and result.status == "no_fix"
            and (result.reason or "").startswith(LEVEL_REJECT_PREFIX))

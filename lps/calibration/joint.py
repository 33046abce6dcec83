"""Joint calibration: every intrinsic at once by non-linear least squares over the image-point residuals.

Minimises ``Σ_f,i r_fi^T W_fi r_fi`` over the free intrinsics ``θ`` (default ``x_c, y_c, λ, δ``), with the
residual of Eq. 4.58 for every recorded frame f (every point and rotation) and beacon i::

    r_fi(θ) = (h_ap · q_fi − u(p_fi; θ)) · h_ref / h_ap          q_fi = −(X/Z, Y/Z) of the true pose

(:mod:`lps.calibration.model`), solved with :func:`scipy.optimize.least_squares`. ``W_fi`` is the inverse
of the image-point covariance ``M Σ_p M^T`` propagated from the ratio covariance of the correlation
stage (``M = ∂u/∂p``); without ratio covariances every residual weighs the same.

Uncertainties: ``cov θ = s² (J^T J)^-1`` with ``J`` the whitened Jacobian at the solution (central
differences) and ``s² = χ² / (n − m)`` (so a misestimated noise level does not make them wrong).

Identifiability: the columns of ``J`` are normalised and its singular values taken; a relative
singular value below ``1e-6`` means the data cannot determine the combination of parameters of that
singular vector. Optional parameters (``side_mm``, ``h_ap_mm``) caught in such a combination are held at
their nominal values with a note (``l·λ`` and ``h_ap/λ`` are all the image points measure, see
:mod:`lps.calibration.model`); if a default parameter is caught the design is singular and
:class:`lps.errors.LpsError` says which parameters and why. Correlations above 0.99 are noted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from lps.errors import LpsError
from lps.qada.geometry import Intrinsics

from .model import DEFAULT_FREE, PARAMS, ideal_directions, image_model, measured_image_points, with_params

__all__ = ["CalibrationResult", "ResidualModel", "SingularDesign", "calibrate_joint", "identifiability"]

_BOUNDS = {"x_c_mm": (-2.0, 2.0), "y_c_mm": (-2.0, 2.0), "lam": (0.2, 5.0), "delta_rad": (-0.7, 0.7),
           "side_mm": (0.2, 15.0), "h_ap_mm": (0.2, 30.0)}
_SCALE = {"x_c_mm": 0.01, "y_c_mm": 0.01, "lam": 0.01, "delta_rad": 0.01, "side_mm": 0.01, "h_ap_mm": 0.01}
REL_SV_SINGULAR = 1e-6
CORR_NOTE = 0.99


class SingularDesign(LpsError):
    """The observations cannot determine the parameters asked for."""


@dataclass
class CalibrationResult:
    """What a calibration found, ready for :meth:`to_toml`."""

    method: str
    intrinsics: Intrinsics
    nominal: Intrinsics
    free: tuple
    std: dict                      # parameter -> standard deviation (same unit)
    residual_rms_mm: float
    n_frames: int
    n_observations: int
    notes: list = field(default_factory=list)
    unidentifiable: list = field(default_factory=list)
    correlation: np.ndarray | None = None
    details: dict = field(default_factory=dict)

    def to_toml(self, receiver_id: str) -> str:
        """A calibration file ``lps.services.image_points.load_calibration`` reads (``[receivers.<rx>]``)."""
        q = _toml_str
        lines = ["# Receiver calibration written by `lps calibrate` (lps.calibration).",
                 f"method = {q(self.method)}", f"receiver_id = {q(receiver_id)}",
                 f"residual_rms_mm = {self.residual_rms_mm:.6g}", f"n_frames = {self.n_frames}",
                 f"n_observations = {self.n_observations}",
                 "free = [" + ", ".join(q(f) for f in self.free) + "]",
                 "unidentifiable = [" + ", ".join(q(f) for f in self.unidentifiable) + "]",
                 "notes = [" + "".join(f"\n  {q(n)}," for n in self.notes) + ("\n]" if self.notes else "]"), "",
                 f"[receivers.{receiver_id}.intrinsics]"]
        for k, v in self.intrinsics.as_dict().items():
            lines.append(f"{k} = {v!r}")
        lines += ["", f"[receivers.{receiver_id}.std]"]
        for k in self.free:
            lines.append(f"{k} = {float(self.std.get(k, math.nan))!r}" if math.isfinite(self.std.get(k, math.nan))
                         else f"# {k}: not determined")
        if self.details:
            lines += ["", f"[receivers.{receiver_id}.details]"]
            for k, v in self.details.items():
                if isinstance(v, bool):
                    lines.append(f"{k} = {'true' if v else 'false'}")
                elif isinstance(v, (int, np.integer)):
                    lines.append(f"{k} = {int(v)}")
                elif isinstance(v, (float, np.floating)) and math.isfinite(float(v)):
                    lines.append(f"{k} = {float(v)!r}")
                elif isinstance(v, str):
                    lines.append(f"{k} = {q(v)}")
        return "\n".join(lines) + "\n"


def _toml_str(s: str) -> str:
    return '"' + str(s).replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'


class ResidualModel:
    """The whitened image-point residuals of every valid (frame, beacon) as a function of ``θ``."""

    def __init__(self, data, nominal: Intrinsics, free=DEFAULT_FREE, model: str = "auto", weighted: bool = True):
        for name in free:
            if name not in PARAMS:
                raise LpsError(f"unknown calibration parameter {name!r} (choose from {', '.join(PARAMS)})")
        self.data = data
        self.nominal = nominal
        self.free = tuple(free)
        self.model = image_model(nominal, model)
        v = data.valid
        q = ideal_directions(data.beacons_m, data.position_m, data.R)
        v = v & np.all(np.isfinite(q), axis=2)
        self.mask = v
        self.q = q[v]                      # (N, 2)
        self.p = data.p[v]                 # (N, 2)
        self.cov_p = data.cov_p[v]
        self.h_ref = nominal.h_ap_mm
        self.weighted = bool(weighted and data.has_covariance)
        self.W = None                       # (N, 2, 2) whitening L^-1
        if self.p.shape[0] == 0:
            raise SingularDesign("no detected beacon has a ground-truth pose in front of the receiver")

    @property
    def n(self) -> int:
        return int(self.p.shape[0])

    def intrinsics(self, theta) -> Intrinsics:
        return with_params(self.nominal, **dict(zip(self.free, theta)))

    def x0(self, intr: Intrinsics | None = None) -> np.ndarray:
        intr = intr or self.nominal
        return np.array([getattr(intr, f) for f in self.free], dtype=float)

    def set_weights(self, intr: Intrinsics) -> None:
        """Whitening from the image-point covariance at ``intr`` (propagated from the ratio covariance)."""
        if not self.weighted:
            self.W = None
            return
        _, cov_u = measured_image_points(self.p, intr, self.model, self.cov_p)
        cov_u = cov_u * (self.h_ref / intr.h_ap_mm) ** 2
        floor = 1e-12 + 1e-9 * np.mean(np.trace(cov_u, axis1=1, axis2=2))
        cov_u = cov_u + floor * np.eye(2)
        L = np.linalg.cholesky(cov_u)
        self.W = np.linalg.inv(L)

    def raw_residuals(self, intr: Intrinsics) -> np.ndarray:
        """(N, 2) unweighted residuals (mm at the reference height)."""
        u, _ = measured_image_points(self.p, intr, self.model)
        return (intr.h_ap_mm * self.q - u) * (self.h_ref / intr.h_ap_mm)

    def residuals(self, theta) -> np.ndarray:
        r = self.raw_residuals(self.intrinsics(theta))
        if self.W is not None:
            r = np.einsum("nij,nj->ni", self.W, r)
        return np.nan_to_num(r, nan=1e3).ravel()

    def jacobian(self, theta) -> np.ndarray:
        """Central-difference Jacobian (2N, m)."""
        theta = np.asarray(theta, float)
        J = np.empty((2 * self.n, len(theta)))
        for j, name in enumerate(self.free):
            h = 1e-5 * _SCALE[name] * 100
            tp, tm = theta.copy(), theta.copy()
            tp[j] += h
            tm[j] -= h
            J[:, j] = (self.residuals(tp) - self.residuals(tm)) / (2 * h)
        return J

    def covariance(self, theta):
        """(cov θ, s², J) at ``theta``; cov is None when J^T J is singular."""
        J = self.jacobian(theta)
        r = self.residuals(theta)
        dof = max(len(r) - len(theta), 1)
        s2 = float(r @ r) / dof
        try:
            cov = np.linalg.inv(J.T @ J) * s2
        except np.linalg.LinAlgError:
            cov = None
        return cov, s2, J


def identifiability(J: np.ndarray, names) -> dict:
    """Singular-value analysis of the Jacobian with normalised columns.

    Returns ``{"rel_sv": (m,), "null": [(params, vector)...], "corr": (m, m) or None}``; ``null`` lists
    the parameter combinations whose relative singular value is below ``REL_SV_SINGULAR``.
    """
    names = list(names)
    norms = np.linalg.norm(J, axis=0)
    dead = norms <= 1e-300
    Jn = J / np.where(dead, 1.0, norms)
    _, sv, Vt = np.linalg.svd(Jn, full_matrices=False)
    rel = sv / sv[0] if sv[0] > 0 else np.zeros_like(sv)
    null = []
    for j in np.flatnonzero(dead):
        null.append(([names[j]], np.eye(len(names))[j]))
    for k in np.flatnonzero(rel < REL_SV_SINGULAR):
        v = Vt[k]
        involved = [names[i] for i in np.flatnonzero(np.abs(v) > 0.1)]
        if involved and not any(set(involved) == set(n) for n, _ in null):
            null.append((involved, v))
    corr = None
    if not null:
        C = np.linalg.inv(Jn.T @ Jn)
        d = np.sqrt(np.diag(C))
        corr = C / np.outer(d, d)
    return {"rel_sv": rel, "null": null, "corr": corr}


def _why(involved) -> str:
    s = set(involved)
    if {"side_mm", "lam"} <= s:
        return "in the linear model l and lambda only appear as the product l*lambda"
    if {"h_ap_mm", "lam"} <= s:
        return "positions only depend on h_ap/lambda (and c/h_ap): lambda and h_ap are not separately identifiable"
    return "the points, rotations and beacons recorded do not constrain it (add points or rotations)"


def calibrate_joint(data, nominal: Intrinsics, free=DEFAULT_FREE, model: str = "auto", weighted: bool = True,
                    x0: Intrinsics | None = None) -> CalibrationResult:
    """Estimate the free intrinsics jointly (module docstring).

    Parameters
    ----------
    data : :class:`lps.calibration.data.CalibrationData`
    nominal : the receiver's nominal intrinsics: the fixed parameters, the reference ``h_ap`` and the start.
    free : parameters to estimate (``lps.calibration.model.PARAMS``).
    model : image-point model (auto | linear | nonlinear).
    weighted : weight by the ratio covariances when every observation has one.
    x0 : optional start (default ``nominal``).

    Raises :class:`SingularDesign` when the observations cannot determine a default parameter.

    Examples
    --------
    >>> from lps.calibration.simulate import synthetic_data
    >>> truth = Intrinsics(h_ap_mm=2.55, x_c_mm=0.05, lam=1.2, delta_rad=0.05)
    >>> res = calibrate_joint(synthetic_data(truth, sigma_p=0.0), Intrinsics(h_ap_mm=2.55))
    >>> round(res.intrinsics.x_c_mm, 6), round(res.intrinsics.lam, 6), round(res.intrinsics.delta_rad, 6)
    (0.05, 1.2, 0.05)
    """
    free = list(dict.fromkeys(free))
    notes: list[str] = []
    unident: list[str] = []
    start = x0 or nominal
    while True:
        prob = ResidualModel(data, nominal, free, model, weighted)
        if 2 * prob.n < len(free):
            raise SingularDesign(f"singular design: {prob.n} image points ({2 * prob.n} equations) for "
                                 f"{len(free)} parameters ({', '.join(free)})")
        theta = prob.x0(start)
        lo = np.array([_BOUNDS[f][0] for f in free])
        hi = np.array([_BOUNDS[f][1] for f in free])
        theta = np.clip(theta, lo + 1e-9, hi - 1e-9)
        for _ in range(2):     # solve, re-weight at the solution, solve again
            prob.set_weights(prob.intrinsics(theta))
            sol = least_squares(prob.residuals, theta, bounds=(lo, hi), x_scale=[_SCALE[f] for f in free],
                                method="trf", xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=200)
            theta = sol.x
        cov, s2, J = prob.covariance(theta)
        ident = identifiability(J, free)
        if not ident["null"]:
            break
        involved = ident["null"][0][0]
        optional = [f for f in involved if f not in DEFAULT_FREE]
        if not optional:
            raise SingularDesign(f"singular design: the data cannot determine {', '.join(involved)} "
                                 f"({_why(involved)}); {len(data.group_labels)} point/rotation group(s), "
                                 f"{prob.n} detected image points")
        drop = optional[-1]
        notes.append(f"{drop} not identifiable ({_why([drop, 'lam'])}): held at its nominal value "
                     f"{getattr(nominal, drop)!r}")
        unident.append(drop)
        free.remove(drop)
        start = with_params(prob.intrinsics(theta), **{drop: getattr(nominal, drop)})
    intr = prob.intrinsics(theta)
    std = {f: float(math.sqrt(cov[i, i])) if cov is not None and cov[i, i] >= 0 else float("nan")
           for i, f in enumerate(free)}
    corr = ident["corr"]
    if corr is not None:
        for i in range(len(free)):
            for j in range(i + 1, len(free)):
                if abs(corr[i, j]) > CORR_NOTE:
                    notes.append(f"{free[i]} and {free[j]} are strongly correlated (rho = {corr[i, j]:+.3f})")
    raw = prob.raw_residuals(intr)
    rms = float(np.sqrt(np.mean(np.sum(raw ** 2, axis=1))))
    notes.append(f"image-point residual RMS {rms * 1e3:.2f} um over {prob.n} image points"
                 + (f", chi2/dof {s2:.3f} (weighted by the ratio covariances)" if prob.weighted else
                    " (unweighted: the recording has no ratio covariances)"))
    if len(data.group_labels) < 2:
        notes.append("a single point and rotation: any ground-truth pose error is absorbed by c and delta; "
                     "record several points and rotations")
    notes.append(f"h_ap_mm held at the reference {nominal.h_ap_mm!r} and lambda estimated: only h_ap/lambda is "
                 "identifiable" if "h_ap_mm" not in free else "h_ap_mm estimated")
    return CalibrationResult("joint", intr, nominal, tuple(free), std, rms, data.n_frames, prob.n, notes + data.notes,
                             unident, corr, {"chi2_per_dof": s2, "weighted": prob.weighted,
                                             "nfev": int(sol.nfev)})

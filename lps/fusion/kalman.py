"""Loosely-coupled IR/US fusion with a Kalman filter, outlier gating and fallback (thesis §6.3.2).

The thesis' filter (Eqs. 6.2-6.7, Fig. 6.21)
---------------------------------------------
State ``X = (x, y)``, ``A = I`` (a random walk), ``Q = sigma^2 I`` with ``sigma^2 = 10^-2``,
``P0 = sigma^2 I``, ``X0`` = the first US position. Measurements Z are the IR and US positions,
``H`` stacks identities. ``R`` follows Z: one input, ``R_a = sigma^2 / 10^2 I``; both,
``R_b = diag(sigma^2/10^2, sigma^2/10^2, sigma^2/10^4, sigma^2/10^4)`` -- the US position weighs
100 times more than the IR one. A measurement farther than 35 cm from the previous KF solution is an
outlier and does not enter the filter; when both are outliers, "the average of the previous four KF
solutions is considered as the initial estimation for the KF" (a reset).
:meth:`FusionConfig.thesis` reproduces exactly this.

Extensions (defaults of :class:`FusionConfig`)
-----------------------------------------------
* ``motion_model="constant_velocity"``: state ``(x, vx, y, vy)`` (filterpy ordering), white-noise
  acceleration of power spectral density ``accel_psd_m2_s3`` (``Q`` of
  ``filterpy.common.Q_continuous_white_noise``). The default 0.01 m^2/s^3 lets the 15 cm/s robot
  turn a corner (a 0.21 m/s velocity change) within about two seconds of 2 Hz fixes.
* Gating against the *prediction* (for the random walk that is the previous solution, as in the
  thesis): ``gate="distance"`` (||z - Hx|| > 35 cm), ``"mahalanobis"`` (``d^2 = y^T S^-1 y`` with
  ``S = H P H^T + R``; d^2 is chi-square with k dof for a consistent filter, and the 99 % gate for
  k = 2 is 9.21), ``"both"`` (rejected by either) or ``"none"``.
* Measurements are applied one input after the other (sequential updates: identical to the stacked
  update of Eq. 6.7 for a block-diagonal R) with filterpy's ``KalmanFilter.update``.
* Inputs weighted by their own covariances (``use_fix_covariance=True``): R of an input is the
  position block of its fix's covariance (the IR pose's, lps.pose; the US trilateration's from its
  residuals, lps.fusion.trilateration) -- no weights chosen by hand. The Mahalanobis gate is the
  chi-square quantile ``gate_probability`` for the measurement dimension (9.21 for 99 % and 2 dof).
* Covariance matching (``adaptive_window=N``, ours): a fix's covariance may be overconfident (a
  biased estimator, a systematic error no single fix can see). Per input, the filter keeps the last N
  innovations ``y = z - H x^-`` with their predicted ``H P^- H^T`` and stated ``R``, and finds the scale
  ``lambda >= 1`` for which the *median* of ``y^T (H P^- H^T + lambda R)^-1 y`` over the window equals the
  chi-square median for the dimension (1.386 for 2 dof): the innovation sequence of a consistent filter
  is chi-square (Bar-Shalom et al. 2001, §5.4; innovation-based adaptive estimation, Mehra 1972,
  Mohamed & Schwarz 1999). The median makes the estimate robust to the outliers the gate rejects (their
  innovations enter the window too, so an overconfident input is not kept out by its own gate); lambda is
  never below 1 (an input is never trusted more than it claims) and stays 1 until the window holds
  ``adaptive_min`` innovations. That input's R is then ``lambda R`` in the gate and in the update.
* Biased inputs (``bias_inputs``, ours): the US fixes' errors are mostly systematic -- the beacon survey
  error and the speed-of-sound error map to a position error that changes only as the geometry does
  (a few centimetres, the same for many epochs) -- so a filter that treats them as white noise averages
  nothing out and, in the IR's gaps, follows the US bias. Such an input is modelled as
  ``z = p + b + w`` with ``b`` a first-order Gauss-Markov state (``b_k+1 = psi b_k + u``,
  ``psi = exp(-dt / bias_tau_s)``, stationary covariance the input's own latest R) and ``w`` white of the
  same R (the textbook treatment of a coloured measurement error: Gelb, *Applied Optimal Estimation*,
  §4.6; Bar-Shalom et al. §8.6). The unbiased input (the IR) makes ``b`` observable; where it is missing,
  the estimated bias is taken off the US fix. The correlation time is the time the geometry takes to
  change: about the distance to the beacons (~1.5 m) over the robot's speed (0.15 m/s), 10 s.
* Recovery (ours): the 35 cm gate alone can lock the filter out for good (after a dropout the robot
  is more than 35 cm from the stale solution, every fix is an outlier and the thesis' reset keeps
  the stale mean). After ``reinit_after`` consecutive epochs in which every present input was
  rejected, the filter re-initialises on the preferred present input (``init_order``).

Examples
--------
>>> import numpy as np
>>> f = FusionFilter()
>>> e = f.step(0.0, us_fix=[1.0, 2.0])
>>> e.status, e.inputs_used
('init', ('us',))
>>> e = f.step(0.5, ir_fix=[1.02, 2.0], us_fix=[5.0, 5.0])  # a wild US fix
>>> e.status, e.inputs_used, e.inputs_rejected
('fused', ('ir',), ('us',))
>>> f.counters["us"]["rejected"]
1
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import scipy.stats
from filterpy.common import Q_continuous_white_noise
from filterpy.kalman import KalmanFilter

from lps import constants as K
from lps.errors import ConfigError

__all__ = ["FIX_STATUSES", "FusedEstimate", "FusionConfig", "FusionFilter", "PositionFix"]

# Statuses of an epoch in which the filter answered to at least one input fix (accepted or not):
# its availability. "predicted" (no input at all: coasting) and "no_fix" are not fixes.
FIX_STATUSES = ("init", "fused", "rejected", "reset", "reinit")

_GATES = ("distance", "mahalanobis", "both", "none")
_MODELS = ("constant_velocity", "random_walk")


@dataclass(frozen=True)
class FusionConfig:
    """Parameters of :class:`FusionFilter` (variances in m^2, per axis; isotropic).

    Attributes
    ----------
    inputs : names of the position inputs, e.g. ("ir", "us").
    dims : 2 (planar, the thesis) or 3.
    motion_model : "constant_velocity" or "random_walk" (thesis, A = I).
    accel_psd_m2_s3 : white-noise acceleration PSD of the constant-velocity model.
    q_step_m2 : process variance per epoch of the random walk (thesis sigma^2 = 1e-2).
    p0_m2 : initial position variance (thesis sigma^2); p0_velocity_m2_s2 for the CV model.
    r_m2 : measurement variance of each input when it is the only one accepted.
    r_joint_m2 : the same when several inputs are accepted (thesis: US 100x more weight); None = r_m2.
    use_fix_covariance : take R from a fix's own (dims x dims or 3 x 3) covariance when it has one.
    gate, gate_distance_m, gate_probability : outlier gate (see module docstring).
    adaptive_window, adaptive_min : covariance matching of each input's R from its last
        ``adaptive_window`` innovations (0: off), once it has ``adaptive_min`` (module docstring).
    bias_inputs, bias_tau_s : inputs whose error has a slowly varying systematic part, estimated as a
        first-order Gauss-Markov state of correlation time ``bias_tau_s`` (module docstring).
    fallback_history : how many previous solutions the both-outliers reset averages (thesis 4).
    reinit_after : consecutive all-rejected epochs before re-initialising (0 disables).
    init_order : which input initialises the filter first (thesis: US).
    """

    inputs: tuple[str, ...] = ("ir", "us")
    dims: int = 2
    motion_model: str = "constant_velocity"
    accel_psd_m2_s3: float = 0.01
    q_step_m2: float = K.FUSION_SIGMA2_M2
    p0_m2: float = K.FUSION_SIGMA2_M2
    p0_velocity_m2_s2: float = K.ROBOT_SPEED_M_S**2
    r_m2: dict = field(default_factory=lambda: {"ir": 0.10**2, "us": 0.03**2})
    r_joint_m2: dict | None = None
    use_fix_covariance: bool = False
    gate: str = "distance"
    gate_distance_m: float = K.FUSION_OUTLIER_DISTANCE_M
    gate_probability: float = 0.99
    adaptive_window: int = 0
    adaptive_min: int = 5
    bias_inputs: tuple[str, ...] = ()
    bias_tau_s: float = 10.0
    fallback_history: int = K.FUSION_FALLBACK_HISTORY
    reinit_after: int = 3
    init_order: tuple[str, ...] = ("us", "ir")

    @classmethod
    def thesis(cls, **overrides) -> FusionConfig:
        """The filter of Eqs. 6.3-6.5: random walk, Q = P0 = 1e-2 I, R_a / R_b, 35 cm gate."""
        s2 = K.FUSION_SIGMA2_M2
        base = dict(motion_model="random_walk", q_step_m2=s2, p0_m2=s2,
                    r_m2={"ir": s2 / 1e2, "us": s2 / 1e2}, r_joint_m2={"ir": s2 / 1e2, "us": s2 / 1e4},
                    gate="distance", gate_distance_m=K.FUSION_OUTLIER_DISTANCE_M, reinit_after=0)
        base.update(overrides)
        return cls(**base)

    def validate(self) -> FusionConfig:
        if self.dims not in (2, 3):
            raise ConfigError("fusion.dims", f"must be 2 or 3, got {self.dims!r}")
        if self.motion_model not in _MODELS:
            raise ConfigError("fusion.motion_model", f"must be one of {_MODELS}, got {self.motion_model!r}")
        if self.gate not in _GATES:
            raise ConfigError("fusion.gate", f"must be one of {_GATES}, got {self.gate!r}")
        if len(set(self.inputs)) != len(self.inputs) or not self.inputs:
            raise ConfigError("fusion.inputs", f"must be distinct names, got {self.inputs!r}")
        for key in ("accel_psd_m2_s3", "q_step_m2", "p0_m2", "p0_velocity_m2_s2", "gate_distance_m"):
            v = getattr(self, key)
            if not np.isfinite(v) or v <= 0:
                raise ConfigError(f"fusion.{key}", f"must be positive, got {v!r}")
        if not 0.0 < self.gate_probability < 1.0:
            raise ConfigError("fusion.gate_probability", f"must be in (0, 1), got {self.gate_probability!r}")
        for table_name in ("r_m2", "r_joint_m2"):
            table = getattr(self, table_name)
            if table is None:
                continue
            for name in self.inputs:
                if name not in table:
                    raise ConfigError(f"fusion.{table_name}.{name}", "missing measurement variance")
                if not np.isfinite(table[name]) or table[name] <= 0:
                    raise ConfigError(f"fusion.{table_name}.{name}", f"must be positive, got {table[name]!r}")
        if self.fallback_history < 1:
            raise ConfigError("fusion.fallback_history", f"must be >= 1, got {self.fallback_history!r}")
        if self.adaptive_window < 0 or self.adaptive_min < 1:
            raise ConfigError("fusion.adaptive_window", f"must be >= 0 (adaptive_min >= 1), got "
                                                        f"{self.adaptive_window!r} / {self.adaptive_min!r}")
        for name in self.bias_inputs:
            if name not in self.inputs:
                raise ConfigError("fusion.bias_inputs", f"{name!r} is not an input ({self.inputs})")
        if len(self.bias_inputs) >= len(self.inputs) and self.bias_inputs:
            raise ConfigError("fusion.bias_inputs", "at least one input must be unbiased (the reference that "
                                                    "makes the biases observable)")
        if not (np.isfinite(self.bias_tau_s) and self.bias_tau_s > 0):
            raise ConfigError("fusion.bias_tau_s", f"must be positive, got {self.bias_tau_s!r}")
        if self.reinit_after < 0:
            raise ConfigError("fusion.reinit_after", f"must be >= 0, got {self.reinit_after!r}")
        for name in self.init_order:
            if name not in self.inputs:
                raise ConfigError("fusion.init_order", f"{name!r} is not an input ({self.inputs})")
        return self

    @property
    def gate_chi2(self) -> float:
        """Mahalanobis gate on d^2: chi-square quantile (9.21 for 99 % and 2 dof)."""
        return float(scipy.stats.chi2.ppf(self.gate_probability, self.dims))

    @property
    def nis_median(self) -> float:
        """Median of the normalised innovation squared of a consistent filter: chi-square median, dims dof."""
        return float(scipy.stats.chi2.median(self.dims))


class PositionFix(NamedTuple):
    """A position input with its own covariance (3 x 3 or dims x dims, m^2; None: the configured R)."""

    position_m: np.ndarray
    covariance: np.ndarray | None = None
    status: str = "ok"


@dataclass(frozen=True)
class FusedEstimate:
    """One epoch of the fusion filter.

    ``status``: ``"no_fix"`` (not initialised yet; position None), ``"init"``, ``"fused"`` (at least
    one input accepted), ``"rejected"`` (the only input was an outlier: the prediction),
    ``"predicted"`` (no input: the prediction), ``"reset"`` (several inputs, all outliers: thesis
    fallback), ``"reinit"`` (re-initialised on a measurement). Positions of
    ``dims`` components; ``covariance`` of the position (dims x dims).
    """

    t_s: float
    position_m: np.ndarray | None
    covariance: np.ndarray | None
    inputs_used: tuple[str, ...]
    inputs_rejected: tuple[str, ...]
    status: str
    reason: str
    velocity_m_s: np.ndarray | None = None

    @property
    def is_fix(self) -> bool:
        return self.status in FIX_STATUSES


class FusionFilter:
    """Kalman filter fusing position fixes from several systems (thesis §6.3.2).

    ``step(t_s, ir_fix=None, us_fix=None)`` per epoch; a fix is None (missing), a position
    array-like (its first ``dims`` components are used), or an object with ``position_m`` (and
    optionally ``covariance`` and ``status``; a status other than "ok" means missing).
    """

    def __init__(self, config: FusionConfig | None = None):
        self.config = (config or FusionConfig()).validate()
        c = self.config
        self.dim_base = c.dims * (2 if c.motion_model == "constant_velocity" else 1)
        self.dim_x = self.dim_base + c.dims * len(c.bias_inputs)
        self.kf = KalmanFilter(dim_x=self.dim_x, dim_z=c.dims)
        order = 2 if c.motion_model == "constant_velocity" else 1
        self._pos_idx = np.arange(c.dims) * order
        self._bias_idx = {name: self.dim_base + c.dims * i + np.arange(c.dims) for i, name in enumerate(c.bias_inputs)}
        H = np.zeros((c.dims, self.dim_x))
        H[np.arange(c.dims), self._pos_idx] = 1.0
        self.kf.H = H
        self._H = {}
        for name in c.inputs:
            Hn = H.copy()
            if name in self._bias_idx:
                Hn[np.arange(c.dims), self._bias_idx[name]] = 1.0
            self._H[name] = Hn
        self._bias_var = {name: None for name in c.bias_inputs}   # stationary variance: the input's stated R
        self.initialised = False
        self.t_s: float | None = None
        self.history: deque = deque(maxlen=c.fallback_history)
        self.counters = {name: {"accepted": 0, "rejected": 0, "missing": 0} for name in c.inputs}
        self.resets = 0
        self.reinits = 0
        self._all_rejected_run = 0
        # covariance matching: per input the last innovations (y, H P^- H^T, R) and the current scale
        self._innovations = {name: deque(maxlen=max(c.adaptive_window, 1)) for name in c.inputs}
        self.r_scale = {name: 1.0 for name in c.inputs}

    # --- helpers ------------------------------------------------------------------------------
    def _parse(self, name, fix):
        """(z (dims,), R or None) of a fix, or None when missing."""
        if fix is None:
            return None
        cov = None
        if hasattr(fix, "position_m"):
            status = getattr(fix, "status", "ok")
            if status not in ("ok", None):
                return None
            cov = getattr(fix, "covariance", None)
            fix = fix.position_m
            if fix is None:
                return None
        z = np.asarray(fix, dtype=float).reshape(-1)
        d = self.config.dims
        if z.size < d or not np.all(np.isfinite(z[:d])):
            raise ConfigError(f"{name}_fix", f"expected a finite position of >= {d} components, got {fix!r}")
        R = None
        if self.config.use_fix_covariance and cov is not None:
            cov = np.asarray(cov, dtype=float)
            if cov.shape in ((d, d), (3, 3)) and np.all(np.isfinite(cov)):
                R = cov[:d, :d]
                if np.linalg.eigvalsh(R).min() <= 0:
                    R = None
        return z[:d], R

    def _r(self, name, joint: bool, own):
        if own is not None:
            R = own
        else:
            table = self.config.r_joint_m2 if (joint and self.config.r_joint_m2 is not None) else self.config.r_m2
            R = table[name] * np.eye(self.config.dims)
        return self.r_scale[name] * R

    def _match_covariance(self, name, y, R_stated) -> None:
        """Covariance matching (module docstring): the scale of ``name``'s R from its last innovations."""
        c = self.config
        if not c.adaptive_window:
            return
        Hn = self._H[name]
        HPH = Hn @ self.kf.P @ Hn.T
        win = self._innovations[name]
        win.append((np.asarray(y, dtype=float).copy(), HPH, np.asarray(R_stated, dtype=float).copy()))
        if len(win) < c.adaptive_min:
            return
        target = c.nis_median

        def median_nis(lam):
            return float(np.median([yy @ np.linalg.solve(hp + lam * rr, yy) for yy, hp, rr in win]))

        if median_nis(1.0) <= target:
            self.r_scale[name] = 1.0
            return
        lo, hi = 1.0, 2.0
        while median_nis(hi) > target and hi < 1e8:
            lo, hi = hi, hi * 2.0
        for _ in range(40):                    # bisection: median NIS decreases monotonically in lambda
            mid = np.sqrt(lo * hi)
            if median_nis(mid) > target:
                lo = mid
            else:
                hi = mid
        self.r_scale[name] = float(hi)

    def _set_state(self, pos):
        """Position ``pos``, velocity 0 and biases 0 with their prior covariances."""
        c = self.config
        x = np.zeros(self.dim_x)
        x[self._pos_idx] = pos
        P = np.zeros((self.dim_x, self.dim_x))
        P[self._pos_idx, self._pos_idx] = c.p0_m2
        for name, idx in self._bias_idx.items():      # biases: zero mean, the input's stated R (else p0)
            B = self._bias_var.get(name)
            P[np.ix_(idx, idx)] = c.p0_m2 * np.eye(c.dims) if B is None else B
        if c.motion_model == "constant_velocity":
            v = self._pos_idx + 1
            P[v, v] = c.p0_velocity_m2_s2
        self.kf.x = x.reshape(-1, 1)
        self.kf.P = P

    def _predict(self, dt):
        c = self.config
        if c.motion_model == "random_walk":
            F = np.eye(self.dim_x)
            Q = c.q_step_m2 * np.eye(self.dim_x)  # per epoch, as Eq. 6.3
        else:
            F = np.eye(self.dim_x)
            F[self._pos_idx, self._pos_idx + 1] = dt
            Q = Q_continuous_white_noise(dim=2, dt=max(dt, 1e-9), spectral_density=c.accel_psd_m2_s3,
                                         block_size=c.dims)
        if self._bias_idx:
            Fb, Qb = np.eye(self.dim_x), np.zeros((self.dim_x, self.dim_x))
            Fb[:self.dim_base, :self.dim_base] = F[:self.dim_base, :self.dim_base]
            Qb[:self.dim_base, :self.dim_base] = Q[:self.dim_base, :self.dim_base]
            psi = float(np.exp(-max(dt, 0.0) / c.bias_tau_s))
            for name, idx in self._bias_idx.items():      # first-order Gauss-Markov, stationary variance B
                B = self._bias_var.get(name)
                B = c.p0_m2 * np.eye(c.dims) if B is None else B
                Fb[np.ix_(idx, idx)] = psi * np.eye(c.dims)
                Qb[np.ix_(idx, idx)] = (1.0 - psi**2) * B
            F, Q = Fb, Qb
        self.kf.predict(F=F, Q=Q)

    def _estimate(self, t_s, used, rejected, status, reason) -> FusedEstimate:
        x = self.kf.x.reshape(-1)
        pos = x[self._pos_idx].copy()
        cov = self.kf.P[np.ix_(self._pos_idx, self._pos_idx)].copy()
        vel = x[self._pos_idx + 1].copy() if self.config.motion_model == "constant_velocity" else None
        self.history.append(pos)
        return FusedEstimate(float(t_s), pos, cov, tuple(used), tuple(rejected), status, reason, vel)

    # --- the filter ---------------------------------------------------------------------------
    def step(self, t_s: float, ir_fix=None, us_fix=None, **fixes) -> FusedEstimate:
        """One epoch: predict to ``t_s``, gate the fixes, update, fall back (Fig. 6.21)."""
        given = dict(fixes)
        if "ir" in self.config.inputs:
            given.setdefault("ir", ir_fix)
        elif ir_fix is not None:
            raise ConfigError("ir_fix", f"'ir' is not an input of this filter ({self.config.inputs})")
        if "us" in self.config.inputs:
            given.setdefault("us", us_fix)
        elif us_fix is not None:
            raise ConfigError("us_fix", f"'us' is not an input of this filter ({self.config.inputs})")
        unknown = set(given) - set(self.config.inputs)
        if unknown:
            raise ConfigError("fixes", f"unknown inputs {sorted(unknown)}; inputs are {self.config.inputs}")
        if not np.isfinite(t_s):
            raise ConfigError("t_s", f"must be finite, got {t_s!r}")
        if self.t_s is not None and t_s < self.t_s:
            raise ConfigError("t_s", f"time went backwards: {t_s} after {self.t_s}")

        meas = {}
        for name in self.config.inputs:
            m = self._parse(name, given.get(name))
            if m is None:
                self.counters[name]["missing"] += 1
            else:
                meas[name] = m

        if not self.initialised:
            first = next((n for n in self.config.init_order if n in meas), None)
            if first is None:
                first = next(iter(meas), None)
            if first is None:
                return FusedEstimate(float(t_s), None, None, (), (), "no_fix", "not initialised: no fix yet")
            self._set_state(meas[first][0])
            self.initialised, self.t_s = True, float(t_s)
            self.counters[first]["accepted"] += 1
            others = [n for n in meas if n != first]
            used, rejected = [first], []
            for n in others:  # the rest go through the gate against the initial state
                ok = self._gate(n, *meas[n], joint=False)
                (used if ok else rejected).append(n)
                self.counters[n]["accepted" if ok else "rejected"] += 1
                if ok:
                    self._update(n, meas[n][0], self._r(n, False, meas[n][1]))
            return self._estimate(t_s, used, rejected, "init", f"initialised on the {first} fix")

        dt = float(t_s) - self.t_s
        self.t_s = float(t_s)
        self._predict(dt)

        # Covariance matching on the innovations against this prediction (all of them: the median is robust).
        for name, (z, own_r) in meas.items():
            stated = own_r if own_r is not None else self._r(name, len(meas) > 1, None) / self.r_scale[name]
            self._match_covariance(name, self._innovation(name, z), stated)
        # Gate every input against the same prediction, then update with the accepted ones.
        accepted, rejected = [], []
        for name, (z, own_r) in meas.items():
            joint = len(meas) > 1
            ok = self._gate(name, z, own_r, joint=joint)
            (accepted if ok else rejected).append(name)
            self.counters[name]["accepted" if ok else "rejected"] += 1
        if accepted:
            self._all_rejected_run = 0
            joint = len(accepted) > 1
            for name in accepted:
                z, own_r = meas[name]
                self._update(name, z, self._r(name, joint, own_r))
            why = "updated with " + " and ".join(accepted)
            if rejected:
                why += "; outliers: " + ", ".join(rejected)
            return self._estimate(t_s, accepted, rejected, "fused", why)
        if not meas:
            return self._estimate(t_s, (), (), "predicted", "no input this epoch: prediction")

        self._all_rejected_run += 1
        if self.config.reinit_after and self._all_rejected_run >= self.config.reinit_after:
            first = next((n for n in self.config.init_order if n in meas), rejected[0])
            self._set_state(meas[first][0])
            self._all_rejected_run = 0
            self.reinits += 1
            return self._estimate(t_s, (first,), tuple(n for n in rejected if n != first), "reinit",
                                  f"every input rejected {self.config.reinit_after} epochs running: "
                                  f"re-initialised on the {first} fix")
        if len(meas) >= 2 and self.history:
            # Thesis fallback: both outliers -> the mean of the previous solutions restarts the filter.
            mean = np.mean(np.array(self.history), axis=0)
            self._set_state(mean)
            self.resets += 1
            return self._estimate(t_s, (), rejected, "reset",
                                  f"all inputs outliers: reset to the mean of the last {len(self.history)} solutions")
        return self._estimate(t_s, (), rejected, "rejected", f"outlier rejected ({', '.join(rejected)}): prediction")

    def _gate(self, name, z, own_r, joint: bool) -> bool:
        c = self.config
        if c.gate == "none":
            return True
        y = self._innovation(name, z)
        far = float(np.linalg.norm(y)) > c.gate_distance_m
        if c.gate == "distance":
            return not far
        Hn = self._H[name]
        S = Hn @ self.kf.P @ Hn.T + self._r(name, joint, own_r)
        d2 = float(y @ np.linalg.solve(S, y))
        unlikely = d2 > c.gate_chi2
        if c.gate == "mahalanobis":
            return not unlikely
        return not (far or unlikely)

    def _innovation(self, name, z) -> np.ndarray:
        """``z - H x`` of input ``name`` (its bias state included)."""
        return np.asarray(z, dtype=float) - (self._H[name] @ self.kf.x).reshape(-1)

    def _update(self, name, z, R) -> None:
        if name in self._bias_idx:
            self._bias_var[name] = np.asarray(R, dtype=float).copy()
        self.kf.update(np.asarray(z, dtype=float).reshape(-1, 1), R=R, H=self._H[name])

    def reset_counters(self):
        for v in self.counters.values():
            v.update(accepted=0, rejected=0, missing=0)
        self.resets = self.reinits = 0



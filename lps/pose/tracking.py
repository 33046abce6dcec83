"""Tightly coupled pose tracker: an extended Kalman filter (filterpy) whose measurements are the image points.

State (12): position t (3, m), velocity (3, m/s), an orientation error ``dtheta`` (3, rad) and the body
angular rate (3, rad/s); constant-velocity model driven by white acceleration noise. The orientation is
multiplicative: ``R = R_ref · Exp(dtheta)`` (receiver frame, :mod:`scipy.spatial.transform`), and after
every prediction and update ``dtheta`` is folded into ``R_ref`` and zeroed — so the filter has no Euler
singularity (a receiver tilted through beta = ±90° is tracked like any other). The measurement of beacon i
is its image point ``h_i(x) = project(b_i; t, R)`` (lps.conventions), with the Jacobian of
:func:`image_jacobian_rotvec`, so one or two beacons still correct the state (a loosely coupled filter
would need a full fix). Fixes report (alpha, beta, gamma) and their covariance, converted at the output.

Process noise. The constant-velocity model's white accelerations (``accel_std_m_s2``,
``ang_accel_std_rad_s2``: the nominal ``Q_t``, ``Q_r``) fit a slow robot; a multirotor at 2 frames/s dashes
and tilts 25° between two frames (4.6 m/s², ~10 rad/s²), and with the nominal noise the filter rejected the
good points, coasted and diverged (drone flight: 32 % of fixes inside the 95 % ellipsoid, 62 % beyond 5σ).
Each step therefore scales them, ``Q = lambda_t Q_t + lambda_r Q_r``, by the maximum-likelihood values
(``>= 1``) given this frame: its own ``ml`` fix (started at the prediction) differs from the prediction by
``d ~ N(0, C_fix + F P F' + Q)`` on the pose block when the model holds (:meth:`PoseTracker._process_scale`;
``last_process_scale``). Without a fix of the frame (fewer than 3 beacons) the nominal noise is kept.
The same likelihood also scales the propagated covariance ``F P F'`` by a fading factor ``mu >= 1``
(``last_prior_scale``): a filter whose prior is more certain than the fixes it meets (the valley, below) is
widened as a whole (Xia, Rao, Ying & Shen 1994, adaptive fading Kalman filter), where inflating the
process noise would have widened mostly the velocity (50 ms of ``Q`` is ~1e-6 of its position block).

Update: the iterated EKF (Gauss-Newton on the MAP cost, Bell & Cathey 1993), started at the prediction and
at the frame's fix, the lower MAP cost winning (the other, when it found another minimum, is enclosed by
the posterior's extent below within the 5-sigma level); the covariance in Joseph form at the solution. The one-step
EKF update linearised at the prediction is wrong by decimetres in the tilt/position valley.

Posterior extent (issue 14). The update's Joseph covariance is the curvature of the MAP cost at its
minimum, and in the tilt/position valley (lps.pose.uncertainty) that is narrower than the posterior's real
extent: carried on, the filter's prior was too sure of its pose, its error wandered along the valley for
~1 s at a time while the covariance claimed decimetres less (20 Hz default deployment: 75.6 % of fixes
inside the 95 % ellipsoid, 6.5 % beyond 5 sigma; per-frame ``ml`` errors are not correlated frame to frame,
the filter's are, 0.98 at 50 ms). The 6-DoF tracker therefore replaces the position block by the extent of
its posterior (:meth:`PoseTracker._posterior_extent`: the profile of the MAP cost -- this frame's
likelihood and the predicted prior -- over the position, traced as lps.pose.uncertainty traces a frame's
likelihood, its chi-square(3) 95 % likelihood-ratio region enclosed) and widens the rotation along the
valley with it (:func:`widen_valley`); the state keeps that covariance, so the next prior is the honest
one. A Gaussian posterior gives back the Joseph covariance: nothing changes where the model is linear
(the level tracker, four beacons determining 4 DoF to centimetres, is left as it is). The frame's fix
enters the filter (initialisation, the process-noise estimate) the same way: its honest position block
with its rotation widened along the valley (:meth:`PoseTracker._fix_covariance`).

Per-point gating: a beacon whose innovation ``nu_i`` (linearised about the better of the two starts, with the
scaled process noise) has ``nu_i.T inv(S_i) nu_i`` above the chi-square(2) 99 % quantile (9.21) is rejected
for that update (a reflection or a wrong correlation peak) and counted in ``PoseTracker.rejections``. The filter is initialised from a closed-form + ML fix (:func:`lps.pose.solve`,
method ``ml``), and re-initialised (with the current pose as the prior) after ``max_rejected_updates``
consecutive updates in which every beacon was rejected.

Time and coasting (issue 14 item 5). A measurement whose time is before the filter's (``dt < 0``) or more
than ``max_coast_s`` after it is not applied: it is answered ``invalid`` ("time jump"), counted in
``time_rejections`` and kept as a candidate new epoch; the state is untouched, so one far-future or
backwards stamp costs that message only. When ``restart_after`` consecutive rejected measurements agree with
each other (increasing, spaced by at most ``max_coast_s``) the source has restarted or resumed after a long
gap: the filter re-initialises from the latest one (``restarts``). :meth:`reset` does it at once (a
``frame_seq`` that restarts, a new epoch known to the caller). Without an accepted beacon the filter only
predicts — its covariance grows with the process noise — and ``max_coast_s`` (default 1 s) after the last
accepted measurement it answers ``no_fix`` and drops the state: the next measurement initialises it again.

Cost (issue 15). The hot loops -- the iterated update, the scale grid, the gate, the profile of the posterior
and the covariance algebra -- run as compiled kernels (:mod:`lps.pose._track_kernels`, ``backend = "numba"``);
``PoseTracker.backend = "numpy"`` keeps the reference they are tested against (tests/test_track_kernels.py):
the same gate decisions and scales, positions within 1e-6 m over 30 updates and 3.3e-6 m over the 402 frames
of a 20 s realtime-20hz recording (both stop converged, ~1e-6 standard deviations apart). Replayed on such a
recording (thread CPU per update, same machine and load): 6-DoF 14.6 -> 2.0 ms, level 5.8 -> 1.0 ms.

A level tracker does not update from a frame whose level fix the level model's goodness-of-fit test rejects
(:func:`lps.pose._result.level_test`, a tilted receiver, issue 14): it coasts on its prediction (status ``ok``,
the covariance growing) and turns ``no_fix`` after ``max_coast_s`` without an update. On a receiver not
declared level (``attitude="free"``, :data:`lps.pose._result.ATTITUDES`) a level tracker answers every
update ``no_fix`` (:data:`lps.pose._result.NOT_DECLARED_LEVEL`) and holds no state.

``level=True`` is the thesis' robot case (a receiver kept level, alpha = beta = 0): the body-x and body-y
parts of ``dtheta`` and of the rate hold zero variance and no process noise (``R_ref = Rz(gamma)``, so
body z is world z), and the filter tracks (x, y, z, gamma) only — the
4-DoF problem that four coplanar beacons 3.4 m away determine to centimetres, where the full 6-DoF pose is
uncertain by decimetres (the alpha-x / beta-y trade-off). Initialised from ``ml`` with ``{"level": True}``.
"""

from __future__ import annotations

import math

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from scipy.stats import chi2

from lps.conventions import euler_from_rotation, project, rotation_from_euler, wrap_angle
from lps.errors import LpsError
from lps.pose import _track_kernels as _tk
from lps.pose._result import PoseResult, level_rejected, no_fix, reprojection_rms_mm
from lps.pose.crb import information_matrices
from lps.pose.ml import _right_jacobian

__all__ = ["GATE_CHI2_2DOF_99", "PoseTracker", "image_jacobian_rotvec", "widen_valley"]

GATE_CHI2_2DOF_99 = float(chi2.ppf(0.99, 2))  # 9.21
_POSE = [0, 1, 2, 6, 7, 8]  # state indices of (x, y, z, dtheta)
_TILT = [6, 7, 9, 10]       # body-x, body-y parts of dtheta and of the rate (held at zero by a level tracker)
_POSE_IX = np.ix_(_POSE, _POSE)
_TILT_IX = np.ix_(_TILT, _TILT)
_POS3, _ROT3 = np.arange(3), np.array([6, 7, 8])
_EPS = 1e-7                 # finite-difference step (rad) of the Euler <-> dtheta conversions
MAX_PROCESS_SCALE = 1e6     # upper bound of the estimated process-noise scale (numerical guard only)
PROFILE_MAX_ITER = 15      # Levenberg-Marquardt iterations of the posterior's profile (lps.pose.uncertainty: 10)
PROFILE_COST_TOL = 1e-4    # stop when no point's MAP cost fell by more (chi-square units; the 95 % level is 7.8)
_HI = float(np.log(MAX_PROCESS_SCALE))
_COARSE_AXIS = np.unique(np.clip(np.arange(-_HI, _HI + 0.5, 1.0), 0.0, _HI))   # the scale grid's first pass
IEKF_MAX_ITER = 100         # Gauss-Newton iterations of the iterated update (a cap; it stops when converged)


def _sorted_unique(a: np.ndarray) -> np.ndarray:
    """``np.unique`` of an array that is already sorted (a clipped ``arange``), without the sort."""
    return a[np.concatenate([[True], a[1:] != a[:-1]])]


def _exp(w) -> np.ndarray:
    """Rodrigues' formula for one rotation vector (scalar maths: a scipy Rotation per call cost ~45 us,
    called ~40 times per update)."""
    x, y, z = (float(v) for v in np.asarray(w, dtype=float).reshape(3))
    th2 = x * x + y * y + z * z
    if th2 < 1e-12:
        a, b = 1.0 - th2 / 6.0, 0.5 - th2 / 24.0
    else:
        th = math.sqrt(th2)
        a, b = math.sin(th) / th, (1.0 - math.cos(th)) / th2
    K = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + a * K + b * (K @ K)


def _log(R) -> np.ndarray:
    """Rotation vector of one rotation matrix: scipy's ``Rotation.from_matrix(R).as_rotvec()`` written out in
    scalar maths (the same quaternion branch and series; a scipy object per call cost ~0.7 ms of an update)."""
    m = np.asarray(R, dtype=float).tolist()
    dec = (m[0][0], m[1][1], m[2][2], m[0][0] + m[1][1] + m[2][2])
    c = max(range(4), key=lambda i: (dec[i], -i))      # argmax, the first of equal ones
    q = [0.0, 0.0, 0.0, 0.0]
    if c != 3:
        i, j, k = c, (c + 1) % 3, (c + 2) % 3
        q[i] = 1.0 - dec[3] + 2.0 * m[i][i]
        q[j] = m[j][i] + m[i][j]
        q[k] = m[k][i] + m[i][k]
        q[3] = m[k][j] - m[j][k]
    else:
        q = [m[2][1] - m[1][2], m[0][2] - m[2][0], m[1][0] - m[0][1], 1.0 + dec[3]]
    n = math.sqrt(sum(v * v for v in q))
    x, y, z, w = (v / n for v in q)
    if w < 0:
        x, y, z, w = -x, -y, -z, -w
    angle = 2.0 * math.atan2(math.sqrt(x * x + y * y + z * z), w)
    scale = (2.0 + angle * angle / 12.0 + 7.0 * angle ** 4 / 2880.0 if angle <= 1e-3
             else angle / math.sin(angle / 2.0))
    return np.array([scale * x, scale * y, scale * z])


def _skew_batch(w: np.ndarray) -> np.ndarray:
    """Cross-product matrices (n, 3, 3) of rotation vectors (n, 3)."""
    K = np.zeros(w.shape[:1] + (3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    return K


def _exp_batch(w: np.ndarray) -> np.ndarray:
    """Rodrigues' formula for rotation vectors (n, 3): (n, 3, 3)."""
    th2 = np.einsum("ni,ni->n", w, w)
    th = np.sqrt(th2)
    small = th2 < 1e-12
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th2 / 6.0, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(ths)) / ths**2)
    K = _skew_batch(w)
    return np.eye(3)[None] + a[:, None, None] * K + b[:, None, None] * (K @ K)


def _right_jacobian_batch(w: np.ndarray) -> np.ndarray:
    """The right Jacobian of SO(3) (lps.pose.ml._right_jacobian) for rotation vectors (n, 3)."""
    th2 = np.einsum("ni,ni->n", w, w)
    th = np.sqrt(th2)
    small = th < 1e-6
    ths = np.where(small, 1.0, th)
    a = np.where(small, 0.5, (1.0 - np.cos(ths)) / ths**2)
    b = np.where(small, 1.0 / 6.0, (ths - np.sin(ths)) / ths**3)
    K = _skew_batch(w)
    return np.eye(3)[None] - a[:, None, None] * K + b[:, None, None] * (K @ K)


def image_jacobian_rotvec(beacons_m, position_m, R, h_ap_mm: float) -> np.ndarray:
    """Jacobian ``d p_i / d (t, dtheta)`` of every image point at ``R · Exp(dtheta)``, dtheta = 0; (N, 2, 6).

    With ``q = Rᵀ(b − t)`` (receiver frame), ``dq/dt = −Rᵀ`` and ``dq/d(dtheta) = [q]×`` (the cross-product
    matrix of q); ``p = −h_ap (q_x, q_y) / q_z`` as in lps.conventions.project.
    """
    b = np.atleast_2d(np.asarray(beacons_m, dtype=float))
    R = np.asarray(R, dtype=float)
    q = (b - np.asarray(position_m, dtype=float)) @ R
    X, Y, Z = q[:, 0], q[:, 1], q[:, 2]
    dp_dq = np.zeros((len(b), 2, 3))
    dp_dq[:, 0, 0] = dp_dq[:, 1, 1] = 1.0
    dp_dq[:, 0, 2], dp_dq[:, 1, 2] = -X / Z, -Y / Z
    dp_dq *= (-h_ap_mm / Z)[:, None, None]
    dq = np.zeros((len(b), 3, 6))
    dq[:, :, :3] = -R.T[None]
    dq[:, 0, 4], dq[:, 0, 5] = -Z, Y          # [q]x = [[0, -Z, Y], [Z, 0, -X], [-Y, X, 0]]
    dq[:, 1, 3], dq[:, 1, 5] = Z, -X
    dq[:, 2, 3], dq[:, 2, 4] = -Y, X
    return dp_dq @ dq


def widen_valley(P, C_tt_new, pos=(0, 1, 2), rot=(6, 7, 8)) -> np.ndarray:
    """``P`` with its position block replaced by ``C_tt_new`` along the position/rotation valley.

    ``t' = M t`` with ``M = chol(C_tt_new) chol(P_tt)^-1``, and the rotation moved with it along its
    regression on the position, ``r' = r + K (M - I) t``, ``K = P_rt P_tt^-1``: the rotation's regression
    on the position (``K``, the valley's slope: a receiver displaced sideways by ``d`` is tilted back by
    ~``d / h``) and its residual covariance (``P_rr - K P_tr``) are kept, so a position valley widened to
    the likelihood's extent is the same valley, with its tilt widened with it. (Replacing the position
    block alone, rotation kept, cut that slope by ``M``: a fix displaced along its valley then looked like a
    rotation ``M`` times too large.) Other states keep their covariance with the rotation and are carried
    with the position (``T P T.T``). Equal to ``P`` when ``C_tt_new = P_tt``.
    """
    P = np.asarray(P, float)
    pos, rot = list(pos), list(rot)
    A = 0.5 * (P[np.ix_(pos, pos)] + P[np.ix_(pos, pos)].T)
    La = np.linalg.cholesky(A)
    Lb = np.linalg.cholesky(0.5 * (C_tt_new + np.asarray(C_tt_new).T))
    M = Lb @ np.linalg.inv(La)
    K = np.linalg.solve(A, P[np.ix_(pos, rot)]).T
    T = np.eye(P.shape[0])
    T[np.ix_(pos, pos)] = M
    T[np.ix_(rot, pos)] = K @ (M - np.eye(len(pos)))
    out = T @ P @ T.T
    return 0.5 * (out + out.T)


def _euler_rates(R) -> np.ndarray | None:
    """d(alpha, beta, gamma) / d(dtheta) at R in closed form: the inverse of :func:`_dtheta_rates`' matrix,
    ``[[1, sa sb/cb, ca sb/cb], [0, ca, -sa], [0, sa/cb, ca/cb]]`` (from ``R``: ``cb = hypot(r21, r22)``,
    ``(sa, ca) = (r21, r22) / cb``, ``sb = -r20``); None within 1e-3 rad of beta = ±90° (gimbal lock, where
    the central differences of :func:`_euler_of_dtheta` are used)."""
    (_, _, _), (_, _, _), (r20, r21, r22) = np.asarray(R, dtype=float).tolist()
    cb = math.hypot(r21, r22)
    if not cb > 1e-3:
        return None
    sb = -r20
    return np.array([[1.0, r21 * sb / cb**2, r22 * sb / cb**2], [0.0, r22 / cb, -r21 / cb],
                     [0.0, r21 / cb**2, r22 / cb**2]])


def _dtheta_rates(angles) -> np.ndarray:
    """d(dtheta) / d(alpha, beta, gamma) in closed form: the body angular rate of ``R = Rz(gamma) Ry(beta)
    Rx(alpha)`` is ``omega = [[1, 0, -sb], [0, ca, sa cb], [0, -sa, ca cb]] (alpha', beta', gamma')``
    (the derivative :func:`_dtheta_of_euler` takes by central differences)."""
    a, b, _ = (float(v) for v in np.asarray(angles, dtype=float).reshape(3))
    sa, ca, sb, cb = math.sin(a), math.cos(a), math.sin(b), math.cos(b)
    return np.array([[1.0, 0.0, -sb], [0.0, ca, sa * cb], [0.0, -sa, ca * cb]])


def _euler_of_dtheta(R) -> np.ndarray:
    """d(alpha, beta, gamma) / d(dtheta) at R (3, 3), by central differences (singular only at beta = ±90°)."""
    J = np.zeros((3, 3))
    for i in range(3):
        e = np.zeros(3)
        e[i] = _EPS
        J[:, i] = wrap_angle(euler_from_rotation(R @ _exp(e)) - euler_from_rotation(R @ _exp(-e))) / (2 * _EPS)
    return J


def _dtheta_of_euler(angles) -> np.ndarray:
    """d(dtheta) / d(alpha, beta, gamma) at the given Euler angles (3, 3)."""
    R = rotation_from_euler(*angles)
    J = np.zeros((3, 3))
    for i in range(3):
        e = np.zeros(3)
        e[i] = _EPS
        up = _log(R.T @ rotation_from_euler(*(np.asarray(angles) + e)))
        dn = _log(R.T @ rotation_from_euler(*(np.asarray(angles) - e)))
        J[:, i] = (up - dn) / (2 * _EPS)
    return J


class PoseTracker:
    """EKF over (position, velocity, angles, angular rates) updated directly from image points.

    Parameters
    ----------
    h_ap_mm : aperture height (mm).
    accel_std_m_s2 : white-noise acceleration (process noise) per axis.
    ang_accel_std_rad_s2 : white-noise angular acceleration per angle.
    init_velocity_std_m_s, init_rate_std_rad_s : initial uncertainty of the rates (the fix gives none).
    max_rejected_updates : consecutive all-rejected updates before re-initialising from a fresh fix.
    level : track a level receiver (alpha = beta = 0 held exactly; module docstring).
    attitude : the receiver's declared attitude, "level" or "free" (:func:`lps.pose.solve`): a level tracker on
        a "free" receiver answers ``no_fix``.

    Examples
    --------
    >>> import numpy as np
    >>> from lps.conventions import project
    >>> b = np.array([[1.33, 0.66, 3.4], [1.33, 1.33, 3.4], [0.66, 1.33, 3.4], [0.66, 0.66, 3.4]])
    >>> trk = PoseTracker(2.6)
    >>> for k in range(5):
    ...     r = trk.update(0.1 * k, b, project(b, [0.5 + 0.01 * k, 0.8, 0.0], np.eye(3), 2.6), 1e-3)
    >>> r.status, np.round(r.position_m, 2).tolist()  # the constant-velocity filter lags a little
    ('ok', [0.54, 0.8, 0.0])
    """

    #: "numba": the compiled kernels of :mod:`lps.pose._track_kernels` (the default); "numpy": the reference
    #: implementation they are tested against (tests/test_track_kernels.py), the same numbers to rounding.
    backend = "numba"

    def __init__(self, h_ap_mm: float, accel_std_m_s2: float = 0.5, ang_accel_std_rad_s2: float = 0.5,
                 init_velocity_std_m_s: float = 0.5, init_rate_std_rad_s: float = 0.5,
                 max_rejected_updates: int = 3, level: bool = False, max_coast_s: float = 1.0,
                 restart_after: int = 2, attitude: str = "level"):
        from lps.pose._result import check_attitude

        self.h_ap_mm = float(h_ap_mm)
        self.level = bool(level)
        self.attitude = check_attitude(attitude, "attitude")
        self.accel_var = float(accel_std_m_s2) ** 2
        self.ang_accel_var = float(ang_accel_std_rad_s2) ** 2
        self.init_velocity_var = float(init_velocity_std_m_s) ** 2
        self.init_rate_var = float(init_rate_std_rad_s) ** 2
        self.max_rejected_updates = int(max_rejected_updates)
        self.ekf: ExtendedKalmanFilter | None = None
        self.R_ref = np.eye(3)        # the orientation dtheta is relative to (module docstring)
        self.t_s: float | None = None
        self.rejections = 0           # beacons rejected by the gate, in total
        self.last_process_scale = (1.0, 1.0)   # (lambda_t, lambda_r) of the last step (module docstring)
        self.last_prior_scale = 1.0            # mu, the prior's fading factor of the last step
        self.last_rejected: list[int] = []
        self._all_rejected_run = 0
        if not (np.isfinite(max_coast_s) and max_coast_s > 0):
            raise ValueError(f"max_coast_s must be finite and > 0, got {max_coast_s!r}")
        self.max_coast_s = float(max_coast_s)
        self.restart_after = max(1, int(restart_after))
        self.t_meas_s: float | None = None   # time of the last accepted measurement
        self.time_rejections = 0          # measurements refused for their time stamp
        self.restarts = 0                 # re-initialisations on a new epoch
        self.coast_expiries = 0           # states dropped after max_coast_s without a measurement
        self._pending: list[float] = []   # times of the rejected measurements (a candidate new epoch)

    def reset(self) -> None:
        """Forget the state (a restarted source); the next measurement initialises the filter."""
        self.ekf = None
        self.t_s = self.t_meas_s = None
        self._pending = []
        self._all_rejected_run = 0

    @property
    def initialised(self) -> bool:
        return self.ekf is not None

    # -- model --------------------------------------------------------------------------------
    def _F_Q(self, dt: float):
        """Constant-velocity transition and white-acceleration process noise over ``dt``."""
        F = np.eye(12)
        Q = np.zeros((12, 12))
        q11, q12, q22 = dt**4 / 4, dt**3 / 2, dt**2
        for base, var in ((0, self.accel_var), (6, self.ang_accel_var)):
            i = np.arange(base, base + 3)
            F[i, i + 3] = dt
            Q[i, i], Q[i, i + 3], Q[i + 3, i], Q[i + 3, i + 3] = q11 * var, q12 * var, q12 * var, q22 * var
        if self.level:                 # alpha, beta and their rates stay exactly zero
            Q[_TILT_IX] = 0.0
        return F, Q

    def _pose(self, x):
        x = np.asarray(x).ravel()
        return x[0:3], self.R_ref @ _exp(x[6:9])

    def _fold(self) -> None:
        """Move dtheta into R_ref (the reset of a multiplicative EKF; the covariance is kept)."""
        x = self.ekf.x
        if np.any(x[6:9, 0]):
            self.R_ref = self.R_ref @ _exp(x[6:9, 0])
            x[6:9, 0] = 0.0
        if self.level:           # keep R_ref exactly Rz(gamma)
            g = float(np.arctan2(self.R_ref[1, 0], self.R_ref[0, 0]))
            self.R_ref = rotation_from_euler(0.0, 0.0, g)

    def _pose_covariance(self, R) -> np.ndarray:
        """(6, 6) covariance of (position, alpha, beta, gamma) from the state's (t, dtheta) block."""
        T = np.eye(6)
        J = _euler_rates(R) if self.backend == "numba" else None
        T[3:, 3:] = _euler_of_dtheta(R) if J is None else J
        C = T @ self.ekf.P[_POSE_IX] @ T.T
        if self.level:
            C[3:5, :] = 0.0
            C[:, 3:5] = 0.0
        return C

    def _initialise(self, t_s, beacons_m, image_points_mm, sigma_mm, prior=None, noise_dof=None) -> PoseResult:
        from lps.pose import solve  # the front door imports this module's package

        fix = solve(beacons_m, image_points_mm, self.h_ap_mm, method="ml", sigma_mm=sigma_mm, prior=prior,
                    constraints={"level": True} if self.level else None, noise_dof=noise_dof)
        if not fix.has_pose:
            self.ekf = None
            return fix
        ekf = ExtendedKalmanFilter(dim_x=12, dim_z=2)
        x = np.zeros(12)
        x[0:3] = fix.position_m
        ekf.x = x.reshape(12, 1)
        self.R_ref = np.asarray(fix.R, dtype=float).copy()
        P = np.diag([0.1**2] * 3 + [self.init_velocity_var] * 3 + [0.1**2] * 3 + [self.init_rate_var] * 3)
        if fix.covariance is not None:
            C = self._fix_covariance(np.asarray(beacons_m, float), sigma_mm, fix)
            P[_POSE_IX] = 0.5 * (C + C.T) + np.diag([1e-12] * 6)
        if self.level:
            P[_TILT, :] = 0.0
            P[:, _TILT] = 0.0
        ekf.P = P
        self.ekf, self.t_s = ekf, float(t_s)
        self.t_meas_s = float(t_s)
        self._pending = []
        self._all_rejected_run = 0
        self.last_rejected = []
        if self.level:
            self._fold()
        return PoseResult(status=fix.status, position_m=fix.position_m, R=fix.R, rotation_rad=fix.rotation_rad,
                          covariance=self._pose_covariance(self.R_ref),
                          reason=("initialised from an ml fix" + (f"; {fix.reason}" if fix.reason else "")),
                          used=fix.used, residual_rms_mm=fix.residual_rms_mm, method="ekf",
                          alternatives=fix.alternatives)

    def _fix_covariance(self, b, sigma_mm, fix) -> np.ndarray:
        """(6, 6) covariance of a fix in the filter's (t, dtheta) coordinates at ``fix.R``, its rotation
        widened along the position valley with its position block (:func:`widen_valley`).

        A 6-DoF fix's covariance is honest in its position block (the likelihood's extent,
        lps.pose.uncertainty) but keeps the Laplace rotation block, so the tilt that goes with a
        displacement along the valley looks ``M`` times too unlikely; the filter would start (or estimate
        its process noise) from a pose whose position is uncertain by decimetres but whose tilt is known
        to a fraction of a degree. The Laplace covariance at the fix, ``inv(G.T W G)`` (``G``:
        :func:`image_jacobian_rotvec` of the used beacons), is widened to the fix's position block instead.
        A level fix has no valley: its covariance is only converted.
        """
        T = np.eye(6)
        T[3:, 3:] = (_dtheta_rates(fix.rotation_rad) if self.backend == "numba" else
                     _dtheta_of_euler(fix.rotation_rad))
        Cf = T @ np.asarray(fix.covariance, float) @ T.T
        if self.level or fix.used is None:
            return Cf
        used = np.asarray(fix.used, bool)
        s = np.asarray(sigma_mm, float)
        if s.shape[:1] == (len(b),) and s.ndim >= 1:
            s = s[used]
        try:
            W = information_matrices(s, int(used.sum()))
            G = image_jacobian_rotvec(b[used], fix.position_m, fix.R, self.h_ap_mm)
            L = np.linalg.inv(np.einsum("nai,nab,nbj->ij", G, W, G))
            return self._widen(L, Cf[:3, :3], _POS3, _POS3 + 3)
        except (np.linalg.LinAlgError, LpsError):
            return Cf

    def _widen(self, P, C_tt_new, pos, rot) -> np.ndarray:
        """:func:`widen_valley` (compiled with the numba backend; LinAlgError where its Cholesky fails)."""
        if self.backend != "numba":
            return widen_valley(P, C_tt_new, pos=pos, rot=rot)
        out, ok = _tk.widen_valley_k(np.ascontiguousarray(P, dtype=float),
                                     np.ascontiguousarray(C_tt_new, dtype=float), pos, rot)
        if not ok:
            raise np.linalg.LinAlgError("widen_valley: a position block is not positive definite")
        return out

    def _pinv(self, P) -> np.ndarray:
        """``pinv(P)`` of a covariance (hermitian); the numba backend inverts its positive definite block
        (:func:`lps.pose._track_kernels.psd_inverse`: a level tracker's held rows are exact zeros), falling
        back to ``pinv`` when that block is not positive definite."""
        if self.backend == "numba":
            Pi, ok = _tk.psd_inverse(np.ascontiguousarray(P, dtype=float))
            if ok:
                return Pi
        return np.linalg.pinv(0.5 * (P + P.T), hermitian=True)

    def _state_delta(self, t, R) -> np.ndarray:
        """The 12-state vector whose pose is ``(t, R)`` (dtheta relative to R_ref), other states as now."""
        x = self.ekf.x.ravel().copy()
        x[0:3] = t
        x[6:9] = _log(self.R_ref.T @ np.asarray(R, float))
        return x

    def _process_scale(self, P0, Qs, t_pred, R_pred, fix, b, sigma_mm) -> tuple[float, float, float]:
        """The scales ``(lambda_t, lambda_r, mu) >= 1`` of this step (module docstring, "Process noise").

        The frame's own fix ``(t_f, R_f)`` with its covariance ``C_f`` (:meth:`_fix_covariance`) differs from
        the prediction by ``d = (t_f - t_pred, Log(R_pred' R_f))``, distributed as
        ``N(0, C_f + mu P0 + lambda_t Q_t + lambda_r Q_r)`` (pose blocks) when the motion model with the
        translational and rotational process noises ``Q_t``, ``Q_r`` and the propagated covariance ``P0``
        scaled so holds; the scales are the maximum-likelihood values of that three-parameter family (a
        coarse-to-fine grid over their logarithms), at least 1 (the nominal model). ``mu`` is the fading
        factor of the prior (Xia et al. 1994's adaptive fading filter): a prior more certain than the fixes
        it meets is widened as a whole, where the process noise would widen mostly the velocity.
        """
        if fix is None:
            return 1.0, 1.0, 1.0
        d = np.concatenate([np.asarray(fix.position_m, float) - t_pred,
                            _log(R_pred.T @ np.asarray(fix.R, float))])
        try:
            Cf = self._fix_covariance(b, sigma_mm, fix)
        except Exception:   # noqa: BLE001 - a gimbal-locked fix: no scale estimate from it
            return 1.0, 1.0, 1.0
        Bp = P0[_POSE_IX]
        Bs = [Q[_POSE_IX] for Q in Qs] + [Bp]
        A = Cf
        keep = np.diag(Cf) + sum(np.diag(B) for B in Bs) > 0   # a level tracker's fixed tilt rows are all zero
        A, d = np.ascontiguousarray(A[np.ix_(keep, keep)]), np.ascontiguousarray(d[keep])
        Bs = np.array([B[np.ix_(keep, keep)] for B in Bs])
        m = len(Bs)

        def nll(log_lams: np.ndarray) -> np.ndarray:
            """-2 log-likelihood (less a constant) at each row of log-scales (k, m), vectorised."""
            if self.backend == "numba":
                return _tk.nll_grid(A, Bs, d, np.ascontiguousarray(log_lams, dtype=float))
            lam = np.exp(log_lams)
            S = A[None] + np.einsum("km,mij->kij", lam, Bs)
            sign, logdet = np.linalg.slogdet(S)
            with np.errstate(all="ignore"):
                q = np.einsum("i,kij,j->k", d, np.linalg.inv(S), d)
            out = logdet + q
            return np.where((sign > 0) & np.isfinite(out), out, np.inf)

        # The maximum over a deterministic coarse-to-fine grid of the log-scales (steps 1 then 1/4, i.e. the
        # scales to 13 %; 16^3 + 9^3 points): a smooth, path-free function of the frame — a quasi-Newton search
        # cost ~140 ms per update and its path moved with the fix's last bits. The compiled backend factorises
        # the product grid per (lambda_r, mu) pair (lps.pose._track_kernels.nll_axes): the same values.
        hi = np.log(MAX_PROCESS_SCALE)
        n0 = nll(np.zeros((1, m)))[0]
        if not np.isfinite(n0):
            return (1.0,) * m
        best = np.zeros(m)
        for step, half in ((1.0, hi), (0.25, 1.0)):
            axes = ([_COARSE_AXIS] * m if step == 1.0 else
                    [_sorted_unique(np.clip(np.arange(c - half, c + half + step / 2, step), 0.0, hi)) for c in best])
            if self.backend == "numba" and m == 3:
                vals = _tk.nll_axes(A, Bs[0], Bs[1], Bs[2], d, *axes).reshape(-1)
                if step == 1.0:
                    vals = np.append(vals, nll(np.full((1, m), hi)))
                k = int(np.argmin(vals))
                if np.isfinite(vals[k]) and vals[k] <= n0:
                    shape = tuple(len(a) for a in axes)
                    best = (np.full(m, hi) if k == int(np.prod(shape)) else
                            np.array([a[i] for a, i in zip(axes, np.unravel_index(k, shape))]))
                continue
            grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, m)
            if step == 1.0:
                grid = np.vstack([grid, [[hi] * m]])
            vals = nll(grid)
            k = int(np.argmin(vals))
            if np.isfinite(vals[k]) and vals[k] <= n0:
                best = grid[k]
        return tuple(float(v) for v in np.exp(best))

    def _iterated_update(self, bi, zi, Rm, starts) -> bool:
        """Iterated EKF update (Gauss-Newton on the MAP cost, Bell & Cathey 1993, each step halved until the
        cost does not rise) from each start, iterated to convergence; the lowest MAP cost wins. Sets the state and the Joseph-form covariance at the solution; False when the
        innovation covariance is singular."""
        ekf = self.ekf
        x_pred = ekf.x.ravel().copy()
        P = ekf.P
        n = len(bi)
        Rz = np.zeros((2 * n, 2 * n))
        for m in range(n):
            Rz[2 * m:2 * m + 2, 2 * m:2 * m + 2] = Rm[m]
        try:
            Pi = self._pinv(P)
            Wz = np.linalg.inv(Rz)
        except np.linalg.LinAlgError:
            return False
        z = zi.reshape(-1)

        def map_cost(x):
            r = z - project(bi, x[0:3], self.R_ref @ _exp(x[6:9]), self.h_ap_mm).reshape(-1)
            dx = x - x_pred
            return float(r @ Wz @ r + dx @ Pi @ dx) if np.all(np.isfinite(r)) else np.inf

        def linearise(x):
            t, R = x[0:3], self.R_ref @ _exp(x[6:9])
            h = project(bi, t, R, self.h_ap_mm).reshape(-1)
            H = np.zeros((2 * n, 12))
            G = image_jacobian_rotvec(bi, t, R, self.h_ap_mm).reshape(-1, 6)
            H[:, _POSE] = G
            H[:, 6:9] = G[:, 3:] @ _right_jacobian(x[6:9])
            S = H @ P @ H.T + Rz
            K = np.linalg.solve(S, H @ P).T
            return h, H, K

        best = None
        sols = []
        if self.backend == "numba":
            P_c = np.ascontiguousarray(P, dtype=float)
            Pi_c, bi_c = np.ascontiguousarray(Pi), np.ascontiguousarray(bi, dtype=float)
            z_c, R_ref = np.ascontiguousarray(z, dtype=float), np.ascontiguousarray(self.R_ref)
        for ts, Rs in starts:
            x = self._state_delta(ts, Rs)
            x[[3, 4, 5, 9, 10, 11]] = x_pred[[3, 4, 5, 9, 10, 11]]
            if self.backend == "numba":
                status, x, c, H, K = _tk.iekf_solve(bi_c, z_c, Wz, Rz, P_c, Pi_c, x_pred, x, R_ref,
                                                    self.h_ap_mm, IEKF_MAX_ITER)
                if status == 1:
                    continue
                if status == 2:
                    return False
                sols.append((c, x[0:3].copy()))
                if best is None or c < best[0]:
                    best = (c, x, H, K)
                continue
            c = map_cost(x)
            if not np.isfinite(c):
                continue
            try:
                for _ in range(IEKF_MAX_ITER):
                    h, H, K = linearise(x)
                    step = x_pred + K @ (z - h - H @ (x_pred - x)) - x     # the Gauss-Newton step
                    a = 1.0
                    while a > 1e-6:         # halve it until the MAP cost does not rise (the flat valley)
                        c_new = map_cost(x + a * step)
                        if c_new <= c:
                            break
                        a *= 0.5
                    if a <= 1e-6:
                        break
                    x, c_prev, c = x + a * step, c, c_new
                    if np.max(np.abs(a * step)) < 1e-12 or c_prev - c <= 1e-12 * max(c, 1.0):
                        break
                h, H, K = linearise(x)
            except np.linalg.LinAlgError:
                return False
            sols.append((c, x[0:3].copy()))
            if best is None or c < best[0]:
                best = (c, x, H, K)
        if best is None:
            return False
        c_best, x, H, K = best
        # the other local minima the starts reached: (position, MAP-cost rise), enclosed by the extent
        others = [(t, c - c_best) for c, t in sols if c > c_best]
        IKH = np.eye(12) - K @ H
        ekf.x = x.reshape(12, 1)
        ekf.P = IKH @ P @ IKH.T + K @ Rz @ K.T
        if not self.level:
            try:
                C_tt = self._posterior_extent(bi, zi, np.linalg.inv(Rm), x, x_pred, P, others)
                if C_tt is not None:
                    ekf.P = self._widen(ekf.P, C_tt, _POS3, _ROT3)
            except (np.linalg.LinAlgError, ValueError):
                pass
        self._fold()
        return True

    def _posterior_extent(self, bi, zi, Wm, x_map, x_pred, P, others=()) -> np.ndarray | None:
        """The posterior's position covariance covering its likelihood-ratio region (module docstring,
        "Posterior extent"); None when the profile is not usable.

        The profile of the MAP cost ``c(t, theta) = sum_i r_i.T W_i r_i + d.T Pp^-1 d`` (``d`` the pose's
        deviation from the prediction, ``Pp`` the predicted pose block: minimising over the velocities and
        rates, which enter the cost only through the Gaussian prior, leaves the marginal) over the position,
        traced as :func:`lps.pose.uncertainty.profile_position_covariance` traces a frame's likelihood: rays
        along the two widest directions of the filter's Laplace covariance, at fixed multiples of its radii,
        the third position direction and the rotation optimised at every point (Levenberg-Marquardt,
        vectorised over the points); the covariance is the scatter of the chi-square(3) 95 % boundary,
        enlarged to enclose it and the other local minimum ``others`` (position, cost rise) the update's
        second start reached, within the 5-sigma level (``_profile_finish``, as a fix encloses its twin).
        For a Gaussian posterior it is the Laplace covariance.
        """
        from lps.pose.uncertainty import _profile_plan

        Pp = P[_POSE_IX]
        Ppi = self._pinv(Pp)
        tp, thp = x_pred[0:3], x_pred[6:9]
        plan = _profile_plan(x_map[0:3], self.ekf.P[:3, :3])
        T0, Vs = plan["T"], plan["Vs"]            # (n, 3) ray points, (3, 1) the optimised position direction
        npt, kv = len(T0), Vs.shape[1]
        z = np.asarray(zi, float)
        b = np.asarray(bi, float)

        Lw = np.swapaxes(np.linalg.cholesky(Wm), 1, 2)              # Lw.T Lw = W: whitened residuals
        lp, Vp = np.linalg.eigh(0.5 * (Ppi + Ppi.T))
        Lp = np.sqrt(np.clip(lp, 0.0, None))[:, None] * Vp.T         # Lp.T Lp = Pp^-1
        Jd = np.zeros((6, kv + 3))
        Jd[:3, :kv] = Vs
        Jd[3:, kv:] = np.eye(3)
        LJd = Lp @ Jd

        def cost_jac(u, want_jac=True):
            """MAP cost (n,) at the points' parameters u = (position along Vs, rotation vector); with the
            Gauss-Newton normal matrix (n, m, m) and gradient half (n, m) of the whitened residuals."""
            t = T0 + u[:, :kv] @ Vs.T
            th = u[:, kv:]
            R = self.R_ref[None] @ _exp_batch(th)
            q = (b[None] - t[:, None, :]) @ R                               # (n, N, 3) receiver frame
            Z = q[..., 2]
            h = -self.h_ap_mm * q[..., :2] / Z[..., None]
            e_img = (Lw[None] @ (z[None] - h)[..., None])[..., 0].reshape(npt, -1)
            e_pri = np.concatenate([t - tp, th - thp], axis=1) @ Lp.T
            E = np.concatenate([e_img, e_pri], axis=1)
            c = np.einsum("ni,ni->n", E, E)
            c = np.where((Z > 0).all(axis=1) & np.isfinite(c), c, np.inf)
            if not want_jac:
                return c, None, None
            X, Y = q[..., 0], q[..., 1]
            dp_dq = np.zeros(q.shape[:2] + (2, 3))
            dp_dq[..., 0, 0] = dp_dq[..., 1, 1] = 1.0
            dp_dq[..., 0, 2], dp_dq[..., 1, 2] = -X / Z, -Y / Z
            dp_dq *= (-self.h_ap_mm / Z)[..., None, None]
            dq = np.zeros(q.shape[:2] + (3, 6))
            dq[..., :3] = -np.swapaxes(R, 1, 2)[:, None]
            dq[..., 0, 4], dq[..., 0, 5] = -Z, Y
            dq[..., 1, 3], dq[..., 1, 5] = Z, -X
            dq[..., 2, 3], dq[..., 2, 4] = -Y, X
            G = dp_dq @ dq                                                  # (n, N, 2, 6) image_jacobian_rotvec
            Jh = np.concatenate([G[..., :3] @ Vs, G[..., 3:] @ _right_jacobian_batch(th)[:, None]], axis=-1)
            JE = np.concatenate([-(Lw[None] @ Jh).reshape(npt, -1, kv + 3),
                                 np.broadcast_to(LJd, (npt,) + LJd.shape)], axis=1)
            JEt = np.swapaxes(JE, 1, 2)
            return c, JEt @ JE, -(JEt @ E[..., None])[..., 0]

        # start every point on the Gaussian valley: the rotation (and the optimised position direction)
        # regressed on the ray's position offset with the filter's Laplace covariance
        Pl = self.ekf.P
        dt = T0 - x_map[0:3]
        Kr = np.linalg.solve(Pl[:3, :3], Pl[:3, 6:9]).T        # (3, 3) rotation on position
        u = np.zeros((npt, kv + 3))
        u[:, kv:] = x_map[6:9] + dt @ Kr.T
        if self.backend == "numba":
            u, c = _tk.profile_lm(np.ascontiguousarray(T0, dtype=float), np.ascontiguousarray(Vs, dtype=float),
                                  np.ascontiguousarray(b), np.ascontiguousarray(z), np.ascontiguousarray(Lw),
                                  np.ascontiguousarray(Lp), np.ascontiguousarray(LJd),
                                  np.ascontiguousarray(tp), np.ascontiguousarray(thp),
                                  np.ascontiguousarray(self.R_ref), self.h_ap_mm, u, PROFILE_MAX_ITER,
                                  PROFILE_COST_TOL)
            return self._profile_close(b, z, Wm, x_map, tp, thp, Ppi, plan, T0, Vs, kv, u, c, others)
        c, A, g = cost_jac(u)
        mu = np.full(npt, 1e-3)
        for _ in range(PROFILE_MAX_ITER):
            D = np.einsum("nii->ni", A)
            step = np.linalg.solve(A + (mu[:, None] * np.maximum(D, 1e-30))[:, :, None] * np.eye(kv + 3),
                                   g[..., None])[..., 0]
            c_new, _, _ = cost_jac(u + step, want_jac=False)
            ok = c_new < c
            if not ok.any() and np.all(mu > 1e6):
                break
            gain = np.where(ok, c - np.where(ok, c_new, c), 0.0)
            u = np.where(ok[:, None], u + step, u)
            mu = np.where(ok, mu * 0.3, mu * 10.0)
            c, A, g = cost_jac(u)
            if np.max(gain) < PROFILE_COST_TOL:
                break
        return self._profile_close(b, z, Wm, x_map, tp, thp, Ppi, plan, T0, Vs, kv, u, c, others)

    def _profile_close(self, b, z, Wm, x_map, tp, thp, Ppi, plan, T0, Vs, kv, u, c, others):
        """The covariance of the traced profile (:meth:`_posterior_extent`'s end): its zero, its boundary."""
        from lps.pose.uncertainty import _profile_finish

        d0 = np.concatenate([x_map[0:3] - tp, x_map[6:9] - thp])
        r0 = z - project(b, x_map[0:3], self.R_ref @ _exp(x_map[6:9]), self.h_ap_mm)
        c0 = float(np.einsum("bi,bij,bj->", r0, Wm, r0) + d0 @ Ppi @ d0)   # the profile's zero
        if not np.isfinite(c0):
            return None
        t_opt = T0 + u[:, :kv] @ Vs.T
        C, _diag = _profile_finish(plan, t_opt, c, min(c0, float(np.min(c))), others, enclose=True)
        if not np.all(np.isfinite(C)):
            return None
        return C

    # -- public --------------------------------------------------------------------------------
    def update(self, t_s: float, beacons_m, image_points_mm, sigma_mm, frame_fix=None, noise_dof=None) -> PoseResult:
        """Predict to ``t_s`` and update with the detected beacons' image points (NaN rows: missing).

        ``sigma_mm``: scalar, (N,) or (N, 2, 2) image-point noise. Returns the filtered pose; its
        ``used`` mask marks the beacons that passed the gate, ``reason`` names the rejected ones.
        ``frame_fix``: this frame's ML fix from the same points, noise and constraints, already solved by
        another method (``ml`` / ``ml-level`` in :class:`lps.pipeline.PoseStage`): used as the update's own
        frame fix when :func:`lps.pose.memo.shared_frame_fix` says it is the one solved here (issue 15).
        ``noise_dof``: the noise estimate's degrees of freedom of the points (:func:`lps.pose.solve`), for the
        level test of the frame's own level fix.
        """
        b = np.asarray(beacons_m, float)
        p = np.asarray(image_points_mm, float)
        if b.ndim != 2 or b.shape[1] != 3 or p.shape != (b.shape[0], 2):
            return PoseResult("invalid", reason=f"beacons {b.shape} and image points {p.shape} do not match",
                              method="ekf")
        n_all = len(b)
        if self.level:
            from lps.pose._result import undeclared_level

            refused = undeclared_level(self.attitude, "ml", {"level": True}, np.zeros(n_all, dtype=bool))
            if refused is not None:       # issue 14: no level track of a receiver not declared level
                self.reset()
                refused.method = "ekf"
                return refused
        det = ~np.any(np.isnan(p), axis=1)
        s = np.asarray(sigma_mm, float)
        if s.shape in ((n_all,), (n_all, 2, 2)):
            s = s[det]
        try:
            W = information_matrices(s, int(det.sum()))
        except LpsError as exc:
            return PoseResult("invalid", reason=str(exc), method="ekf")
        Rm = np.linalg.inv(W)  # per-point measurement covariances (mm^2)
        try:
            t_s = float(t_s)
        except (TypeError, ValueError):
            return PoseResult("invalid", reason=f"time {t_s!r} is not a number", method="ekf")
        if not np.isfinite(t_s):
            self.time_rejections += 1
            return PoseResult("invalid", reason=f"time {t_s!r} is not finite", method="ekf")
        if not self.initialised:
            if not det.any():
                return no_fix("no beacon detected to initialise the tracker from", det, "ekf")
            return self._initialise(t_s, b, p, sigma_mm, noise_dof=noise_dof)
        dt = t_s - self.t_s
        if dt < 0 or dt > self.max_coast_s:
            self.time_rejections += 1
            kind = "backwards" if dt < 0 else "forward"
            pend = self._pending + [t_s]
            tail = pend[-self.restart_after:]
            agree = len(tail) >= self.restart_after and all(
                0 <= tail[i + 1] - tail[i] <= self.max_coast_s for i in range(len(tail) - 1))
            if agree and det.any():
                self.restarts += 1
                self.reset()
                res = self._initialise(t_s, b, p, sigma_mm, noise_dof=noise_dof)
                res.reason = (f"re-initialised on a new time base ({self.restart_after} measurements "
                              f"{kind} of the filter by {dt:.3g} s); {res.reason}")
                return res
            self._pending = pend[-self.restart_after:]
            return PoseResult("invalid", reason=(f"time jump {kind} by {dt:.6g} s (filter at {self.t_s:.6g} s, "
                                                 f"allowed 0..{self.max_coast_s:g} s): measurement rejected, "
                                                 "state kept"), used=np.zeros(n_all, dtype=bool), method="ekf")
        self._pending = []
        ekf = self.ekf
        F, Q0 = self._F_Q(dt)
        ekf.F, ekf.Q = F, np.zeros((12, 12))
        ekf.predict()                       # P0 = F P F.T: the prediction without process noise
        self._fold()
        self.t_s = float(t_s)
        P0 = ekf.P.copy()

        idx = np.flatnonzero(det)
        t_pred, R_pred = self._pose(ekf.x)
        # the frame's own ML fix (started at the prediction): the second start of the update, and what the
        # process-noise scale is estimated from (module docstring, "Process noise")
        fix = None
        not_level = False   # the frame's level fix rejected the level model (issue 14): no update, the track coasts
        if len(idx) >= 3:
            from lps.pose import solve
            from lps.pose.memo import shared_frame_fix

            fix = shared_frame_fix(frame_fix, (t_pred, R_pred))
            if fix is None:
                pp = np.where(det[:, None], p, np.nan)
                fix = solve(b, pp, self.h_ap_mm, method="ml", sigma_mm=sigma_mm, prior=(t_pred, R_pred),
                            constraints={"level": True} if self.level else None, noise_dof=noise_dof)
            not_level = self.level and level_rejected(fix)
            fix_reason = fix.reason
            if not fix.has_pose or fix.covariance is None:
                fix = None
        Qt, Qr = Q0.copy(), Q0.copy()       # the translational and the rotational parts of the process noise
        Qt[6:, :] = Qt[:, 6:] = 0.0
        Qr[:6, :] = Qr[:, :6] = 0.0
        lam = self._process_scale(P0, (Qt, Qr), t_pred, R_pred, fix, b, sigma_mm)
        mu, lam = lam[2], lam[:2]
        self.last_process_scale = lam
        self.last_prior_scale = mu
        ekf.Q = lam[0] * Qt + lam[1] * Qr
        ekf.P = mu * P0 + ekf.Q

        z_pred = project(b[idx], t_pred, R_pred, self.h_ap_mm)
        accepted, rejected = [], []
        if len(idx) and not not_level:
            # the gate at the best of the two starts (prediction, frame fix): a manoeuvre the linearisation at
            # the prediction cannot follow is not an outlier when the frame's own fix explains it
            starts = [(t_pred, R_pred)] + ([(fix.position_m, fix.R)] if fix is not None else [])
            best_nis = None
            for ts, Rs in starts:
                dx = self._state_delta(ts, Rs)
                if self.backend == "numba":
                    nis = _tk.gate_nis(np.ascontiguousarray(b[idx]), np.ascontiguousarray(p[idx]),
                                       np.ascontiguousarray(Rm, dtype=float), np.asarray(ts, float),
                                       np.ascontiguousarray(Rs, dtype=float), self.h_ap_mm,
                                       np.ascontiguousarray(ekf.P[_POSE_IX]),
                                       (ekf.x.ravel() - dx)[_POSE])
                    if best_nis is None or np.sum(np.minimum(nis, 1e6)) < np.sum(np.minimum(best_nis, 1e6)):
                        best_nis = nis
                    continue
                zs = project(b[idx], ts, Rs, self.h_ap_mm)
                G = image_jacobian_rotvec(b[idx], ts, Rs, self.h_ap_mm)
                nis = np.full(len(idx), np.inf)
                for k in range(len(idx)):
                    if not np.all(np.isfinite(zs[k])):
                        continue
                    H = np.zeros((2, 12))
                    H[:, _POSE] = G[k]
                    S = H @ ekf.P @ H.T + Rm[k]
                    nu = p[idx[k]] - (zs[k] + H @ (ekf.x.ravel() - dx))   # linearised about the start
                    try:
                        nis[k] = float(nu @ np.linalg.solve(S, nu))
                    except np.linalg.LinAlgError:
                        pass
                if best_nis is None or np.sum(np.minimum(nis, 1e6)) < np.sum(np.minimum(best_nis, 1e6)):
                    best_nis = nis
            for k, i in enumerate(idx):
                if np.isfinite(z_pred[k]).all() and best_nis[k] <= GATE_CHI2_2DOF_99:
                    accepted.append(k)
                else:
                    rejected.append(int(i))
        self.rejections += len(rejected)
        self.last_rejected = rejected
        used = np.zeros(n_all, dtype=bool)
        if accepted:
            self._all_rejected_run = 0
            acc = np.array(accepted)
            starts = [(t_pred, R_pred)] + ([(fix.position_m, fix.R)] if fix is not None else [])
            if not self._iterated_update(b[idx[acc]], p[idx[acc]], Rm[acc], starts):
                self.ekf = None
                return no_fix("the filter's update failed (singular innovation covariance); it will "
                              "re-initialise", used, "ekf")
            used[idx[acc]] = True
        elif len(idx) and not not_level:
            self._all_rejected_run += 1
            if self._all_rejected_run >= self.max_rejected_updates:
                prior = self._pose(ekf.x)
                res = self._initialise(t_s, b, p, sigma_mm, prior=prior, noise_dof=noise_dof)
                res.reason = f"re-initialised after {self.max_rejected_updates} all-rejected updates; {res.reason}"
                return res
        if accepted:
            self.t_meas_s = float(t_s)
        coast = float(t_s) - self.t_meas_s
        if not accepted and coast > self.max_coast_s:
            self.coast_expiries += 1
            self.reset()
            return no_fix(f"no beacon accepted for {coast:.3g} s (coast limit {self.max_coast_s:g} s): "
                          "the track is dropped and re-initialises at the next measurement", used, "ekf")
        x = ekf.x.ravel()
        if not np.all(np.isfinite(x)) or not np.all(np.isfinite(ekf.P)):
            self.ekf = None
            return no_fix("the filter diverged (non-finite state); it will re-initialise", used, "ekf")
        t, R = self._pose(x)
        notes = []
        if rejected:
            notes.append(f"rejected beacons {rejected} (innovation beyond the chi2(2) 99% gate)")
        if not_level:
            notes.append(f"the frame's level fix is rejected ({fix_reason})")
        if not accepted:
            notes.append(f"prediction only (no beacon accepted; coasting {coast:.3g} s of {self.max_coast_s:g} s)")
        resid = (reprojection_rms_mm(b[used], p[used], t, R, self.h_ap_mm) if used.any() else None)
        cov = self._pose_covariance(R)
        return PoseResult(status="ok", position_m=t.copy(), R=R, rotation_rad=euler_from_rotation(R),
                          covariance=cov, reason="; ".join(notes), used=used,
                          residual_rms_mm=resid, method="ekf")

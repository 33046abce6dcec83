"""Centralized LPS (thesis ch. 5): LEDs on the mobile target, two or more fixed QADA receivers at known poses.

* :mod:`lps.centralized.lse` — receivers, observations, rays; the LSE of Eqs. 5.3-5.8 with its singularity guard.
* :mod:`lps.centralized.nlse` — the NLSE with the LED-to-LED distances (Eq. 5.9).
* :mod:`lps.centralized.ekf` — the EKF on the ratios with the geometry (Eqs. 5.10-5.19), snapshot and tracking.
* :mod:`lps.centralized.rigid` — the target's pose from its LEDs (rigid alignment).
* :mod:`lps.centralized.world` — simulation: targets on trajectories, fixed receivers, the full receiver chain.
* :mod:`lps.centralized.evaluate` — the thesis' Monte Carlo figures (Figs. 5.6, 5.8, 5.9) from scenario files.

:func:`solve_target` runs one method on one target's observations and aligns the layout.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lps.centralized.ekf import RatioEKF, ekf_snapshot
from lps.centralized.lse import FixedReceiver, LedEstimate, Observations, lse, observations_from_image_points
from lps.centralized.nlse import MultiLedResult, layout_distances, nlse
from lps.centralized.rigid import TargetPose, align
from lps.errors import ConfigError

__all__ = ["METHODS", "FixedReceiver", "LedEstimate", "Observations", "RatioEKF", "TargetFix", "TargetPose",
           "align", "ekf_snapshot", "layout_distances", "lse", "nlse", "observations_from_image_points",
           "solve_target"]

METHODS = ("lse", "nlse", "ekf")


@dataclass
class TargetFix:
    """One method's answer for one target and frame.

    ``status`` "ok" (the pose below) or "no_fix" (``reason``); ``led_positions_m`` (I, 3) with ``led_ok`` (I,);
    ``led_reasons`` why an LED has no position; ``pose`` the rigid alignment of the layout to the LEDs that have
    one (full 6-DoF from three LEDs on).
    """

    method: str
    status: str
    led_positions_m: np.ndarray
    led_ok: np.ndarray
    pose: TargetPose | None = None
    reason: str = ""
    led_reasons: list = field(default_factory=list)
    iterations: int = 0


def solve_target(method: str, obs: Observations, receivers, layout_m, *, max_sigma_m: float = 0.1,
                 sigma_d_m: float = 1e-3, use_distances: bool = True, x0=None, tracker: RatioEKF | None = None,
                 t_s: float = 0.0, lse_results: list | None = None) -> TargetFix:
    """Estimate a target's LEDs with ``method`` ("lse", "nlse" or "ekf") and its pose by :func:`align`.

    ``layout_m`` (I, 3) is the body-frame layout in the order of ``obs.led_ids`` (its distances are Eq. 5.9's).
    ``tracker``: for "ekf", a :class:`RatioEKF` to step (tracking) instead of a snapshot solve.
    ``lse_results``: :func:`lse` of these observations, when already computed (several methods on one frame):
    the "lse" answer and the NLSE / EKF starting point (:func:`lps.centralized.nlse.initial_positions`) reuse
    it instead of solving Eq. 5.7 again; the results are the same.
    """
    layout = np.asarray(layout_m, dtype=float).reshape(-1, 3)
    I = len(obs.led_ids)
    if layout.shape[0] != I:
        raise ConfigError("targets.beacons", f"layout has {layout.shape[0]} LEDs, observations {I}")
    dist = layout_distances(layout) if use_distances and I > 1 else {}
    reasons = [""] * I
    if method == "lse":
        res = lse_results if lse_results is not None else lse(obs, receivers, max_sigma_m=max_sigma_m)
        ok = np.array([r.status == "ok" for r in res])
        pos = np.array([r.position_m if r.status == "ok" else np.zeros(3) for r in res]).reshape(I, 3)
        reasons = [r.reason for r in res]
        its = 0
    elif method in ("nlse", "ekf"):
        if x0 is None and lse_results is not None and tracker is None:
            from lps.centralized.nlse import initial_positions

            start, have = initial_positions(obs, receivers, lse_results)
            if have.any():                       # else: let the solver report "no starting point"
                start[~have] = start[have].mean(axis=0)
                x0 = start
        if method == "nlse":
            mr: MultiLedResult = nlse(obs, receivers, dist, x0=x0, sigma_d_m=sigma_d_m)
        elif tracker is not None:
            mr = tracker.step(obs, t_s)
        else:
            mr = ekf_snapshot(obs, receivers, dist, x0=x0, sigma_d_m=sigma_d_m)
        ok, pos, its = mr.led_ok, mr.positions_m, mr.iterations
        if mr.status != "ok":
            reasons = [mr.reason] * I
    else:
        raise ConfigError("centralized.methods", f"unknown method {method!r} (known: {', '.join(METHODS)})")
    if not ok.any():
        why = "; ".join(sorted({r for r in reasons if r})) or "no LED position"
        return TargetFix(method, "no_fix", pos, ok, None, why, reasons, its)
    pose = align(layout[ok], pos[ok])
    if pose.status != "ok":
        return TargetFix(method, "no_fix", pos, ok, pose, pose.reason, reasons, its)
    return TargetFix(method, "ok", pos, ok, pose, "" if ok.all() else
                     f"{int((~ok).sum())} LED(s) without a position", reasons, its)

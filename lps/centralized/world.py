"""Simulation of the centralized LPS (thesis ch. 5): LEDs on moving rigid targets, fixed QADA receivers.

A :class:`Target` is a rigid body: the body-frame positions and boresights of its LEDs (cell beacons) and a pose
trajectory (:mod:`lps.world.trajectory`: ``position_m(t)``, ``R(t)`` body → world). Its LEDs are at
``b_i(t) = R(t) p_i + t(t)`` with axes ``R(t) a_i``.

Each fixed receiver is one :class:`lps.acquisition.sim_source.SimulatedReceiver` at a :class:`StaticPose`,
whose cell beacons are moved to the targets' LEDs at each frame's time (its ``beacon_motion`` option, built by
:func:`beacon_motion`): the optical channel, the QADA geometry, the noise and the front end are the receiver
chain's own (:mod:`lps.world.simulator`, :mod:`lps.acquisition.frontend`), nothing is re-modelled here.

TOML (deployments and scenarios)::

    [[cell.beacons]]          # a target's LED: position_m and boresight are in the target's body frame
    id = "T1-L1"
    position_m = [0.05, 0.05, 0.0]
    boresight = [0.0, 0.0, 1.0]
    [targets.T1]
    beacons = ["T1-L1", "T1-L2", "T1-L3", "T1-L4"]
    trajectory = { kind = "drone", centre_m = [2.0, 2.0, 1.0], period_s = 30 }   # lps.world.trajectory
    [receivers.rxA]           # a fixed receiver that sees the targets
    position_m = [1.9, 2.0, 3.4]
    rotation_deg = [180.0, 0.0, 0.0]   # looking down
    targets = ["T1"]          # its cell beacons listed by these targets move with them

Examples
--------
>>> import numpy as np
>>> tgt = Target("T1", ["L1"], np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]]), StaticPose([1.0, 2.0, 0.0]))
>>> tgt.led_positions_m(0.0).tolist()
[[1.0, 2.0, 0.0]]
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from lps.centralized.lse import FixedReceiver, Observations
from lps.errors import ConfigError
from lps.qada.geometry import lights_all_quadrants, ratios, spot_centre_from_image_point
from lps.world.trajectory import StaticPose, Trajectory, as_trajectory, trajectory_from_dict

__all__ = ["CentralizedWorld", "Target", "beacon_motion", "cell_with_leds_at", "ideal_observations",
           "ideal_ratios", "targets_from_config"]


@dataclass
class Target:
    """A rigid target carrying LEDs (module docstring). ``layout_m`` (N, 3) and ``boresights`` (N, 3) are in
    the body frame, in the order of ``beacon_ids``."""

    id: str
    beacon_ids: list
    layout_m: np.ndarray
    boresights: np.ndarray
    trajectory: Trajectory

    def __post_init__(self) -> None:
        self.layout_m = np.asarray(self.layout_m, dtype=float).reshape(-1, 3)
        self.boresights = np.asarray(self.boresights, dtype=float).reshape(-1, 3)
        self.trajectory = as_trajectory(self.trajectory)
        if len(self.beacon_ids) != self.layout_m.shape[0] or self.boresights.shape != self.layout_m.shape:
            raise ConfigError(f"targets.{self.id}.beacons", "beacon ids, layout and boresights differ in length")
        if len(self.beacon_ids) == 0:
            raise ConfigError(f"targets.{self.id}.beacons", "a target needs at least one LED")

    def pose(self, t_s: float):
        return self.trajectory.pose(t_s)

    def led_positions_m(self, t_s: float) -> np.ndarray:
        pose = self.trajectory.pose(t_s)
        return self.layout_m @ pose.R.T + pose.position_m

    def led_boresights(self, t_s: float) -> np.ndarray:
        return self.boresights @ self.trajectory.pose(t_s).R.T


def targets_from_config(table: dict, cell, source: str | None = None) -> dict[str, Target]:
    """Targets of a ``[targets]`` table whose LEDs are beacons of ``cell`` (positions in the body frame)."""
    if not isinstance(table, dict):
        raise ConfigError("targets", f"must be a table of target tables, got {type(table).__name__}", source)
    ids = cell.beacon_ids()
    owner: dict[str, str] = {}
    out = {}
    for tid, t in table.items():
        where = f"targets.{tid}"
        if not isinstance(t, dict):
            raise ConfigError(where, "must be a table", source)
        unknown = sorted(set(t) - {"beacons", "trajectory", "position_m", "rotation_deg"})
        if unknown:
            raise ConfigError(f"{where}.{unknown[0]}", "unknown key (allowed: beacons, trajectory, position_m, "
                                                       "rotation_deg)", source)
        leds = t.get("beacons")
        if not isinstance(leds, list) or not leds or not all(isinstance(b, str) for b in leds):
            raise ConfigError(f"{where}.beacons", "a non-empty list of cell beacon ids is required", source)
        for b in leds:
            if b not in ids:
                raise ConfigError(f"{where}.beacons", f"{b!r} is not a beacon of the cell ({', '.join(ids)})", source)
            if b in owner:
                raise ConfigError(f"{where}.beacons", f"{b!r} already belongs to target {owner[b]!r}", source)
            owner[b] = tid
        if "trajectory" in t:
            traj = trajectory_from_dict(t["trajectory"], f"{where}.trajectory", source)
        else:
            static = {"kind": "static", "position_m": t.get("position_m", [0.0, 0.0, 0.0])}
            if "rotation_deg" in t:
                static["rotation_deg"] = t["rotation_deg"]
            traj = trajectory_from_dict(static, where, source)
        beacons = [cell.beacons[ids.index(b)] for b in leds]
        out[tid] = Target(tid, list(leds), np.array([b.position_m for b in beacons]),
                          np.array([b.boresight for b in beacons]), traj)
    return out


def mark_target_beacons(cell, targets: dict) -> None:
    """Set ``Beacon.target_id`` on the cell's beacons carried by ``targets`` (from :func:`targets_from_config`),
    so that the published cell configuration says which positions are body-frame (viewers, consumers)."""
    owner = {b: tid for tid, tg in targets.items() for b in tg.beacon_ids}
    for b in cell.beacons:
        b.target_id = owner.get(b.id, "")


def beacon_motion(cell, targets):
    """``motion(t_s) -> (positions (K, 3), boresights (K, 3))`` of every beacon of ``cell`` in the world: the
    targets' LEDs follow their target, any other beacon stays where the cell puts it."""
    targets = list(targets.values()) if isinstance(targets, dict) else list(targets)
    ids = cell.beacon_ids()
    base_p = cell.beacon_positions_m()
    base_a = np.array([b.boresight for b in cell.beacons], dtype=float).reshape(-1, 3)
    slots = [(tg, [ids.index(b) for b in tg.beacon_ids]) for tg in targets]

    def motion(t_s: float):
        p, a = base_p.copy(), base_a.copy()
        for tg, idx in slots:
            p[idx] = tg.led_positions_m(t_s)
            a[idx] = tg.led_boresights(t_s)
        return p, a

    return motion


def cell_with_leds_at(cell, positions_m, boresights=None):
    """A copy of ``cell`` with its beacons at world ``positions_m`` (K, 3) (and ``boresights``)."""
    positions_m = np.asarray(positions_m, dtype=float).reshape(-1, 3)
    beacons = []
    for k, b in enumerate(cell.beacons):
        kw = {"position_m": positions_m[k]}
        if boresights is not None:
            kw["boresight"] = np.asarray(boresights[k], dtype=float)
        beacons.append(dataclasses.replace(b, **kw))
    return dataclasses.replace(cell, beacons=beacons, codes=cell.codes)


def ideal_ratios(u_mm, receivers) -> np.ndarray:
    """Noise-free quadrant ratios (J, I, 2) of image points (J, I, 2) on each receiver (exact areas,
    :func:`lps.qada.geometry.ratios`); zeros where the spot does not light all quadrants."""
    u = np.asarray(u_mm, dtype=float)
    out = np.zeros(u.shape)
    for j, rx in enumerate(receivers):
        intr = rx.intrinsics
        ok = np.all(np.isfinite(u[j]), axis=1)
        if not ok.any():
            continue
        s = spot_centre_from_image_point(u[j][ok], intr)
        lit = lights_all_quadrants(s, intr.side_mm, intr.delta_rad)
        rows = np.flatnonzero(ok)[lit]
        if rows.size:
            out[j, rows] = ratios(s[lit], intr)
    return out


def ideal_observations(led_positions_m, receivers, led_ids=None, sigma_mm: float = 0.0, rng=None) -> Observations:
    """Observations of LEDs at world positions (I, 3) with ideal image points (plus iid Gaussian noise
    ``sigma_mm``): the geometry-only test bench of the estimators. A LED is valid on a receiver when its spot
    lights all four quadrants (the receiver's field of view)."""
    from lps.conventions import project

    b = np.asarray(led_positions_m, dtype=float).reshape(-1, 3)
    J, I = len(receivers), b.shape[0]
    u = np.stack([project(b, rx.position_m, rx.R, rx.intrinsics.h_ap_mm) for rx in receivers])
    valid = np.all(np.isfinite(u), axis=2)
    u = np.where(valid[..., None], u, 0.0)
    for j, rx in enumerate(receivers):
        s = spot_centre_from_image_point(u[j], rx.intrinsics)
        valid[j] &= lights_all_quadrants(s, rx.intrinsics.side_mm, rx.intrinsics.delta_rad)
    if sigma_mm > 0:
        gen = rng if rng is not None else np.random.default_rng()
        u = u + sigma_mm * gen.standard_normal(u.shape)
    cov = np.tile(np.eye(2) * max(sigma_mm, 1e-6) ** 2, (J, I, 1, 1))
    p = ideal_ratios(np.where(valid[..., None], u, np.nan), receivers)
    return Observations(u, valid, cov, list(led_ids or [f"L{i + 1}" for i in range(I)]),
                        [rx.id for rx in receivers], p)


class CentralizedWorld:
    """Fixed receivers watching moving targets, through the full simulated receiver chain.

    Parameters
    ----------
    cell : CellConfig with every LED of every target (body-frame positions for the targets' LEDs).
    targets : {id: Target} or list.
    receivers : FixedReceiver list (their intrinsics are the true ones, unless ``true_intrinsics`` gives others).
    world : lps.world.simulator.WorldOptions fields (``snr_db``, ``multipath``, ...).
    frontend : lps.acquisition.frontend.FrontEndOptions fields (e.g. ``fixed_gains``).
    seed : noise seed (each receiver draws its own stream, :func:`lps.acquisition.sim_source.frame_rng`).
    """

    def __init__(self, cell, targets, receivers, world: dict | None = None, frontend: dict | None = None,
                 seed: int = 0, true_intrinsics: dict | None = None):
        from lps.acquisition.sim_source import SimulatedReceiver

        self.cell = cell
        self.targets = dict(targets) if isinstance(targets, dict) else {t.id: t for t in targets}
        self.receivers = list(receivers)
        motion = beacon_motion(cell, self.targets)
        self.sims = {}
        for rx in self.receivers:
            intr = (true_intrinsics or {}).get(rx.id, rx.intrinsics)
            traj = StaticPose(rx.position_m, _euler(rx.R))
            fe = dict(frontend or {})
            self.sims[rx.id] = SimulatedReceiver(cell, rx.id, traj, intr, world=dict(world or {}), frontend=fe,
                                                 seed=seed, beacon_motion=motion)

    @property
    def frame_period_s(self) -> float:
        return next(iter(self.sims.values())).frame_period_s

    def frame(self, k: int) -> dict:
        """``{rx: (RawFrameData, Truth)}`` of frame k at every receiver."""
        return {rid: sim.frame(k) for rid, sim in self.sims.items()}

    def target_truth(self, k: int) -> dict:
        """``{target: Pose}`` at frame k's time."""
        t = next(iter(self.sims.values())).frame_time_s(k)
        return {tid: tg.pose(t) for tid, tg in self.targets.items()}


def _euler(R):
    from lps.conventions import euler_from_rotation

    return euler_from_rotation(R)


def receivers_from_tables(receivers: dict, ids=None, source: str | None = None) -> list[FixedReceiver]:
    """FixedReceivers of ``[receivers.<rx>]`` tables (``position_m``, ``rotation_deg``, ``intrinsics``)."""
    ids = list(receivers) if ids is None else list(ids)
    out = []
    for rid in ids:
        if rid not in receivers:
            raise ConfigError(f"receivers.{rid}", "no such receiver", source)
        out.append(FixedReceiver.from_dict(rid, receivers[rid], source))
    return out

"""The room: an axis-aligned box with Lambertian walls, floor and ceiling (REFERENCES §3).

The box spans ``origin_m`` to ``origin_m + size_m`` in the world frame (Z up, :mod:`lps.conventions`).
The default is scenario no. 2 of thesis §6.1, the 4 × 4 m² room with the beacons on its 3.4 m ceiling,
placed (origin (−1, −1, 0)) so that the Table 3.1 beacons, centred on (1, 1), are at the room's centre
and the 2 × 2 m simulation area of §3.3 ([0, 2]²) lies 1 m from every wall.

Reflectances are not given by the thesis; the defaults are common values for indoor VLC channel
models (plastered walls 0.8, ceiling 0.8, floor 0.3).

For the first-reflection model each surface is cut into square-ish patches of side ≤ ``patch_size_m``
(:meth:`Room.patches`): a patch is a point reflector at its centre, with its area, inward unit normal
and reflectance. Cost grows as area / patch²: the default room's walls make 54.4 m², i.e. 896 patches
of 0.25 m (5 440 of 0.1 m); floor and ceiling add 256 each at 0.25 m.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lps.errors import ConfigError

__all__ = ["SURFACES", "Patches", "Room"]

# name -> (axis normal to the surface, which side: 0 = low face, 1 = high face)
SURFACES = {
    "wall_x0": (0, 0), "wall_x1": (0, 1),
    "wall_y0": (1, 0), "wall_y1": (1, 1),
    "floor": (2, 0), "ceiling": (2, 1),
}


@dataclass(frozen=True)
class Patches:
    """Discretised reflecting surfaces: P point reflectors."""

    centres_m: np.ndarray     # (P, 3)
    normals: np.ndarray       # (P, 3) unit, pointing into the room
    areas_m2: np.ndarray      # (P,)
    reflectance: np.ndarray   # (P,)
    surface: np.ndarray       # (P,) surface name of each patch

    def __len__(self) -> int:
        return int(self.areas_m2.shape[0])


_KEYS = ("size_m", "origin_m", "rho_walls", "rho_floor", "rho_ceiling")


@dataclass(frozen=True)
class Room:
    """Axis-aligned box room (metres) with one reflectance per kind of surface."""

    size_m: tuple = (4.0, 4.0, 3.4)
    origin_m: tuple = (-1.0, -1.0, 0.0)
    rho_walls: float = 0.8
    rho_floor: float = 0.3
    rho_ceiling: float = 0.8

    def __post_init__(self):
        size = tuple(float(v) for v in self.size_m)
        origin = tuple(float(v) for v in self.origin_m)
        if len(size) != 3 or not all(np.isfinite(size)) or min(size) <= 0:
            raise ConfigError("room.size_m", f"need three positive lengths, got {self.size_m}")
        if len(origin) != 3 or not all(np.isfinite(origin)):
            raise ConfigError("room.origin_m", f"need three finite coordinates, got {self.origin_m}")
        for key in ("rho_walls", "rho_floor", "rho_ceiling"):
            v = float(getattr(self, key))
            if not 0.0 <= v <= 1.0:
                raise ConfigError(f"room.{key}", f"reflectance must be in [0, 1], got {v}")
            object.__setattr__(self, key, v)
        object.__setattr__(self, "size_m", size)
        object.__setattr__(self, "origin_m", origin)

    @classmethod
    def from_dict(cls, d: dict | None, prefix: str = "room", source: str | None = None) -> Room:
        d = dict(d or {})
        for key in d:
            if key not in _KEYS:
                raise ConfigError(f"{prefix}.{key}", f"unknown key; expected one of {', '.join(_KEYS)}", source)
        try:
            return cls(**d)
        except ConfigError as e:
            raise ConfigError(f"{prefix}.{e.key.split('.', 1)[-1]}", str(e).split(": ", 1)[-1], source) from None

    @property
    def low_m(self) -> np.ndarray:
        return np.asarray(self.origin_m)

    @property
    def high_m(self) -> np.ndarray:
        return np.asarray(self.origin_m) + np.asarray(self.size_m)

    def contains(self, points_m, margin_m: float = 0.0) -> np.ndarray:
        """(N,) bool: points strictly inside the box, at least ``margin_m`` from every surface."""
        p = np.atleast_2d(np.asarray(points_m, dtype=float))
        return np.all((p > self.low_m + margin_m) & (p < self.high_m - margin_m), axis=1)

    def reflectance_of(self, surface: str) -> float:
        if surface == "floor":
            return self.rho_floor
        if surface == "ceiling":
            return self.rho_ceiling
        return self.rho_walls

    def patches(self, patch_size_m: float = 0.1, floor: bool = False, ceiling: bool = False) -> Patches:
        """Cut the walls (and optionally floor and ceiling) into patches of side ≤ ``patch_size_m``.

        Examples
        --------
        >>> len(Room().patches(0.2)), len(Room().patches(0.2, floor=True, ceiling=True))
        (1360, 2160)
        """
        if not (np.isfinite(patch_size_m) and patch_size_m > 0):
            raise ConfigError("patch_size_m", f"must be > 0, got {patch_size_m}")
        lo, hi = self.low_m, self.high_m
        centres, normals, areas, rhos, names = [], [], [], [], []
        for name, (axis, side) in SURFACES.items():
            if (name == "floor" and not floor) or (name == "ceiling" and not ceiling):
                continue
            rho = self.reflectance_of(name)
            if rho == 0.0:
                continue
            u_axis, v_axis = [a for a in range(3) if a != axis]
            nu = max(1, int(np.ceil(self.size_m[u_axis] / patch_size_m - 1e-9)))
            nv = max(1, int(np.ceil(self.size_m[v_axis] / patch_size_m - 1e-9)))
            du, dv = self.size_m[u_axis] / nu, self.size_m[v_axis] / nv
            uu, vv = np.meshgrid(lo[u_axis] + (np.arange(nu) + 0.5) * du,
                                 lo[v_axis] + (np.arange(nv) + 0.5) * dv, indexing="ij")
            c = np.empty((nu * nv, 3))
            c[:, u_axis] = uu.ravel()
            c[:, v_axis] = vv.ravel()
            c[:, axis] = hi[axis] if side else lo[axis]
            n = np.zeros((nu * nv, 3))
            n[:, axis] = -1.0 if side else 1.0
            centres.append(c)
            normals.append(n)
            areas.append(np.full(nu * nv, du * dv))
            rhos.append(np.full(nu * nv, rho))
            names.append(np.full(nu * nv, name))
        if not centres:
            empty = np.zeros((0, 3))
            return Patches(empty, empty.copy(), np.zeros(0), np.zeros(0), np.zeros(0, dtype="<U7"))
        return Patches(np.concatenate(centres), np.concatenate(normals), np.concatenate(areas),
                       np.concatenate(rhos), np.concatenate(names))

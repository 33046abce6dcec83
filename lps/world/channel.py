"""Optical channel: Lambertian line of sight, first reflections, ambient light (REFERENCES §3, thesis §3.1, §6.1).

Line of sight (DC gain, REFERENCES §3)
    ``H = (m + 1)·A / (2π d²) · cos^m(φ) · T_s(ψ) · g(ψ) · cos(ψ)``, with the Lambertian order
    ``m = −ln 2 / ln(cos(Φ½))`` from the half-power semi-angle ``Φ½ = beam_angle / 2`` (120° → m = 1,
    150° → m = 0.514), φ the irradiance angle at the LED (from its boresight), ψ the incidence angle at the
    receiver (from its boresight Z_r), d the distance and A the collecting area — for the QADA the aperture
    area ``A = l²``. There is no optical filter or concentrator (``T_s = g = 1``); the receiver's field of
    view is the QADA geometry itself (the spot must land on the photodiode, :mod:`lps.qada.geometry`), so
    here H is only zeroed behind the receiver (ψ ≥ 90°). The LED emits into its front hemisphere
    (``led_cone="hemisphere"``, φ < 90°, the Lambertian fall-off doing the rest); ``led_cone="beam"``
    instead cuts at the half beam angle, the hard cone the thesis uses for its coverage maps (Fig. 4.6).
First reflection (REFERENCES §3)
    From a Lambertian surface element dA of reflectance ρ:
    ``dH = (m + 1)·A·ρ·dA / (2π² D1² D2²) · cos^m(φ) · cos(α) · cos(β) · cos(ψ)``,
    D1 LED → element, D2 element → receiver, α incidence angle at the element, β irradiance angle from it.
    The element is a point (patch centre, :meth:`lps.world.room.Room.patches`); it needs to face both
    the LED and the receiver (cos α, cos β > 0) and to be lit (the LED cone). No occlusion (empty room).
    Path delays (a few ns) are ignored at 250 kHz sampling.
Ambient light (thesis §6.1: "assumed to be equal on the entire receiver surface")
    Irradiances in W/m² in the detector's band at the aperture: a steady artificial level ``dc_w_m2``,
    its mains flicker at ``2·mains_hz`` (100 Hz for 50 Hz mains) and harmonics with a peak modulation
    ``flicker_depth`` of the DC level, and sunlight ``sun_w_m2`` (steady). The photocurrent is
    ``R_λ · E · l²`` split equally over the four quadrants, so it cancels in v_LR and v_BT, and the
    band-pass removes its DC and (by > 40 dB) the flicker. Its steady parts add shot noise
    ``σ_i² = 2·q·I·B`` in the absolute noise model. ``*_lux`` keys convert with a luminous efficacy of
    ``LUMINOUS_EFFICACY_LM_PER_W`` = 100 lm/W (daylight ≈ 93–105, white LEDs ≈ 80–100; a rough figure:
    the photodiode's band is not the eye's).

Examples
--------
>>> round(float(lambertian_order(120.0)), 6)
1.0
>>> H, cphi, cpsi = los_gain([[0, 0, 2.0]], [[0, 0, -1.0]], [1.0], [0, 0, 0], [0, 0, 1.0], 1e-4)
>>> bool(np.isclose(H[0], 2 * 1e-4 / (2 * np.pi * 4)))
True
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lps.errors import ConfigError

__all__ = [
    "ELEMENTARY_CHARGE_C",
    "LED_CONES",
    "LUMINOUS_EFFICACY_LM_PER_W",
    "Ambient",
    "first_reflection_gain",
    "lambertian_order",
    "los_gain",
    "shot_noise_sigma_a",
]

ELEMENTARY_CHARGE_C = 1.602176634e-19
LUMINOUS_EFFICACY_LM_PER_W = 100.0
LED_CONES = ("hemisphere", "beam")


def lambertian_order(beam_angle_deg) -> np.ndarray:
    """Lambertian order ``m = −ln 2 / ln(cos(beam / 2))`` of a full beam angle (degrees, 0 < beam < 180)."""
    beam = np.asarray(beam_angle_deg, dtype=float)
    if np.any(~np.isfinite(beam)) or np.any(beam <= 0) or np.any(beam >= 180):
        raise ConfigError("beam_angle_deg", f"must be in (0, 180) degrees, got {beam_angle_deg}")
    return -np.log(2.0) / np.log(np.cos(np.radians(beam) / 2.0))


def _unit(v) -> np.ndarray:
    v = np.atleast_2d(np.asarray(v, dtype=float))
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _cone_cos(m, beam_angle_deg, led_cone: str) -> np.ndarray:
    """cos of the LED's emission cut-off angle per LED."""
    if led_cone == "hemisphere":
        return np.zeros(np.shape(m))
    if led_cone == "beam":
        return np.cos(np.radians(np.asarray(beam_angle_deg, dtype=float)) / 2.0)
    raise ConfigError("led_cone", f"must be one of {', '.join(LED_CONES)}, got {led_cone!r}")


def los_gain(led_m, led_axis, m, rx_m, rx_axis, area_m2: float, beam_angle_deg=None,
             led_cone: str = "hemisphere"):
    """Line-of-sight DC gains (REFERENCES §3) of K LEDs to one receiver.

    Parameters
    ----------
    led_m, led_axis : (K, 3)
        LED positions (m) and boresights (world).
    m : (K,)
        Lambertian orders.
    rx_m, rx_axis : (3,), or (R, 3) for R receivers at once
        Receiver position and boresight Z_r (world).
    area_m2 : float
        Collecting area (the QADA aperture, l²).
    beam_angle_deg : (K,), optional
        Needed for ``led_cone="beam"``.

    Returns
    -------
    H, cos_phi, cos_psi : (K,) each, or (R, K) for R receivers
        Gains (zero outside the LED cone or behind the receiver), and the two cosines.
    """
    led = np.atleast_2d(np.asarray(led_m, dtype=float))
    rx = np.asarray(rx_m, dtype=float)
    axis = _unit(rx_axis)                                              # (1 or R, 3)
    d_vec = rx[..., None, :] - led                                     # LED -> receiver, ([R,] K, 3)
    d2 = np.einsum("...j,...j->...", d_vec, d_vec)
    d = np.sqrt(d2)
    cos_phi = np.einsum("...j,...j->...", d_vec, _unit(led_axis)) / d
    cos_psi = -np.einsum("...kj,...j->...k", d_vec, axis if rx.ndim > 1 else axis[0]) / d
    m = np.broadcast_to(np.asarray(m, dtype=float), cos_phi.shape)
    beam = beam_angle_deg if beam_angle_deg is not None else np.full(np.shape(led)[0], 179.0)
    cut = np.broadcast_to(_cone_cos(m, beam, led_cone), cos_phi.shape)
    ok = (cos_phi > cut) & (cos_psi > 0)
    H = np.zeros_like(cos_phi)
    H[ok] = (m[ok] + 1.0) * area_m2 / (2.0 * np.pi * d2[ok]) * cos_phi[ok] ** m[ok] * cos_psi[ok]
    return H, cos_phi, cos_psi


def first_reflection_gain(led_m, led_axis, m, centres_m, normals, areas_m2, reflectance, rx_m, rx_axis,
                          area_m2: float, beam_angle_deg=None, led_cone: str = "hemisphere") -> np.ndarray:
    """First-reflection DC gains dH (K, P) of K LEDs via P Lambertian patches to one receiver (REFERENCES §3).

    Examples
    --------
    A patch facing straight down-lit and up-looking: compare with the closed form.

    >>> g = first_reflection_gain([[0, 0, 2.0]], [[0, 0, -1.0]], [1.0], [[0, 0, 0.0]], [[0, 0, 1.0]],
    ...                           [0.01], [0.5], [0, 0, 1.0], [0, 0, -1.0], 1e-4)
    >>> bool(np.isclose(g[0, 0], 2 * 1e-4 * 0.5 * 0.01 / (2 * np.pi**2 * 4 * 1)))
    True
    """
    return FirstReflections(led_m, led_axis, m, centres_m, normals, areas_m2, reflectance, beam_angle_deg,
                            led_cone).gain(rx_m, rx_axis, area_m2)


class FirstReflections:
    """:func:`first_reflection_gain` split into its two legs: the LED → patch leg (``(m + 1)·cos^m φ·cos α / d₁²``
    per LED and patch, lit or not) depends on the room and the beacons only, so it is computed once;
    :meth:`gain` adds the patch → receiver leg (``A·ρ·cos β·cos ψ / d₂²``) of one receiver pose. The
    same formulas as before the split (products regrouped: equal to rounding)."""

    def __init__(self, led_m, led_axis, m, centres_m, normals, areas_m2, reflectance, beam_angle_deg=None,
                 led_cone: str = "hemisphere"):
        led = np.atleast_2d(np.asarray(led_m, dtype=float))                # (K, 3)
        self.c = np.atleast_2d(np.asarray(centres_m, dtype=float))          # (P, 3)
        self.n = np.atleast_2d(np.asarray(normals, dtype=float))
        m = np.asarray(m, dtype=float).reshape(-1)
        # LED -> patch leg
        v1 = self.c[None, :, :] - led[:, None, :]                          # (K, P, 3)
        d1sq = np.einsum("kij,kij->ki", v1, v1)
        d1 = np.sqrt(d1sq)
        cos_phi = np.einsum("kij,kj->ki", v1, _unit(led_axis)) / d1
        cos_alpha = -np.einsum("kij,ij->ki", v1, self.n) / d1
        cut = _cone_cos(m, beam_angle_deg if beam_angle_deg is not None else np.full(m.shape, 179.0), led_cone)
        lit = (cos_phi > np.asarray(cut).reshape(-1, 1)) & (cos_alpha > 0)
        g = np.where(lit, np.clip(cos_phi, 0.0, None) ** m[:, None] * cos_alpha, 0.0)
        self.led_leg = (m[:, None] + 1.0) * g / d1sq                       # (K, P)
        self.area_refl = np.asarray(areas_m2, dtype=float) * np.asarray(reflectance, dtype=float)   # (P,)

    def gain(self, rx_m, rx_axis, area_m2: float, idx: np.ndarray | None = None) -> np.ndarray:
        """dH (K, P) of one receiver (``idx``: only those patches, (K, len(idx)))."""
        c, n = (self.c, self.n) if idx is None else (self.c[idx], self.n[idx])
        led_leg = self.led_leg if idx is None else self.led_leg[:, idx]
        area_refl = self.area_refl if idx is None else self.area_refl[idx]
        rx = np.asarray(rx_m, dtype=float)
        # patch -> receiver leg (independent of the LED)
        v2 = rx[None, :] - c
        d2sq = np.einsum("ij,ij->i", v2, v2)
        d2 = np.sqrt(d2sq)
        cos_beta = np.einsum("ij,ij->i", v2, n) / d2
        cos_psi = -(v2 @ _unit(rx_axis)[0]) / d2
        seen = (cos_beta > 0) & (cos_psi > 0)
        out = np.zeros(led_leg.shape)
        if not np.any(seen):
            return out
        weight = area_refl[seen] * cos_beta[seen] * cos_psi[seen] / d2sq[seen]
        out[:, seen] = area_m2 / (2.0 * np.pi**2) * led_leg[:, seen] * weight[None, :]
        return out


def _corner_area(x: np.ndarray, y: np.ndarray, r: float) -> np.ndarray:
    """Signed area of the rectangle with corners (0, 0) and (x, y) inside the disc of radius ``r`` at the
    origin: ``sign(x)·sign(y)·|[0, |x|] × [0, |y|] ∩ disc|``, in closed form. With ``a = min(|x|, r)``,
    ``b = min(|y|, r)``: ``a·b`` when the corner (a, b) is inside the disc, else the rectangle up to
    ``a' = √(r² − b²)`` plus ``∫_{a'}^{a} √(r² − u²) du = ½[u√(r² − u²) + r² asin(u/r)]_{a'}^{a}``."""
    x, y = np.broadcast_arrays(x, y)
    a = np.minimum(np.abs(x), r)
    b = np.minimum(np.abs(y), r)
    r2 = r * r
    out = a * b
    cut = a * a + b * b > r2
    if np.any(cut):
        ac, bc = a[cut], b[cut]
        a1 = np.sqrt(np.maximum(r2 - bc * bc, 0.0))
        b1 = np.sqrt(np.maximum(r2 - ac * ac, 0.0))
        out[cut] = a1 * bc + 0.5 * (ac * b1 - a1 * bc + r2 * (np.arcsin(np.minimum(ac / r, 1.0))
                                                             - np.arcsin(np.minimum(a1 / r, 1.0))))
    return np.sign(x) * np.sign(y) * out


def square_quadrant_areas(spot_centre_mm, side_mm: float, radius_mm: float) -> np.ndarray:
    """Lit areas A1..A4 (N, 4) of axis-aligned square spots ∩ the photodiode disc ∩ quadrant k (1: +x +y,
    2: −x +y, 3: −x −y, 4: +x −y): what :func:`lps.qada.geometry.quadrant_areas` gives for ``delta_rad = 0``,
    from 9 corner areas per spot (:func:`_corner_area`, inclusion–exclusion over the grid
    ``{x0, clip(0), x1} × {y0, clip(0), y1}``) instead of polygon clipping: the first reflections'
    hundreds of patch spots per frame in a fraction of the time.

    Examples
    --------
    >>> from lps.qada.geometry import quadrant_areas
    >>> s = np.array([[0.2, -0.1], [3.0, 1.5], [-4.5, 0.3], [0.0, 0.0]])
    >>> bool(np.allclose(square_quadrant_areas(s, 2.75, 3.9), quadrant_areas(s, 2.75, 3.9), atol=1e-12))
    True
    """
    s = np.atleast_2d(np.asarray(spot_centre_mm, dtype=float))
    h = 0.5 * float(side_mm)
    xs = np.stack([s[:, 0] - h, np.clip(0.0, s[:, 0] - h, s[:, 0] + h), s[:, 0] + h], axis=1)   # (N, 3)
    ys = np.stack([s[:, 1] - h, np.clip(0.0, s[:, 1] - h, s[:, 1] + h), s[:, 1] + h], axis=1)
    F = _corner_area(xs[:, :, None], ys[:, None, :], float(radius_mm))                         # (N, 3, 3)

    def rect(i, j):      # [xs_i, xs_i+1] x [ys_j, ys_j+1]
        return F[:, i + 1, j + 1] - F[:, i, j + 1] - F[:, i + 1, j] + F[:, i, j]

    return np.stack([rect(1, 1), rect(0, 1), rect(0, 0), rect(1, 0)], axis=1)


def shot_noise_sigma_a(current_a, bandwidth_hz: float) -> np.ndarray:
    """Shot-noise standard deviation ``sqrt(2 q I B)`` (A) of a DC photocurrent I over bandwidth B."""
    return np.sqrt(2.0 * ELEMENTARY_CHARGE_C * np.clip(np.asarray(current_a, dtype=float), 0.0, None)
                   * bandwidth_hz)


_AMBIENT_KEYS = ("dc_w_m2", "dc_lux", "flicker_depth", "flicker_harmonics", "mains_hz", "flicker_phase_rad",
                 "sun_w_m2", "sun_lux")


@dataclass(frozen=True)
class Ambient:
    """Ambient light at the receiver aperture (module docstring): irradiances in W/m².

    Examples
    --------
    >>> a = Ambient.from_dict({"dc_lux": 300, "flicker_depth": 0.1})
    >>> a.dc_w_m2
    3.0
    >>> a.photocurrent_a(np.array([0.0]), 1e-5, 0.65).round(12).tolist()
    [2.21325e-05]
    """

    dc_w_m2: float = 0.0
    flicker_depth: float = 0.0
    flicker_harmonics: tuple = (1.0, 0.25, 0.1)
    mains_hz: float = 50.0
    flicker_phase_rad: float = 0.0
    sun_w_m2: float = 0.0

    def __post_init__(self):
        for key in ("dc_w_m2", "sun_w_m2", "flicker_depth"):
            v = float(getattr(self, key))
            if not (np.isfinite(v) and v >= 0):
                raise ConfigError(f"ambient.{key}", f"must be a finite value >= 0, got {v}")
            object.__setattr__(self, key, v)
        if not (np.isfinite(self.mains_hz) and self.mains_hz > 0):
            raise ConfigError("ambient.mains_hz", f"must be > 0, got {self.mains_hz}")
        h = tuple(float(x) for x in self.flicker_harmonics)
        if not all(np.isfinite(h)):
            raise ConfigError("ambient.flicker_harmonics", f"must be finite, got {self.flicker_harmonics}")
        object.__setattr__(self, "flicker_harmonics", h)

    @classmethod
    def from_dict(cls, d: dict | None, prefix: str = "ambient", source: str | None = None) -> Ambient:
        d = dict(d or {})
        for key in d:
            if key not in _AMBIENT_KEYS:
                raise ConfigError(f"{prefix}.{key}", f"unknown key; expected one of {', '.join(_AMBIENT_KEYS)}",
                                  source)
        for lux, wm2 in (("dc_lux", "dc_w_m2"), ("sun_lux", "sun_w_m2")):
            if lux in d:
                if wm2 in d:
                    raise ConfigError(f"{prefix}.{lux}", f"give {lux} or {wm2}, not both", source)
                d[wm2] = float(d.pop(lux)) / LUMINOUS_EFFICACY_LM_PER_W
        try:
            return cls(**d)
        except ConfigError as e:
            raise ConfigError(f"{prefix}.{e.key.split('.', 1)[-1]}", str(e).split(": ", 1)[-1], source) from None
        except (TypeError, ValueError) as e:
            raise ConfigError(prefix, str(e), source) from None

    @property
    def steady_w_m2(self) -> float:
        return self.dc_w_m2 + self.sun_w_m2

    def irradiance_w_m2(self, t_s: np.ndarray) -> np.ndarray:
        """Total ambient irradiance (n,) at times ``t_s``: DC + flicker + sun."""
        t = np.asarray(t_s, dtype=float)
        e = np.full(t.shape, self.steady_w_m2)
        if self.flicker_depth > 0 and self.dc_w_m2 > 0:
            f0 = 2.0 * self.mains_hz
            for j, h in enumerate(self.flicker_harmonics, start=1):
                if h:
                    e += self.dc_w_m2 * self.flicker_depth * h * np.cos(2 * np.pi * j * f0 * t
                                                                       + j * self.flicker_phase_rad)
        return e

    def photocurrent_a(self, t_s: np.ndarray, area_m2: float, responsivity_a_per_w: float) -> np.ndarray:
        """Total ambient photocurrent (n,) through an aperture of ``area_m2`` (each quadrant gets a quarter)."""
        return responsivity_a_per_w * area_m2 * self.irradiance_w_m2(t_s)

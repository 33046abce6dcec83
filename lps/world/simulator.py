"""The optical world: what the four QADA quadrants put out for a receiver pose (thesis §3.1, §4.2, §3.3).

Model, per beacon i and receiver pose (t, R) (receiver → world, :mod:`lps.conventions`)
---------------------------------------------------------------------------------------
1. **Geometry** (one geometry for simulator and estimator: :mod:`lps.qada.geometry`). The ideal image
   point ``u_i = project(b_i, t, R, h_ap)``; the spot centre ``s_i = spot_centre_from_image_point(u_i,
   intr)`` (Eq. 4.39 inverted, with the *true* intrinsics); the lit areas
   ``A_k = quadrant_areas(s_i, l, r, δ)``. The receiver's field of view is this geometry: a spot off the
   photodiode lights nothing.
2. **Power**. LOS DC gain ``H_i`` (:func:`lps.world.channel.los_gain`, REFERENCES §3) with the Lambertian
   order from the beam angle, the aperture area ``l²`` as collecting area, zero behind the receiver or
   outside the LED's cone. Quadrant photocurrent ``i_k = R_λ · P_i · H_i · A_k / l²`` (the spot carries the
   power through the aperture uniformly over its area l²), ``R_λ`` = 0.65 A/W (IR) or 0.40 A/W (visible);
   quadrant voltage ``v_k = G_TIA · i_k`` (transimpedance, configurable; the thesis does not give the
   board's value: the default 50 kΩ puts the default scene — 1.5 W IR beacons 3.4 m above — at a v_sum
   of a few tens of mV, so the front end's AGC settles around gain 40 on v_sum and 100 on v_LR, v_BT,
   inside the range of its potentiometer).
   ``power_w`` is taken as the amplitude of the LED's modulated optical power: beacon i contributes
   ``v_k,i · w_i[n]`` with ``w_i`` its unit emission (:func:`lps.beacons.emission.cell_emission`). The
   LED's mean power (taken equal to ``power_w``) is a DC level the band-pass removes; it only enters the
   absolute noise model through its shot noise.
3. **First reflections** (``reflections=True``). The room's walls (optionally floor and ceiling,
   :meth:`lps.world.room.Room.patches`) are cut into patches of side ``patch_size_m`` (default 0.25 m:
   896 wall patches in the default 4 × 4 × 3.4 m room). Each patch is a Lambertian point reflector with
   the dH of REFERENCES §3 (:func:`lps.world.channel.first_reflection_gain`); its light enters through the
   aperture from the patch's direction, so it makes its own spot at ``project(patch)`` with its own areas,
   added to beacon i's four amplitudes (same code, same delay: path differences are a few ns).
   Because that spot sits elsewhere on the quadrants, the combined ratios move from the beacon's towards
   the reflection's — the multipath bias (REFERENCES §3). Cost: one ``quadrant_areas`` call over the
   patches that face the receiver and whose spot can touch the photodiode (~600 at 0.25 m, ~10 ms on one
   core; cost ∝ 1/patch²). Discretisation error (against 0.05 m patches): at 0.25 m the reflected power
   is within 0.5 % (1 m from a wall) and 1 % (0.3 m from it), the ratios within 1e-4 and 4e-3; keep
   patches below the receiver's distance to the nearest wall. Occlusion is not modelled (empty room).
4. **Ambient light** (:class:`lps.world.channel.Ambient`): DC, 100 Hz flicker and harmonics, sunlight;
   equal on all quadrants (thesis §6.1), so it cancels in v_LR, v_BT and the band-pass removes it from
   v_sum.
5. **Noise**, white Gaussian, on the quadrant signals (before the band-pass); by default iid on the four.
   With ``snr_db`` set (thesis §3.3 uses 10 dB): ``SNR = 10·log10(P_sum / σ_sum²)`` where ``P_sum`` is
   the mean square of the noise-free beacon part of ``v_sum`` over the frame (pre-roll excluded) and
   ``σ_sum² = 4 σ_q²`` the noise variance of ``v_sum``; so ``σ_q = sqrt(P_sum / (4·10^(SNR/10)))``. The
   SNR stands for every noise source together (ambient shot noise is not added on top). With
   ``snr_db=None`` (absolute): ``σ_q² = e_n²·B + G_TIA²·2q·I_q·B`` with the amplifier density
   e_n = 15 nV/√Hz (§3.1.2), B = f_s/2, and I_q the DC photocurrent per quadrant (ambient steady light
   / 4 plus the beacons' mean currents). When no beacon reaches the photodiode, the SNR mode falls back
   to the absolute noise (there is no signal to refer to).

   ``noise_model`` chooses where that noise enters (same σ_sum², so the same SNR on v_sum):

   * ``"quadrant"`` (default): iid on the four quadrant outputs, as above. v_LR and v_BT carry the same
     noise power as v_sum, so the ratio noise enters p_x, p_y and |p| alike.
   * ``"sum"``: the thesis' apparent model (§3.3, §4.3.1: "a Gaussian noise has been added in the
     received signal"; its Table 3.5 has 0.01 cm x/y spread with 3.5 cm z spread at the centre point,
     which only noise on v_sum alone gives). The noise enters before the quadrant split: ONE sample
     ``n[k]`` per time step, added to all four quadrants (common mode), with ``σ_c = σ_sum / 4``, i.e.
     ``σ_c = sqrt(P_sum / (16·10^(SNR/10)))`` (absolute mode: ``σ_c = σ_q / 2``). Then v_sum carries
     ``4·n`` and v_LR, v_BT carry no noise at all: ``p = r / (s + 4n)`` scales radially.
   * ``"thesis"``: our reading of the thesis' SNR, the one that reproduces its chapter-3 tables
     (docs/reproduction.md). Common mode as ``"sum"``, but the 10 dB refer the noise added to *each*
     quadrant output to the power of the *whole* received signal: ``σ_c = sqrt(P_sum / 10^(SNR/10))``
     (what ``awgn(received, SNR, 'measured')`` and that noise on every quadrant signal give). On v_sum
     this is SNR − 12 dB by the definition above; ``Rendered.snr_db`` reports the model's own figure
     (SNR as set). Absolute mode: as ``"sum"``.

Examples
--------
>>> import numpy as np
>>> from lps.beacons import default_cell
>>> world = OpticalWorld(default_cell(), reflections=False, snr_db=None)
>>> sig = world.beacon_signals([1.0, 1.0, 0.0], np.eye(3))
>>> sig.visible.tolist()
[True, True, True, True]
>>> world.quadrant_signals([1.0, 1.0, 0.0], np.eye(3), 1000).shape
(4, 1000)
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

from lps import constants as C
from lps.beacons.emission import cell_emission
from lps.conventions import project
from lps.errors import ConfigError
from lps.qada.geometry import Intrinsics, in_field_of_view, quadrant_areas, spot_centre_from_image_point
from lps.world.channel import (
    LED_CONES,
    Ambient,
    FirstReflections,
    lambertian_order,
    los_gain,
    shot_noise_sigma_a,
    square_quadrant_areas,
)
from lps.world.room import Room
from lps.world.walls import los_blocked

__all__ = ["NOISE_MODELS", "BeaconSignals", "OpticalWorld", "Rendered", "WorldOptions", "beacon_signals_many",
           "responsivity_a_per_w"]

NOISE_MODELS = ("quadrant", "sum", "thesis")   # where the noise enters and what it is referred to (module doc, 5.)


def responsivity_a_per_w(light: str) -> float:
    """QADA responsivity for a beacon's light (§3.1.2): 0.65 A/W infrared, 0.40 A/W visible."""
    if light == "ir":
        return C.RESPONSIVITY_IR_A_PER_W
    if light == "visible":
        return C.RESPONSIVITY_VISIBLE_A_PER_W
    raise ConfigError("light", f"must be 'ir' or 'visible', got {light!r}")


@dataclass(frozen=True)
class BeaconSignals:
    """Per-beacon quadrant amplitudes (V at the transimpedance outputs) and truth for one pose."""

    los_v: np.ndarray            # (K, 4) line-of-sight amplitudes, quadrants 1..4
    reflected_v: np.ndarray      # (K, 4) first-reflection amplitudes (zeros without reflections)
    image_points_mm: np.ndarray  # (K, 2) ideal image points; 0 where the beacon is behind the receiver
    in_front: np.ndarray         # (K,) beacon in front of the aperture (Z_r > 0)
    visible: np.ndarray          # (K,) lit, and in the field of view (geometry.in_field_of_view)
    los_gain: np.ndarray         # (K,) H_i
    spot_centres_mm: np.ndarray  # (K, 2) spot centres (0 where not in front)
    dc_current_a: float = 0.0    # beacons' mean photocurrent per quadrant (shot noise)

    @property
    def total_v(self) -> np.ndarray:
        return self.los_v + self.reflected_v


@dataclass
class Rendered:
    """One rendered acquisition window: quadrant voltages and what produced them."""

    quadrant_volts: np.ndarray   # (4, n_preroll + n)
    signals: BeaconSignals
    sigma_q_v: float             # noise standard deviation per quadrant (common to all four with "sum")
    snr_db: float                # achieved SNR by the module's definition (inf without noise)
    signal_power_v2: float       # P_sum
    n_preroll: int
    noise_model: str = "quadrant"


_OPTION_KEYS = ("room", "ambient", "multipath", "noise", "patch_size_m", "reflect_floor", "reflect_ceiling", "snr_db",
                "transimpedance_v_per_a", "noise_density_v_per_sqrt_hz", "led_cone", "noise_model", "walls")


@dataclass(frozen=True)
class WorldOptions:
    """Everything about the world except the cell and the receiver (module docstring)."""

    room: Room = field(default_factory=Room)
    ambient: Ambient = field(default_factory=Ambient)
    multipath: bool = True
    noise: bool = True
    patch_size_m: float = 0.25
    reflect_floor: bool = False
    reflect_ceiling: bool = False
    snr_db: float | None = C.SIMULATION_SNR_DB
    transimpedance_v_per_a: float = 5e4
    noise_density_v_per_sqrt_hz: float = C.NOISE_DENSITY_V_PER_SQRT_HZ
    led_cone: str = "hemisphere"
    noise_model: str = "quadrant"
    walls: tuple = ()            # site walls blocking the line of sight: (x0, y0, x1, y1, top_m) rows, lps.world.walls

    @classmethod
    def from_dict(cls, d: dict | None, prefix: str = "world", source: str | None = None) -> WorldOptions:
        """From a TOML table with the field names (``room`` and ``ambient`` sub-tables)."""
        d = dict(d or {})
        for key in d:
            if key not in _OPTION_KEYS:
                raise ConfigError(f"{prefix}.{key}", f"unknown key; expected one of {', '.join(_OPTION_KEYS)}",
                                  source)
        kw = dict(d)
        if "room" in kw and not isinstance(kw["room"], Room):
            kw["room"] = Room.from_dict(kw["room"], f"{prefix}.room", source)
        if "ambient" in kw and not isinstance(kw["ambient"], Ambient):
            kw["ambient"] = Ambient.from_dict(kw["ambient"], f"{prefix}.ambient", source)
        if "walls" in kw:
            kw["walls"] = tuple(tuple(float(v) for v in row) for row in kw["walls"])
        opts = cls(**kw)
        opts.validate(prefix, source)
        return opts

    def validate(self, prefix: str = "world", source: str | None = None) -> None:
        def bad(key, msg):
            raise ConfigError(f"{prefix}.{key}", msg, source)

        for key in ("multipath", "noise", "reflect_floor", "reflect_ceiling"):
            if not isinstance(getattr(self, key), (bool, np.bool_)):
                bad(key, f"must be true or false, got {getattr(self, key)!r}")
        if not (np.isfinite(self.patch_size_m) and self.patch_size_m > 0):
            bad("patch_size_m", f"must be > 0, got {self.patch_size_m}")
        if self.snr_db is not None and not np.isfinite(self.snr_db):
            bad("snr_db", f"must be finite (or absent for absolute noise), got {self.snr_db}")
        if not (np.isfinite(self.transimpedance_v_per_a) and self.transimpedance_v_per_a > 0):
            bad("transimpedance_v_per_a", f"must be > 0, got {self.transimpedance_v_per_a}")
        if not (np.isfinite(self.noise_density_v_per_sqrt_hz) and self.noise_density_v_per_sqrt_hz >= 0):
            bad("noise_density_v_per_sqrt_hz", f"must be >= 0, got {self.noise_density_v_per_sqrt_hz}")
        if self.led_cone not in LED_CONES:
            bad("led_cone", f"must be one of {', '.join(LED_CONES)}, got {self.led_cone!r}")
        if self.noise_model not in NOISE_MODELS:
            bad("noise_model", f"must be one of {', '.join(NOISE_MODELS)}, got {self.noise_model!r}")
        for i, row in enumerate(self.walls):
            if len(row) != 5 or not all(np.isfinite(row[:4])) or not row[4] > 0:
                bad(f"walls[{i}]", f"must be (x0, y0, x1, y1, top_m > 0), got {row!r}")

    def replace(self, **kw) -> WorldOptions:
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d.update(kw)
        return WorldOptions(**d)


class OpticalWorld:
    """The optical channel from a cell's beacons to one QADA receiver (module docstring).

    Parameters
    ----------
    cell : lps.beacons.cell.CellConfig
    intrinsics : Intrinsics, optional
        The *true* receiver (default ``Intrinsics()``).
    room : Room, optional
    ambient : Ambient, optional
    reflections : bool
        First reflections on (``False`` gives line of sight only).
    snr_db : float or None
        SNR of the module's definition, or None for the absolute noise model.
    rng : numpy.random.Generator, optional
        Default noise source of :meth:`render` (callers may pass one per call).
    **options
        Other :class:`WorldOptions` fields (``patch_size_m``, ``transimpedance_v_per_a``, ...).
    """

    def __init__(self, cell, intrinsics: Intrinsics | None = None, room: Room | None = None,
                 ambient: Ambient | None = None, reflections: bool = True, snr_db: float | None = C.SIMULATION_SNR_DB,
                 rng: np.random.Generator | None = None, **options):
        base = WorldOptions(**options) if options else WorldOptions()
        self.options = base.replace(room=room or base.room, ambient=ambient or base.ambient,
                                    multipath=bool(reflections), snr_db=snr_db)
        self.options.validate()
        self.cell = cell
        self.intrinsics = intrinsics or Intrinsics()
        self.rng = rng if rng is not None else np.random.default_rng()
        b = cell.beacons
        self.beacon_m = cell.beacon_positions_m()
        self.beacon_axis = np.array([bb.boresight for bb in b], dtype=float).reshape(-1, 3)
        self.beam_deg = np.array([bb.beam_angle_deg for bb in b], dtype=float)
        self.m = lambertian_order(self.beam_deg)
        self.power_w = np.array([bb.power_w for bb in b], dtype=float)
        self.resp = np.array([responsivity_a_per_w(bb.light) for bb in b], dtype=float)
        self.sample_rate_hz = float(cell.carrier.sample_rate_hz)
        self.area_m2 = (self.intrinsics.side_mm * 1e-3) ** 2
        o = self.options
        self.patches = (o.room.patches(o.patch_size_m, floor=o.reflect_floor, ceiling=o.reflect_ceiling)
                        if o.multipath else None)
        self._emission_cache: dict[tuple[int, int], np.ndarray] = {}
        self._pose_cache: tuple[bytes, BeaconSignals] | None = None

    @classmethod
    def from_options(cls, cell, intrinsics: Intrinsics | None, options: WorldOptions,
                     rng: np.random.Generator | None = None) -> OpticalWorld:
        kw = {f.name: getattr(options, f.name) for f in fields(options)}
        room, ambient, multipath, snr = kw.pop("room"), kw.pop("ambient"), kw.pop("multipath"), kw.pop("snr_db")
        return cls(cell, intrinsics, room, ambient, multipath, snr, rng, **kw)

    # --- per pose -----------------------------------------------------------------------------
    def _areas_fraction(self, u_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Spot centres (N, 2) and quadrant fractions A_k / l² (N, 4) of image points (N, 2)."""
        intr = self.intrinsics
        s = spot_centre_from_image_point(u_mm, intr)
        frac = np.zeros((s.shape[0], 4))
        # only spots that can touch the disc: the spot reaches l/sqrt(2) from its centre
        near = np.hypot(s[:, 0], s[:, 1]) < intr.radius_mm + intr.side_mm * 0.7072
        if np.any(near):
            frac[near] = quadrant_areas(s[near], intr.side_mm, intr.radius_mm, intr.delta_rad) / intr.side_mm**2
        frac[frac < 1e-12] = 0.0      # rounding residue of an unlit quadrant (~1e-17 mm²) is no light
        return s, frac

    def _first_reflections(self) -> FirstReflections:
        """The LED -> patch leg of the first reflections, computed once per beacon layout
        (:class:`lps.world.channel.FirstReflections`)."""
        key = (self.beacon_m.tobytes(), self.beacon_axis.tobytes(), self.m.tobytes(), self.beam_deg.tobytes())
        cached = getattr(self, "_refl_cache", None)
        if cached is None or cached[0] != key:
            p = self.patches
            cached = self._refl_cache = (key, FirstReflections(
                self.beacon_m, self.beacon_axis, self.m, p.centres_m, p.normals, p.areas_m2, p.reflectance,
                self.beam_deg, self.options.led_cone))
        return cached[1]

    def _patch_fractions(self, u_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`_areas_fraction` for the first reflections' patch spots: the same areas, in closed form
        for an unrotated aperture (:func:`lps.world.channel.square_quadrant_areas`), else the polygon
        clipping of :func:`lps.qada.geometry.quadrant_areas`."""
        intr = self.intrinsics
        if intr.delta_rad != 0.0:
            return self._areas_fraction(u_mm)
        s = spot_centre_from_image_point(u_mm, intr)
        frac = np.zeros((s.shape[0], 4))
        near = np.hypot(s[:, 0], s[:, 1]) < intr.radius_mm + intr.side_mm * 0.7072
        if np.any(near):
            frac[near] = square_quadrant_areas(s[near], intr.side_mm, intr.radius_mm) / intr.side_mm**2
        frac[frac < 1e-12] = 0.0
        return s, frac

    def beacon_signals(self, position_m, R) -> BeaconSignals:
        """Quadrant amplitudes of every beacon (LOS and first reflections) and the truth at a pose."""
        t = np.asarray(position_m, dtype=float).reshape(3)
        R = np.asarray(R, dtype=float).reshape(3, 3)
        key = t.tobytes() + R.tobytes()
        if self._pose_cache is not None and self._pose_cache[0] == key:   # static receivers: compute once
            return self._pose_cache[1]
        sig = self._beacon_signals(t, R)
        self._pose_cache = (key, sig)
        return sig

    def _los_spots(self, t: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Image points (K, 2), in-front mask (K,), spot centres (K, 2; 0 where not in front) and the mask of
        spots that can touch the photodiode (K,): the LOS geometry up to the area integral."""
        intr = self.intrinsics
        u = project(self.beacon_m, t, R, intr.h_ap_mm)
        in_front = np.all(np.isfinite(u), axis=1)
        s = np.zeros((u.shape[0], 2))
        if np.any(in_front):
            s[in_front] = spot_centre_from_image_point(u[in_front], intr)
        near = in_front & (np.hypot(s[:, 0], s[:, 1]) < intr.radius_mm + intr.side_mm * 0.7072)
        return u, in_front, s, near

    def _beacon_signals(self, t: np.ndarray, R: np.ndarray, los: tuple | None = None) -> BeaconSignals:
        """``los``: ``(spot centres (K, 2), fractions A_k / l² (K, 4))`` already computed (the batched path of
        :func:`beacon_signals_many`); None computes them here."""
        o, intr = self.options, self.intrinsics
        K = self.beacon_m.shape[0]
        u = project(self.beacon_m, t, R, intr.h_ap_mm)
        in_front = np.all(np.isfinite(u), axis=1)
        u0 = np.where(in_front[:, None], u, 0.0)
        if los is not None:
            s, frac = los
        else:
            s = np.zeros((K, 2))
            frac = np.zeros((K, 4))
            if np.any(in_front):
                s[in_front], frac[in_front] = self._areas_fraction(u[in_front])
        H, _, _ = los_gain(self.beacon_m, self.beacon_axis, self.m, t, R[:, 2], self.area_m2, self.beam_deg,
                           o.led_cone)
        if o.walls:                                   # a site's walls block the line of sight
            H = np.where(los_blocked(self.beacon_m, t, o.walls)[0], 0.0, H)
        scale = self.resp * self.power_w * o.transimpedance_v_per_a           # V per unit gain
        los = (scale * H)[:, None] * frac
        refl = np.zeros((K, 4))
        if self.patches is not None and len(self.patches):
            p = self.patches
            up = project(p.centres_m, t, R, intr.h_ap_mm)
            ok = np.all(np.isfinite(up), axis=1)
            if np.any(ok):
                _, pf = self._patch_fractions(up[ok])
                lit = pf.sum(axis=1) > 0
                if np.any(lit):
                    idx = np.flatnonzero(ok)[lit]
                    dH = self._first_reflections().gain(t, R[:, 2], self.area_m2, idx)
                    refl = scale[:, None] * (dH @ pf[lit])
        visible = self._visibility(in_front, H, frac, s, intr)
        dc = float((self.resp * self.power_w * H * frac.sum(axis=1)).sum() / 4.0)
        for a in (los, refl, u0, in_front, visible, H, s):
            a.setflags(write=False)        # shared through the pose cache
        return BeaconSignals(los_v=los, reflected_v=refl, image_points_mm=u0, in_front=in_front, visible=visible,
                             los_gain=H, spot_centres_mm=s, dc_current_a=dc)

    @staticmethod
    def _visibility(in_front: np.ndarray, H: np.ndarray, frac: np.ndarray, s: np.ndarray, intr) -> np.ndarray:
        """A beacon is visible when in front of the aperture, inside its LED's cone, its spot lights the
        photodiode and it lies in the field of view (``geometry.in_field_of_view``, the estimator's own
        gate; ``[..., K]`` masks; ``frac`` ``[..., K, 4]``, ``s`` ``[..., K, 2]`` spot centres): the one
        definition, single or batched."""
        fov = in_field_of_view(s.reshape(-1, 2), intr).reshape(s.shape[:-1])
        return in_front & (H > 0) & (frac.sum(axis=-1) > 0) & fov

    def _batch_key(self):
        """Worlds with the same key share beacons, photodiode and LOS options (one vectorised geometry)."""
        if self.patches is not None:
            return None
        o = self.options
        return (self.beacon_m.tobytes(), self.beacon_axis.tobytes(), self.m.tobytes(), self.beam_deg.tobytes(),
                (self.resp * self.power_w).tobytes(), self.intrinsics, o.transimpedance_v_per_a, o.led_cone, o.walls)

    def truth(self, position_m, R) -> tuple[np.ndarray, np.ndarray]:
        """Ideal image points (K, 2) mm (0 where behind) and the ``visible`` mask (K,)."""
        sig = self.beacon_signals(position_m, R)
        return sig.image_points_mm, sig.visible

    # --- signals ------------------------------------------------------------------------------
    def emission(self, n_samples: int, start_sample: int = 0) -> np.ndarray:
        """(K, n) unit emissions for samples ``start_sample ...`` counted from the sync (negative: dark)."""
        key = (int(start_sample), int(n_samples))
        e = self._emission_cache.get(key)
        if e is None:
            s0, n = key
            K = self.beacon_m.shape[0]
            if s0 >= 0:
                e = cell_emission(self.cell, n, s0)
            else:
                dark = min(-s0, n)
                e = np.concatenate([np.zeros((K, dark)), cell_emission(self.cell, n - dark, 0)], axis=1)
            if len(self._emission_cache) >= 4:
                self._emission_cache.pop(next(iter(self._emission_cache)))
            self._emission_cache[key] = e
        return e

    def noise_sigma_absolute_v(self, signals: BeaconSignals) -> float:
        """Per-quadrant noise σ (V) of the absolute model: amplifier density + shot noise."""
        o = self.options
        bw = self.sample_rate_hz / 2.0
        amb = o.ambient.steady_w_m2 * self.area_m2 * float(np.mean(self.resp)) / 4.0
        shot = shot_noise_sigma_a(amb + signals.dc_current_a, bw) * o.transimpedance_v_per_a
        return float(np.sqrt(o.noise_density_v_per_sqrt_hz**2 * bw + shot**2))

    def render(self, position_m, R, n_samples: int, *, start_sample: int = 0, n_preroll: int = 0,
               t0_s: float = 0.0, rng: np.random.Generator | None = None, noise: bool | None = None) -> Rendered:
        """Quadrant voltages (4, n_preroll + n_samples) for a static pose over one window.

        Sample ``n_preroll`` is ``start_sample`` samples after the sync and happens at time ``t0_s``;
        the ``n_preroll`` samples before it (what the receiver saw before, for settling the front end's
        band-pass) contain ambient light, noise and, in back-to-back operation, earlier emission.
        ``noise=False`` (default: ``options.noise``) renders the noise-free signals.
        """
        n, pre = int(n_samples), int(n_preroll)
        if n < 1 or pre < 0:
            raise ConfigError("n_samples", f"need n_samples >= 1 and n_preroll >= 0, got {n}, {pre}")
        sig = self.beacon_signals(position_m, R)
        o = self.options
        E = self.emission(pre + n, int(start_sample) - pre)
        v = sig.total_v.T @ E                                                  # (4, pre + n)
        p_sum = float(np.mean(v[:, pre:].sum(axis=0) ** 2))
        amb = o.ambient
        if amb.steady_w_m2 > 0 or (amb.flicker_depth > 0 and amb.dc_w_m2 > 0):
            tt = float(t0_s) + (np.arange(pre + n) - pre) / self.sample_rate_hz
            i_amb = amb.photocurrent_a(tt, self.area_m2, float(np.mean(self.resp)))
            v += (o.transimpedance_v_per_a / 4.0) * i_amb[None, :]
        # SNR = P_sum / (k·σ²): k = 4 for 4 iid quadrants and 4² for one common sample (both on v_sum);
        # k = 1 for "thesis", whose σ per quadrant output is referred to the whole signal (module doc, 5.)
        common = o.noise_model in ("sum", "thesis")
        k_sum = {"quadrant": 4.0, "sum": 16.0, "thesis": 1.0}[o.noise_model]
        if not (o.noise if noise is None else noise):
            sigma = 0.0
        elif o.snr_db is not None and p_sum > 0:
            sigma = float(np.sqrt(p_sum / (k_sum * 10.0 ** (o.snr_db / 10.0))))
        else:
            sigma = self.noise_sigma_absolute_v(sig) * (0.5 if common else 1.0)
        if sigma > 0:
            gen = rng if rng is not None else self.rng
            if common:
                v += sigma * gen.standard_normal(v.shape[1])[None, :]
            else:
                v += sigma * gen.standard_normal(v.shape)
        if p_sum <= 0:
            snr = float("-inf")
        elif sigma <= 0:
            snr = float("inf")
        else:
            snr = float(10.0 * np.log10(p_sum / (k_sum * sigma**2)))
        return Rendered(quadrant_volts=v, signals=sig, sigma_q_v=sigma, snr_db=snr, signal_power_v2=p_sum,
                        n_preroll=pre, noise_model=o.noise_model)

    def quadrant_signals(self, position_m, R, n_samples: int, **kwargs) -> np.ndarray:
        """(4, n_preroll + n) volts at the transimpedance outputs (see :meth:`render`)."""
        return self.render(position_m, R, n_samples, **kwargs).quadrant_volts


def beacon_signals_many(worlds, positions_m, rotations) -> list[BeaconSignals]:
    """:meth:`OpticalWorld.beacon_signals` of many (world, pose) pairs, the line-of-sight areas of all of
    them in one :func:`~lps.qada.geometry.quadrant_areas` call per distinct photodiode geometry.

    The same numbers as one call per pair (the area integral is per spot); what is saved is the per-call
    overhead, which dominates for a handful of beacons (a fleet of receivers in one process). Each world's
    pose cache is used and filled as by :meth:`OpticalWorld.beacon_signals`.
    """
    out: list[BeaconSignals | None] = [None] * len(worlds)
    todo = []
    los_groups: dict[tuple, list] = {}
    for i, (w, t, R) in enumerate(zip(worlds, positions_m, rotations)):
        t = np.asarray(t, dtype=float).reshape(3)
        R = np.asarray(R, dtype=float).reshape(3, 3)
        key = t.tobytes() + R.tobytes()
        if w._pose_cache is not None and w._pose_cache[0] == key:
            out[i] = w._pose_cache[1]
            continue
        bk = w._batch_key()
        if bk is not None:                 # line of sight only: vectorised over the receivers below
            los_groups.setdefault(bk, []).append((i, w, t, R, key))
            continue
        _, _, s, near = w._los_spots(t, R)
        intr = w.intrinsics
        todo.append((i, w, t, R, key, s, near, (intr.side_mm, intr.radius_mm, intr.delta_rad)))
    groups: dict[tuple, list] = {}
    for item in todo:
        groups.setdefault(item[7], []).append(item)
    for (side, radius, delta), items in groups.items():
        spots = [it[5][it[6]] for it in items]
        n_near = [len(x) for x in spots]
        areas = (quadrant_areas(np.concatenate(spots), side, radius, delta) / side**2 if sum(n_near)
                 else np.zeros((0, 4)))
        areas[areas < 1e-12] = 0.0      # as OpticalWorld._areas_fraction
        start = 0
        for it, n in zip(items, n_near):
            i, w, t, R, key, s, near, _ = it
            frac = np.zeros((s.shape[0], 4))
            frac[near] = areas[start:start + n]
            start += n
            sig = w._beacon_signals(t, R, los=(s, frac))
            w._pose_cache = (key, sig)
            out[i] = sig
    for items in los_groups.values():
        if len(items) == 1:                # one receiver: the plain path has less overhead
            i, w, t, R, key = items[0]
            out[i] = w.beacon_signals(t, R)
            continue
        for (i, w, _, _, key), sig in zip(items, _los_signals_many([it[1] for it in items], np.stack([it[2] for it in items]),
                                                                   np.stack([it[3] for it in items]))):
            w._pose_cache = (key, sig)
            out[i] = sig
    return out


def _los_signals_many(worlds, t: np.ndarray, R: np.ndarray) -> list[BeaconSignals]:
    """:meth:`OpticalWorld._beacon_signals` without reflections for R receivers of worlds sharing one
    ``_batch_key``, vectorised: positions ``t`` (R, 3), rotations ``R`` (R, 3, 3). The same formulas —
    the projection of :func:`lps.conventions.project` (``-h_ap·(X/Z, Y/Z)`` with ``(X, Y, Z) = Rᵀ(b − t)``),
    spot centres and areas of :mod:`lps.qada.geometry`, :func:`los_gain` with (R, 3) receivers — on
    (R, K) arrays instead of a loop."""
    w0 = worlds[0]
    o, intr = w0.options, w0.intrinsics
    q = np.einsum("rkj,rji->rki", w0.beacon_m[None, :, :] - t[:, None, :], R)     # receiver frame, (R, K, 3)
    in_front = q[..., 2] > 0
    u = np.full(q.shape[:2] + (2,), np.nan)
    u[in_front] = -intr.h_ap_mm * q[in_front][:, :2] / q[in_front][:, 2:3]
    s = np.zeros(u.shape)
    frac = np.zeros(q.shape[:2] + (4,))
    if np.any(in_front):
        s[in_front] = spot_centre_from_image_point(u[in_front], intr)
        near = in_front & (np.hypot(s[..., 0], s[..., 1]) < intr.radius_mm + intr.side_mm * 0.7072)
        if np.any(near):
            frac[near] = quadrant_areas(s[near], intr.side_mm, intr.radius_mm, intr.delta_rad) / intr.side_mm**2
        frac[frac < 1e-12] = 0.0      # as _areas_fraction
    H = los_gain(w0.beacon_m, w0.beacon_axis, w0.m, t, R[:, :, 2], w0.area_m2, w0.beam_deg, o.led_cone)[0]
    if o.walls:
        H = np.where(los_blocked(w0.beacon_m, t, o.walls), 0.0, H)
    scale = w0.resp * w0.power_w * o.transimpedance_v_per_a
    los = (scale * H)[..., None] * frac
    lit = frac.sum(axis=-1)
    visible = OpticalWorld._visibility(in_front, H, frac, s, intr)
    dc = (w0.resp * w0.power_w * H * lit).sum(axis=-1) / 4.0
    u0 = np.where(in_front[..., None], u, 0.0)
    refl = np.zeros(los.shape[1:])
    out = []
    for r in range(t.shape[0]):
        parts = (los[r].copy(), refl, u0[r].copy(), in_front[r].copy(), visible[r].copy(), H[r].copy(), s[r].copy())
        for a in parts:
            a.setflags(write=False)
        out.append(BeaconSignals(los_v=parts[0], reflected_v=refl, image_points_mm=parts[2], in_front=parts[3],
                                 visible=parts[4], los_gain=parts[5], spot_centres_mm=parts[6], dc_current_a=float(dc[r])))
    return out

"""The cell: the beacons of one room, their codes, carrier and synchronisation (thesis §3.1).

A cell is read from the ``[cell]`` table of a deployment TOML (``CellConfig.from_dict``),
published on the bus as ``lps.v1.CellConfig`` (``to_proto`` / ``from_proto``) and turned into
emissions (``waveforms``, ``lps.beacons.emission.cell_emission``).

TOML shape::

    [cell]
    id = "room1"
    family = "ls"            # or "kasami"
    code_length = 1151       # default: 1151 for LS, 1023 for Kasami
    shift_samples = 10       # step: beacon i gets i*shift_samples unless it sets its own
    carrier_hz = 25000.0
    sample_rate_hz = 250000.0
    periods_per_chip = 1
    carrier_shape = "square" # or "sine"
    version = 1
    [cell.sync]
    period_s = 0.5
    burst_s = 0.001
    carrier_hz = 455000.0
    back_to_back = false
    [[cell.beacons]]         # at least 3
    id = "B1"
    position_m = [1.33, 0.66, 3.40]
    code_index = 0           # default: the beacon's index
    shift_samples = 0        # optional, overrides the step
    power_w = 1.5
    beam_angle_deg = 150.0   # default 150 (IR) or 120 (visible)
    light = "ir"             # or "visible"
    boresight = [0, 0, -1]   # LED axis in the world, default straight down

Unknown keys are errors (they are usually typos).

Examples
--------
>>> cell = default_cell()
>>> cell.samples_per_period, cell.emission_samples, cell.frame_samples
(10, 11510, 11560)
>>> cell.expected_lags().tolist()
[0, 10, 20, 30]
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from lps import constants as C
from lps.codes import FAMILIES, code_family, family_ifw, family_size, ls_guard_zeros
from lps.errors import ConfigError, DecodeError, LpsError
from lps.msg import pb

__all__ = ["LIGHTS", "Beacon", "Carrier", "CellConfig", "SyncConfig", "default_cell"]

LIGHTS = ("ir", "visible")
_SHAPES = ("square", "sine")
_LIGHT_TO_PB = {"ir": pb.LIGHT_INFRARED, "visible": pb.LIGHT_VISIBLE}
_SHAPE_TO_PB = {"square": pb.CARRIER_SQUARE, "sine": pb.CARRIER_SINE}
_DEFAULT_BORESIGHT = (0.0, 0.0, -1.0)


def _vec3(value) -> np.ndarray:
    """Lenient conversion; ``validate`` reports the shape/finiteness problems with the field name."""
    try:
        return np.asarray(value, dtype=np.float64).copy()
    except (TypeError, ValueError):
        return np.full(3, np.nan)


@dataclass(eq=False)
class Beacon:
    """One LED beacon (§3.1.1).

    ``shift_samples`` is the emission delay after the sync pulse at the cell's sample rate;
    ``beam_angle_deg`` the full beam angle (2 × half-power semi-angle); ``boresight`` the LED
    axis in the world (stored as a unit vector).
    """

    id: str
    position_m: np.ndarray
    code_index: int
    shift_samples: int
    power_w: float = C.VISIBLE_LED_POWER_W
    beam_angle_deg: float = C.IR_LED_BEAM_ANGLE_DEG
    light: str = "ir"
    boresight: np.ndarray = field(default_factory=lambda: np.array(_DEFAULT_BORESIGHT))
    target_id: str = ""      # "" fixed; else the target carrying it: position_m, boresight in its body frame

    def __post_init__(self) -> None:
        self.position_m = _vec3(self.position_m)
        b = _vec3(self.boresight)
        norm = float(np.linalg.norm(b)) if b.shape == (3,) and np.all(np.isfinite(b)) else 0.0
        self.boresight = b / norm if norm > 0 else b

    def __eq__(self, other) -> bool:
        if not isinstance(other, Beacon):
            return NotImplemented
        return (self.id == other.id and self.code_index == other.code_index
                and self.shift_samples == other.shift_samples and self.power_w == other.power_w
                and self.beam_angle_deg == other.beam_angle_deg and self.light == other.light
                and self.target_id == other.target_id
                and np.array_equal(self.position_m, other.position_m)
                and np.allclose(self.boresight, other.boresight, rtol=0, atol=1e-12))


@dataclass(frozen=True)
class Carrier:
    """BPSK carrier (Eq. 3.1): f_c, f_s, N_c carrier periods per chip, square or sine."""

    carrier_hz: float = C.CARRIER_HZ
    sample_rate_hz: float = C.SAMPLE_RATE_HZ
    periods_per_chip: int = C.PERIODS_PER_CHIP
    shape: str = "square"


@dataclass(frozen=True)
class SyncConfig:
    """Synchronisation beacon (§3.1): a ``burst_s`` IR burst at ``carrier_hz`` every ``period_s``."""

    period_s: float = C.SYNC_PERIOD_S
    burst_s: float = C.SYNC_BURST_S
    carrier_hz: float = C.SYNC_CARRIER_HZ
    back_to_back: bool = False


def _default_length(family: str) -> int:
    return C.KASAMI_DEFAULT_LENGTH if family == "kasami" else C.LS_DEFAULT_LENGTH


def _default_shift(family: str) -> int:
    return C.KASAMI_SHIFT_SAMPLES if family == "kasami" else C.LS_SHIFT_SAMPLES


@dataclass(eq=False)
class CellConfig:
    """Configuration of one cell (§3.1): beacons, code family and codes, carrier, sync.

    ``codes`` is the (K, L) int8 code matrix; beacon i emits ``codes[beacons[i].code_index]``.
    When it is None it is generated from ``family`` / ``code_length`` (the first
    max(4, largest code_index + 1) codes of the family, at most the whole family).
    """

    cell_id: str
    family: str
    code_length: int
    beacons: list[Beacon]
    carrier: Carrier = field(default_factory=Carrier)
    sync: SyncConfig = field(default_factory=SyncConfig)
    codes: np.ndarray | None = None
    version: int = 1

    def __post_init__(self) -> None:
        self.family = self.family.strip().lower() if isinstance(self.family, str) else self.family
        self.beacons = list(self.beacons)
        if self.codes is None:
            if self.family not in FAMILIES:
                raise ConfigError("cell.family", f"unknown code family {self.family!r}; "
                                                 f"expected one of {', '.join(FAMILIES)}")
            try:
                size = family_size(self.family, self.code_length)
            except ConfigError as exc:
                raise ConfigError("cell.code_length", _message(exc)) from None
            wanted = max([4] + [int(b.code_index) + 1 for b in self.beacons if _is_int(b.code_index)])
            self.codes = code_family(self.family, self.code_length, min(size, wanted))
        else:
            self.codes = np.asarray(self.codes)
            if self.codes.dtype.kind in "iuf" and self.codes.size and np.all(np.isin(self.codes, (-1, 0, 1))):
                self.codes = self.codes.astype(np.int8)

    def __eq__(self, other) -> bool:
        if not isinstance(other, CellConfig):
            return NotImplemented
        return (self.cell_id == other.cell_id and self.family == other.family
                and self.code_length == other.code_length and self.beacons == other.beacons
                and self.carrier == other.carrier and self.sync == other.sync and self.version == other.version
                and np.array_equal(self.codes, other.codes))

    # --- derived quantities --------------------------------------------------------------------

    @property
    def samples_per_period(self) -> int:
        """M = f_s / f_c; raises ConfigError when it is not an integer."""
        fc, fs = self.carrier.carrier_hz, self.carrier.sample_rate_hz
        if not (_is_real(fc) and _is_real(fs) and fc > 0 and fs > 0):
            raise ConfigError("cell.carrier_hz", f"f_c = {fc!r} and f_s = {fs!r} must be finite and > 0")
        ratio = fs / fc
        m = round(ratio)
        if m < 2 or abs(ratio - m) > 1e-9 * ratio:
            raise ConfigError("cell.sample_rate_hz",
                              f"f_s / f_c = {fs:g} / {fc:g} = {ratio:.6g} must be an integer >= 2 "
                              f"(samples per carrier period)")
        return int(m)

    @property
    def samples_per_chip(self) -> int:
        """N_c · M."""
        return self.samples_per_period * int(self.carrier.periods_per_chip)

    @property
    def emission_samples(self) -> int:
        """Samples of one emission, L · N_c · M (Eq. 3.1)."""
        return int(self.code_length) * self.samples_per_chip

    @property
    def max_shift_samples(self) -> int:
        return int(max((b.shift_samples for b in self.beacons), default=0))

    @property
    def frame_samples(self) -> int:
        """Samples per acquisition frame: emission + largest shift + a tail of 2 · M · N_c."""
        return self.emission_samples + self.max_shift_samples + 2 * self.samples_per_chip

    @property
    def ifw_chips(self) -> int | None:
        """Interference-free window half-width in chips (LS), None for Kasami."""
        return family_ifw(self.family, int(self.code_length))

    @property
    def ifw_samples(self) -> int | None:
        """The IFW in samples, IFW · N_c · M (LS), None for Kasami."""
        ifw = self.ifw_chips
        return None if ifw is None else ifw * self.samples_per_chip

    @property
    def repetition_samples(self) -> int:
        """Period of a back-to-back emission: L·N_c·M (Kasami), (L + W)·N_c·M (LS, W guard zeros)."""
        extra = ls_guard_zeros(int(self.code_length)) if self.family == "ls" else 0
        return (int(self.code_length) + extra) * self.samples_per_chip

    def waveforms(self) -> np.ndarray:
        """(n_beacons, L·N_c·M) float64 unit BPSK waveforms (Eq. 3.1), in beacon order, unshifted."""
        from lps.beacons.emission import bpsk_waveform

        m, nc, shape = self.samples_per_period, int(self.carrier.periods_per_chip), self.carrier.shape
        return np.stack([bpsk_waveform(self.codes[b.code_index], m, nc, shape) for b in self.beacons])

    def expected_lags(self) -> np.ndarray:
        """(n_beacons,) int64: the emission shift of each beacon, in samples (its correlation lag)."""
        return np.array([int(b.shift_samples) for b in self.beacons], dtype=np.int64)

    def beacon_positions_m(self) -> np.ndarray:
        """(n_beacons, 3) float64 world positions."""
        return np.array([b.position_m for b in self.beacons], dtype=np.float64).reshape(-1, 3)

    def beacon_ids(self) -> list[str]:
        return [b.id for b in self.beacons]

    # --- validation -----------------------------------------------------------------------------

    def validate(self, receiver_positions_m=None, source: str | None = None) -> CellConfig:
        """Check the configuration; raise ConfigError naming the first wrong field. Returns self.

        Parameters
        ----------
        receiver_positions_m : array_like, (3,) or (N, 3), optional
            Receiver positions the cell must serve: every beacon must be strictly above them.
        source : str, optional
            File the configuration came from, for the message.
        """
        try:
            self._validate(receiver_positions_m)
        except ConfigError as exc:
            if source and not exc.source:
                raise ConfigError(exc.key, _message(exc), source) from None
            raise
        return self

    def _validate(self, receiver_positions_m) -> None:
        if not isinstance(self.cell_id, str) or not self.cell_id.strip():
            raise ConfigError("cell.id", f"must be a non-empty string, got {self.cell_id!r}")
        if self.family not in FAMILIES:
            raise ConfigError("cell.family", f"unknown code family {self.family!r}; expected one of "
                                             f"{', '.join(FAMILIES)}")
        if not _is_int(self.code_length):
            raise ConfigError("cell.code_length", f"must be an integer, got {self.code_length!r}")
        try:
            family_size(self.family, int(self.code_length))
        except ConfigError as exc:
            raise ConfigError("cell.code_length", _message(exc)) from None
        if not _is_int(self.version) or self.version < 0:
            raise ConfigError("cell.version", f"must be an integer >= 0, got {self.version!r}")

        codes = self.codes
        if codes.ndim != 2 or codes.shape[0] < 1:
            raise ConfigError("cell.codes", f"must be a (K, L) matrix, got shape {codes.shape}")
        if codes.shape[1] != self.code_length:
            raise ConfigError("cell.codes", f"codes have {codes.shape[1]} chips, code_length is {self.code_length}")
        alphabet = (-1, 1) if self.family == "kasami" else (-1, 0, 1)
        if not np.all(np.isin(codes, alphabet)):
            raise ConfigError("cell.codes", f"{self.family} chips must be in {alphabet}")

        self._validate_carrier()

        if len(self.beacons) < 3:
            raise ConfigError("cell.beacons", f"at least 3 beacons are needed for a position fix, "
                                              f"got {len(self.beacons)}")
        seen_ids: dict[str, int] = {}
        seen_codes: dict[int, int] = {}
        for i, b in enumerate(self.beacons):
            key = f"cell.beacons[{i}]"
            if not isinstance(b, Beacon):
                raise ConfigError(key, f"must be a Beacon, got {type(b).__name__}")
            if not isinstance(b.id, str) or not b.id.strip():
                raise ConfigError(f"{key}.id", f"must be a non-empty string, got {b.id!r}")
            if b.id in seen_ids:
                raise ConfigError(f"{key}.id", f"duplicate beacon id {b.id!r} (also cell.beacons[{seen_ids[b.id]}])")
            seen_ids[b.id] = i
            if not _is_int(b.code_index) or not 0 <= b.code_index < codes.shape[0]:
                raise ConfigError(f"{key}.code_index", f"{b.code_index!r} is outside the {codes.shape[0]} codes "
                                                       f"of the {self.family}-{self.code_length} family "
                                                       f"(0..{codes.shape[0] - 1})")
            if b.code_index in seen_codes:
                raise ConfigError(f"{key}.code_index", f"code {b.code_index} is already used by "
                                                       f"cell.beacons[{seen_codes[b.code_index]}]")
            seen_codes[int(b.code_index)] = i
            if not _is_int(b.shift_samples) or b.shift_samples < 0:
                raise ConfigError(f"{key}.shift_samples", f"must be an integer >= 0, got {b.shift_samples!r}")
            if b.position_m.shape != (3,) or not np.all(np.isfinite(b.position_m)):
                raise ConfigError(f"{key}.position_m", f"must be 3 finite numbers (m), got {b.position_m.tolist()}")
            if not _is_real(b.power_w) or b.power_w <= 0:
                raise ConfigError(f"{key}.power_w", f"must be a finite power > 0 W, got {b.power_w!r}")
            if not _is_real(b.beam_angle_deg) or not 0 < b.beam_angle_deg < 180:
                raise ConfigError(f"{key}.beam_angle_deg", f"must be in (0, 180) degrees, got {b.beam_angle_deg!r}")
            if b.light not in LIGHTS:
                raise ConfigError(f"{key}.light", f"must be one of {', '.join(LIGHTS)}, got {b.light!r}")
            if b.boresight.shape != (3,) or not np.all(np.isfinite(b.boresight)) or not np.any(b.boresight):
                raise ConfigError(f"{key}.boresight", f"must be a finite non-zero 3-vector, got {b.boresight.tolist()}")

        shifts = self.expected_lags()
        limit = self.ifw_samples
        if limit is not None:
            lo, hi = int(np.argmin(shifts)), int(np.argmax(shifts))
            if shifts[hi] - shifts[lo] > limit:
                raise ConfigError(f"cell.beacons[{hi}].shift_samples",
                                  f"shift {shifts[hi]} is {shifts[hi] - shifts[lo]} samples after "
                                  f"cell.beacons[{lo}] ({shifts[lo]}): more than the IFW of "
                                  f"{self.ifw_chips} chips = {limit} samples, so the codes would interfere")
        if not self.sync.back_to_back:
            needed_s = (self.emission_samples + self.max_shift_samples) / self.carrier.sample_rate_hz
            if needed_s > self.sync.period_s:
                raise ConfigError("cell.sync.period_s", f"{self.sync.period_s} s is shorter than one emission "
                                                        f"plus the largest shift ({needed_s:.6g} s)")

        if receiver_positions_m is not None:
            rx = np.asarray(receiver_positions_m, dtype=np.float64)
            rx = rx.reshape(-1, 3) if rx.size % 3 == 0 and rx.size else rx
            if rx.ndim != 2 or rx.shape[1] != 3 or not np.all(np.isfinite(rx)):
                raise ConfigError("receiver_positions_m", f"must be (3,) or (N, 3) finite, got shape {np.shape(rx)}")
            top = float(rx[:, 2].max())
            for i, b in enumerate(self.beacons):
                if b.position_m[2] <= top:
                    raise ConfigError(f"cell.beacons[{i}].position_m",
                                      f"beacon {b.id!r} at z = {b.position_m[2]:g} m is at or below a receiver "
                                      f"position (z = {top:g} m); beacons must be above the receivers")

    def _validate_carrier(self) -> None:
        c, s = self.carrier, self.sync
        if not _is_real(c.carrier_hz) or c.carrier_hz <= 0:
            raise ConfigError("cell.carrier_hz", f"must be a finite frequency > 0, got {c.carrier_hz!r}")
        if not _is_real(c.sample_rate_hz) or c.sample_rate_hz <= 0:
            raise ConfigError("cell.sample_rate_hz", f"must be a finite rate > 0, got {c.sample_rate_hz!r}")
        self.samples_per_period  # noqa: B018 - raises when f_s / f_c is not an integer
        if not _is_int(c.periods_per_chip) or c.periods_per_chip < 1:
            raise ConfigError("cell.periods_per_chip", f"must be an integer >= 1, got {c.periods_per_chip!r}")
        if c.shape not in _SHAPES:
            raise ConfigError("cell.carrier_shape", f"must be one of {', '.join(_SHAPES)}, got {c.shape!r}")
        if not _is_real(s.period_s) or s.period_s <= 0:
            raise ConfigError("cell.sync.period_s", f"must be a finite time > 0 s, got {s.period_s!r}")
        if not _is_real(s.burst_s) or not 0 < s.burst_s < s.period_s:
            raise ConfigError("cell.sync.burst_s", f"must be > 0 and shorter than the period, got {s.burst_s!r}")
        if not _is_real(s.carrier_hz) or s.carrier_hz <= 0:
            raise ConfigError("cell.sync.carrier_hz", f"must be a finite frequency > 0, got {s.carrier_hz!r}")
        if not isinstance(s.back_to_back, (bool, np.bool_)):
            raise ConfigError("cell.sync.back_to_back", f"must be true or false, got {s.back_to_back!r}")

    # --- TOML ----------------------------------------------------------------------------------

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], source: str | None = None) -> CellConfig:
        """Build and validate a cell from the ``[cell]`` table of a deployment TOML.

        ``d`` is the table itself (a whole document ``{"cell": {...}}`` is accepted too).
        Errors are ConfigError with the dotted key (``cell.beacons[2].code_index``) and ``source``.
        """
        try:
            return cls._from_dict(d).validate()
        except ConfigError as exc:
            if source and not exc.source:
                raise ConfigError(exc.key, _message(exc), source) from None
            raise

    @classmethod
    def _from_dict(cls, d: Mapping[str, Any]) -> CellConfig:
        if isinstance(d, Mapping) and set(d) == {"cell"} and isinstance(d["cell"], Mapping):
            d = d["cell"]
        if not isinstance(d, Mapping):
            raise ConfigError("cell", f"must be a table, got {type(d).__name__}")
        _no_unknown(d, {"id", "family", "code_length", "shift_samples", "carrier_hz", "sample_rate_hz",
                        "periods_per_chip", "carrier_shape", "sync", "beacons", "version"}, "cell")
        family = _get_str(d, "family", "cell", "ls").lower()
        if family not in FAMILIES:
            raise ConfigError("cell.family", f"unknown code family {family!r}; expected one of {', '.join(FAMILIES)}")
        code_length = _get_int(d, "code_length", "cell", _default_length(family))
        step = _get_int(d, "shift_samples", "cell", _default_shift(family))
        carrier = Carrier(
            carrier_hz=_get_float(d, "carrier_hz", "cell", C.CARRIER_HZ),
            sample_rate_hz=_get_float(d, "sample_rate_hz", "cell", C.SAMPLE_RATE_HZ),
            periods_per_chip=_get_int(d, "periods_per_chip", "cell", C.PERIODS_PER_CHIP),
            shape=_get_str(d, "carrier_shape", "cell", "square").lower(),
        )
        sd = d.get("sync", {})
        if not isinstance(sd, Mapping):
            raise ConfigError("cell.sync", f"must be a table, got {type(sd).__name__}")
        _no_unknown(sd, {"period_s", "burst_s", "carrier_hz", "back_to_back"}, "cell.sync")
        sync = SyncConfig(
            period_s=_get_float(sd, "period_s", "cell.sync", C.SYNC_PERIOD_S),
            burst_s=_get_float(sd, "burst_s", "cell.sync", C.SYNC_BURST_S),
            carrier_hz=_get_float(sd, "carrier_hz", "cell.sync", C.SYNC_CARRIER_HZ),
            back_to_back=_get_bool(sd, "back_to_back", "cell.sync", False),
        )
        if "beacons" not in d:
            raise ConfigError("cell.beacons", "missing: list the beacons as [[cell.beacons]] tables")
        raw = d["beacons"]
        if not isinstance(raw, Sequence) or isinstance(raw, (str, bytes)):
            raise ConfigError("cell.beacons", f"must be an array of tables, got {type(raw).__name__}")
        beacons = [_beacon_from_dict(bd, i, step) for i, bd in enumerate(raw)]
        return cls(
            cell_id=_get_str(d, "id", "cell", "default"),
            family=family,
            code_length=code_length,
            beacons=beacons,
            carrier=carrier,
            sync=sync,
            version=_get_int(d, "version", "cell", 1),
        )

    def to_dict(self) -> dict[str, Any]:
        """The ``[cell]`` table (plain Python types) that ``from_dict`` reads back to an equal cell
        (codes are not written: they are regenerated from family and length)."""
        return {
            "id": self.cell_id,
            "family": self.family,
            "code_length": int(self.code_length),
            "carrier_hz": float(self.carrier.carrier_hz),
            "sample_rate_hz": float(self.carrier.sample_rate_hz),
            "periods_per_chip": int(self.carrier.periods_per_chip),
            "carrier_shape": self.carrier.shape,
            "version": int(self.version),
            "sync": {
                "period_s": float(self.sync.period_s),
                "burst_s": float(self.sync.burst_s),
                "carrier_hz": float(self.sync.carrier_hz),
                "back_to_back": bool(self.sync.back_to_back),
            },
            "beacons": [
                {
                    "id": b.id,
                    "position_m": [float(v) for v in b.position_m],
                    "code_index": int(b.code_index),
                    "shift_samples": int(b.shift_samples),
                    "power_w": float(b.power_w),
                    "beam_angle_deg": float(b.beam_angle_deg),
                    "light": b.light,
                    "boresight": [float(v) for v in b.boresight],
                }
                for b in self.beacons
            ],
        }

    # --- protobuf ------------------------------------------------------------------------------

    def to_proto(self, msg: pb.CellConfig | None = None) -> pb.CellConfig:
        """Fill an ``lps.v1.CellConfig`` (the header is left to the publisher)."""
        msg = msg if msg is not None else pb.CellConfig()
        msg.cell_id = self.cell_id
        msg.family = self.family
        msg.code_length = int(self.code_length)
        msg.version = int(self.version)
        del msg.codes[:]
        for row in self.codes:
            msg.codes.add().chips.extend(int(c) for c in row)
        del msg.beacons[:]
        for b in self.beacons:
            bm = msg.beacons.add()
            bm.id = b.id
            bm.position_m.x, bm.position_m.y, bm.position_m.z = (float(v) for v in b.position_m)
            bm.code_index = int(b.code_index)
            bm.shift_samples = int(b.shift_samples)
            bm.power_w = float(b.power_w)
            bm.beam_angle_deg = float(b.beam_angle_deg)
            bm.light = _LIGHT_TO_PB[b.light]
            bm.boresight.x, bm.boresight.y, bm.boresight.z = (float(v) for v in b.boresight)
            bm.target_id = b.target_id
        msg.carrier.carrier_hz = float(self.carrier.carrier_hz)
        msg.carrier.sample_rate_hz = float(self.carrier.sample_rate_hz)
        msg.carrier.periods_per_chip = int(self.carrier.periods_per_chip)
        msg.carrier.shape = _SHAPE_TO_PB[self.carrier.shape]
        msg.sync.period_s = float(self.sync.period_s)
        msg.sync.burst_s = float(self.sync.burst_s)
        msg.sync.carrier_hz = float(self.sync.carrier_hz)
        msg.sync.back_to_back = bool(self.sync.back_to_back)
        return msg

    @classmethod
    def from_proto(cls, msg: pb.CellConfig) -> CellConfig:
        """Decode and validate an ``lps.v1.CellConfig``; raise DecodeError naming the wrong field.

        A message without codes gets the family's codes; an unset boresight means straight down.
        """
        from lps.bus import limits

        limits.check(msg)   # LimitError (a DecodeError) before any work: beacons, codes, chips bounded
        light = {v: k for k, v in _LIGHT_TO_PB.items()}
        shape = {v: k for k, v in _SHAPE_TO_PB.items()}
        try:
            if msg.carrier.shape not in shape:
                raise ConfigError("cell.carrier_shape", f"unknown CarrierShape {msg.carrier.shape}")
            beacons = []
            for i, bm in enumerate(msg.beacons):
                if bm.light not in light:
                    raise ConfigError(f"cell.beacons[{i}].light", f"unknown Light {bm.light}")
                bs = (bm.boresight.x, bm.boresight.y, bm.boresight.z)
                beacons.append(Beacon(
                    id=bm.id,
                    position_m=(bm.position_m.x, bm.position_m.y, bm.position_m.z),
                    code_index=int(bm.code_index),
                    shift_samples=int(bm.shift_samples),
                    power_w=bm.power_w,
                    beam_angle_deg=bm.beam_angle_deg,
                    light=light[bm.light],
                    boresight=bs if any(bs) else _DEFAULT_BORESIGHT,
                    target_id=bm.target_id,
                ))
            codes = None
            if len(msg.codes):
                lengths = {len(c.chips) for c in msg.codes}
                if len(lengths) != 1:
                    raise ConfigError("cell.codes", f"codes of different lengths {sorted(lengths)}")
                codes = np.array([list(c.chips) for c in msg.codes], dtype=np.int64)
                if not np.all(np.isin(codes, (-1, 0, 1))):
                    raise ConfigError("cell.codes", "chips must be -1, 0 or +1")
            cell = cls(
                cell_id=msg.cell_id,
                family=msg.family,
                code_length=int(msg.code_length),
                beacons=beacons,
                carrier=Carrier(msg.carrier.carrier_hz, msg.carrier.sample_rate_hz,
                                int(msg.carrier.periods_per_chip), shape[msg.carrier.shape]),
                sync=SyncConfig(msg.sync.period_s, msg.sync.burst_s, msg.sync.carrier_hz, bool(msg.sync.back_to_back)),
                codes=codes,
                version=int(msg.version),
            )
            return cell.validate()
        except LpsError as exc:
            raise DecodeError(f"CellConfig: {exc}") from None


def default_cell() -> CellConfig:
    """The thesis' default cell: the four Table 3.1 beacons at 3.4 m, LS-1151 codes 0..3 with
    shifts 0, 10, 20, 30 samples, IR LEDs of 150°, 25 kHz square carrier sampled at 250 kHz."""
    beacons = [
        Beacon(id=f"B{i + 1}", position_m=pos, code_index=i, shift_samples=i * C.LS_SHIFT_SAMPLES,
               power_w=C.VISIBLE_LED_POWER_W, beam_angle_deg=C.IR_LED_BEAM_ANGLE_DEG, light="ir")
        for i, pos in enumerate(C.TABLE_3_1_BEACONS_M)
    ]
    return CellConfig(cell_id="default", family="ls", code_length=C.LS_DEFAULT_LENGTH, beacons=beacons).validate()


# --- TOML helpers ----------------------------------------------------------------------------------

def _message(exc: ConfigError) -> str:
    """The message of a ConfigError without its "source: key: " prefix."""
    text = str(exc)
    i = text.find(f"{exc.key}: ")
    return text[i + len(exc.key) + 2:] if i >= 0 else text


def _is_int(v) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


def _is_real(v) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_)) \
        and math.isfinite(float(v))


def _no_unknown(d: Mapping, allowed: set[str], where: str) -> None:
    for k in d:
        if k not in allowed:
            raise ConfigError(f"{where}.{k}", f"unknown key (allowed: {', '.join(sorted(allowed))})")


def _get_str(d: Mapping, k: str, where: str, default=None) -> str:
    v = d.get(k, default)
    if v is None:
        raise ConfigError(f"{where}.{k}", "missing")
    if not isinstance(v, str):
        raise ConfigError(f"{where}.{k}", f"must be a string, got {v!r}")
    return v.strip()


def _get_int(d: Mapping, k: str, where: str, default=None) -> int:
    v = d.get(k, default)
    if v is None:
        raise ConfigError(f"{where}.{k}", "missing")
    if isinstance(v, float) and v.is_integer():
        v = int(v)
    if not _is_int(v):
        raise ConfigError(f"{where}.{k}", f"must be an integer, got {v!r}")
    return int(v)


def _get_float(d: Mapping, k: str, where: str, default=None) -> float:
    v = d.get(k, default)
    if v is None:
        raise ConfigError(f"{where}.{k}", "missing")
    if not _is_real(v):
        raise ConfigError(f"{where}.{k}", f"must be a finite number, got {v!r}")
    return float(v)


def _get_bool(d: Mapping, k: str, where: str, default=None) -> bool:
    v = d.get(k, default)
    if not isinstance(v, bool):
        raise ConfigError(f"{where}.{k}", f"must be true or false, got {v!r}")
    return v


def _get_vec3(d: Mapping, k: str, where: str, default=None) -> tuple[float, float, float]:
    v = d.get(k, default)
    if v is None:
        raise ConfigError(f"{where}.{k}", "missing (3 numbers)")
    if isinstance(v, (str, bytes)) or not isinstance(v, Sequence) or len(v) != 3 or not all(_is_real(x) for x in v):
        raise ConfigError(f"{where}.{k}", f"must be 3 finite numbers, got {v!r}")
    return tuple(float(x) for x in v)


def _beacon_from_dict(bd, i: int, step: int) -> Beacon:
    where = f"cell.beacons[{i}]"
    if not isinstance(bd, Mapping):
        raise ConfigError(where, f"must be a table, got {type(bd).__name__}")
    _no_unknown(bd, {"id", "position_m", "code_index", "shift_samples", "power_w", "beam_angle_deg", "light",
                     "boresight"}, where)
    light = _get_str(bd, "light", where, "ir").lower()
    default_beam = C.VISIBLE_LED_BEAM_ANGLE_DEG if light == "visible" else C.IR_LED_BEAM_ANGLE_DEG
    return Beacon(
        id=_get_str(bd, "id", where, f"B{i + 1}"),
        position_m=_get_vec3(bd, "position_m", where),
        code_index=_get_int(bd, "code_index", where, i),
        shift_samples=_get_int(bd, "shift_samples", where, i * step),
        power_w=_get_float(bd, "power_w", where, C.VISIBLE_LED_POWER_W),
        beam_angle_deg=_get_float(bd, "beam_angle_deg", where, default_beam),
        light=light,
        boresight=_get_vec3(bd, "boresight", where, _DEFAULT_BORESIGHT),
    )

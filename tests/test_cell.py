"""Cell configuration: TOML table, validation, protobuf round trip, derived sizes."""

import copy
import dataclasses

import numpy as np
import pytest
import tomllib

from lps import constants as C
from lps.beacons import Beacon, Carrier, CellConfig, SyncConfig, bpsk_waveform, default_cell
from lps.codes import code_family
from lps.errors import ConfigError, DecodeError
from lps.msg import pb

TOML = """
[cell]
id = "room1"
family = "ls"            # or "kasami"
code_length = 1151
shift_samples = 10       # step: beacon i gets i*shift_samples unless it sets shift_samples itself
carrier_hz = 25000.0
sample_rate_hz = 250000.0
periods_per_chip = 1
carrier_shape = "square"
[cell.sync]
period_s = 0.5
burst_s = 0.001
carrier_hz = 455000.0
back_to_back = false
[[cell.beacons]]
id = "B1"
position_m = [1.33, 0.66, 3.40]
code_index = 0
power_w = 1.5
beam_angle_deg = 150.0
light = "ir"
[[cell.beacons]]
id = "B2"
position_m = [1.33, 1.33, 3.40]
code_index = 1
[[cell.beacons]]
id = "B3"
position_m = [0.66, 1.33, 3.40]
code_index = 2
shift_samples = 25
[[cell.beacons]]
id = "B4"
position_m = [0.66, 0.66, 3.40]
code_index = 3
light = "visible"
"""


def _table():
    return tomllib.loads(TOML)["cell"]


def test_default_cell_is_the_thesis_configuration():
    cell = default_cell()
    assert cell.family == "ls" and cell.code_length == 1151 and cell.codes.shape == (4, 1151)
    assert cell.samples_per_period == 10 and cell.samples_per_chip == 10
    assert cell.emission_samples == 11510                 # 46.04 ms at 250 kHz
    assert cell.emission_samples / cell.carrier.sample_rate_hz == pytest.approx(46.04e-3)
    assert cell.frame_samples == 11510 + 30 + 20
    assert cell.expected_lags().tolist() == [0, 10, 20, 30]
    np.testing.assert_array_equal(cell.beacon_positions_m(), np.array(C.TABLE_3_1_BEACONS_M))
    assert all(b.light == "ir" and b.beam_angle_deg == 150.0 and b.power_w == 1.5 for b in cell.beacons)
    np.testing.assert_array_equal(cell.beacons[0].boresight, [0, 0, -1])
    assert cell.ifw_chips == 127 and cell.ifw_samples == 1270


def test_waveforms_follow_beacon_order():
    base = default_cell()
    beacons = [dataclasses.replace(b, code_index=3 - i) for i, b in enumerate(base.beacons)]
    cell = CellConfig("c", "ls", 287, beacons, carrier=Carrier(periods_per_chip=2, shape="sine")).validate()
    w = cell.waveforms()
    assert w.shape == (4, 287 * 2 * 10)
    for i, b in enumerate(cell.beacons):
        np.testing.assert_array_equal(w[i], bpsk_waveform(cell.codes[b.code_index], 10, 2, "sine"))


def test_from_dict_reads_the_toml_table():
    cell = CellConfig.from_dict(_table(), source="deploy/room1.toml")
    assert cell.cell_id == "room1" and cell.version == 1
    assert cell.expected_lags().tolist() == [0, 10, 25, 30]       # step, step, own value, step
    assert cell.beacons[3].light == "visible" and cell.beacons[3].beam_angle_deg == 120.0
    assert cell.beacons[1].beam_angle_deg == 150.0
    assert cell.sync == SyncConfig() and cell.carrier == Carrier()
    np.testing.assert_array_equal(cell.codes, code_family("ls", 1151))
    # a whole document works too, and to_dict reads back to an equal cell
    assert CellConfig.from_dict({"cell": _table()}) == cell
    assert CellConfig.from_dict(cell.to_dict()) == cell


def test_from_dict_family_defaults():
    t = _table()
    for k in ("code_length", "shift_samples"):
        del t[k]
    t["family"] = "kasami"
    cell = CellConfig.from_dict(t)
    assert cell.code_length == C.KASAMI_DEFAULT_LENGTH
    assert cell.expected_lags().tolist() == [0, 5, 25, 15]
    t = {"beacons": _table()["beacons"]}
    cell = CellConfig.from_dict(t)
    assert (cell.family, cell.code_length, cell.expected_lags()[1]) == ("ls", 1151, 10)


@pytest.mark.parametrize(
    "edit, key",
    [
        (lambda t: t.update(famly="ls"), "cell.famly"),
        (lambda t: t["sync"].update(perod_s=0.5), "cell.sync.perod_s"),
        (lambda t: t["beacons"][2].update(postion_m=[0, 0, 3]), "cell.beacons[2].postion_m"),
        (lambda t: t.pop("beacons"), "cell.beacons"),
        (lambda t: t["beacons"][1].pop("position_m"), "cell.beacons[1].position_m"),
        (lambda t: t["beacons"][1].update(position_m=[1, 2]), "cell.beacons[1].position_m"),
        (lambda t: t["beacons"][1].update(code_index="1"), "cell.beacons[1].code_index"),
        (lambda t: t.update(family="gold"), "cell.family"),
        (lambda t: t.update(code_length=1023), "cell.code_length"),
        (lambda t: t.update(carrier_shape="triangle"), "cell.carrier_shape"),
        (lambda t: t["sync"].update(back_to_back="no"), "cell.sync.back_to_back"),
        (lambda t: t.update(sample_rate_hz=240000.0), "cell.sample_rate_hz"),
        (lambda t: t["beacons"][2].update(code_index=4), "cell.beacons[2].code_index"),
        (lambda t: t["beacons"][3].update(code_index=0), "cell.beacons[3].code_index"),
        (lambda t: t["beacons"][2].update(id="B1"), "cell.beacons[2].id"),
        (lambda t: t["beacons"][0].update(power_w=0.0), "cell.beacons[0].power_w"),
        (lambda t: t["beacons"][0].update(beam_angle_deg=180.0), "cell.beacons[0].beam_angle_deg"),
        (lambda t: t["beacons"][0].update(beam_angle_deg=0.0), "cell.beacons[0].beam_angle_deg"),
        (lambda t: t["beacons"][0].update(light="uv"), "cell.beacons[0].light"),
        (lambda t: t["beacons"][0].update(boresight=[0, 0, 0]), "cell.beacons[0].boresight"),
        (lambda t: t["beacons"][0].update(position_m=[1.0, float("nan"), 3.4]), "cell.beacons[0].position_m"),
        (lambda t: t["beacons"][1].update(shift_samples=-1), "cell.beacons[1].shift_samples"),
        (lambda t: t["beacons"][2].update(shift_samples=1271), "cell.beacons[2].shift_samples"),
        (lambda t: t.update(beacons=t["beacons"][:2]), "cell.beacons"),
        (lambda t: t["sync"].update(period_s=0.04), "cell.sync.period_s"),
    ],
)
def test_from_dict_errors_name_the_field(edit, key):
    t = copy.deepcopy(_table())
    edit(t)
    with pytest.raises(ConfigError) as info:
        CellConfig.from_dict(t, source="room1.toml")
    assert info.value.key == key
    assert str(info.value).startswith(f"room1.toml: {key}: ")
    assert f"{key}: {key}" not in str(info.value)       # the key is not repeated


def test_ifw_shift_limit_is_inclusive():
    t = _table()
    t["beacons"][2]["shift_samples"] = 1270          # exactly IFW * M * N_c: still fine
    assert CellConfig.from_dict(t).expected_lags()[2] == 1270
    t["family"], t["code_length"] = "kasami", 1023     # no IFW: large relative shifts are allowed
    t["beacons"][2]["shift_samples"] = 5000
    CellConfig.from_dict(t)


def test_kasami_code_index_range():
    t = _table()
    t.update(family="kasami", code_length=1023)
    t["beacons"][3]["code_index"] = 31
    cell = CellConfig.from_dict(t)
    assert cell.codes.shape == (32, 1023)
    np.testing.assert_array_equal(cell.waveforms()[3], bpsk_waveform(code_family("kasami", 1023, 32)[31]))
    t["beacons"][3]["code_index"] = 32
    with pytest.raises(ConfigError, match=r"cell.beacons\[3\].code_index"):
        CellConfig.from_dict(t)


def test_validate_codes_and_receivers():
    cell = default_cell()
    bad = dataclasses.replace(cell, codes=cell.codes[:, :1000])
    with pytest.raises(ConfigError) as info:
        bad.validate()
    assert info.value.key == "cell.codes"
    with pytest.raises(ConfigError) as info:
        dataclasses.replace(cell, codes=np.where(cell.codes == 0, 2, cell.codes)).validate()
    assert info.value.key == "cell.codes"
    cell.validate(receiver_positions_m=[[0.5, 0.5, 0.0], [1.0, 1.0, 3.39]])
    with pytest.raises(ConfigError) as info:
        cell.validate(receiver_positions_m=[1.0, 1.0, 3.4])
    assert info.value.key == "cell.beacons[0].position_m"
    with pytest.raises(ConfigError):
        dataclasses.replace(cell, carrier=Carrier(carrier_hz=30e3)).validate()


@pytest.mark.parametrize("family, length", [("ls", 1151), ("ls", 71), ("kasami", 255)])
def test_proto_round_trip(family, length):
    base = default_cell()
    beacons = [dataclasses.replace(b, shift_samples=7 * i, boresight=(0.1, 0.0, -1.0)) for i, b in enumerate(base.beacons)]
    beacons[2].light = "visible"
    cell = CellConfig("r2", family, length, beacons, carrier=Carrier(periods_per_chip=2, shape="sine"),
                      sync=SyncConfig(back_to_back=True), version=7).validate()
    wire = cell.to_proto().SerializeToString()
    msg = pb.CellConfig.FromString(wire)
    assert len(msg.codes) == cell.codes.shape[0] and len(msg.codes[0].chips) == length
    back = CellConfig.from_proto(msg)
    assert back == cell
    np.testing.assert_array_equal(back.codes, cell.codes)
    assert back.codes.dtype == np.int8
    np.testing.assert_allclose(np.linalg.norm(back.beacons[0].boresight), 1.0)


def test_from_proto_defaults_and_errors():
    msg = default_cell().to_proto()
    del msg.codes[:]
    for b in msg.beacons:
        b.ClearField("boresight")
    cell = CellConfig.from_proto(msg)
    assert cell == default_cell()
    msg.beacons[1].code_index = 9
    with pytest.raises(DecodeError, match=r"cell.beacons\[1\].code_index"):
        CellConfig.from_proto(msg)
    msg = default_cell().to_proto()
    msg.codes[0].chips.append(1)
    with pytest.raises(DecodeError, match="cell.codes"):
        CellConfig.from_proto(msg)


def test_equality_sees_positions_and_codes():
    a, b = default_cell(), default_cell()
    assert a == b
    b.beacons[0] = Beacon("B1", (1.33, 0.66, 3.41), 0, 0)
    assert a != b


def test_target_beacons_round_trip_and_are_marked_from_the_targets_table():
    """Beacon.target_id (centralized LPS): set from [targets.<t>] beacons, kept through lps.v1.CellConfig."""
    from pathlib import Path

    from lps.centralized.world import mark_target_beacons, targets_from_config
    from lps.config import load_deployment

    dep = load_deployment(Path(__file__).resolve().parents[1] / "deploy" / "centralized.toml")
    cell = CellConfig.from_dict(dep.table("cell"))
    mark_target_beacons(cell, targets_from_config(dep.table("targets"), cell))
    owners = {b.id: b.target_id for b in cell.beacons}
    assert owners["T1-L1"] == "T1" and owners["T2-L3"] == "T2" and set(owners.values()) == {"T1", "T2"}
    back = CellConfig.from_proto(cell.to_proto())
    assert [b.target_id for b in back.beacons] == [b.target_id for b in cell.beacons] and back == cell
    assert all(b.target_id == "" for b in CellConfig.from_proto(default_cell().to_proto()).beacons)

"""The site's correlation stage follows its receivers and its cells (lps.site.bank, issue 17):

* the bank is chosen where the last fix puts the receiver at the frame's time (moved on by its velocity), so a
  fix that is a pipeline latency old does not leave a walking receiver with the previous room's bank;
* a new version of one cell rebuilds the banks: same geometry, new codes → the visibility grid is reused;
  a moved beacon → computed again; codes the plan did not make → refused, the site kept.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lps.errors import ConfigError
from lps.qada.geometry import Intrinsics
from lps.site.bank import BankSelector, SiteCorrelation
from lps.site.layouts import grid_site
from lps.site.model import Site
from lps.site.plan import PlanOptions, plan_site

WIDE = Intrinsics(side_mm=7.8)


@pytest.fixture(scope="module")
def planned():
    site = Site.from_dict(grid_site(2, 1, sync={"period_s": 0.25}), require_codes=False)
    opts = PlanOptions(grid_step_m=0.2, heights_m=(0.0,), intrinsics=WIDE, snr_db=20.0)
    site = plan_site(site, opts).site
    return site, opts, BankSelector(site, opts)


def test_bank_follows_the_predicted_position(planned):
    site, _opts, sel = planned
    corr = SiteCorrelation(site, sel)
    corr.on_fix("rx", (2.0, 2.0, 0.0), 10.0)
    corr.on_fix("rx", (2.5, 2.0, 0.0), 11.0)           # 0.5 m/s towards the door at x = 4
    np.testing.assert_allclose(corr.predicted("rx", 12.5), (3.25, 2.0, 0.0))
    assert corr.bank("rx", 12.5) == sel.bank_for((3.25, 2.0, 0.0))
    corr.on_fix("rx", (9.0, 9.0, 0.0), 10.5)           # an older frame's fix arriving late: ignored
    np.testing.assert_allclose(corr.predicted("rx", 11.0), (2.5, 2.0, 0.0))
    # no further than max_age_s of motion, and lost beyond it
    np.testing.assert_allclose(corr.predicted("rx", 11.0 + sel.max_age_s), (2.5 + 0.5 * sel.max_age_s, 2.0, 0.0))
    assert corr.predicted("rx", 11.0 + sel.max_age_s + 0.1) is None and corr.bank("rx", 20.0) is None


def test_new_cell_version_rebuilds_the_banks(planned):
    site, _opts, sel = planned
    corr = SiteCorrelation(site, sel)
    bank = sel.search_banks()[0]
    v0 = corr.stage(bank).cell.version
    a1 = site.cells[0]
    assert not corr.update_cell(a1)                      # the version already held
    # same geometry, new version (codes as planned): the grid is reused, the stages rebuilt
    base = corr.base
    assert corr.update_cell(dataclasses.replace(a1, version=a1.version + 1))
    assert corr.selector.grid is sel.grid and corr.stage(bank).cell.version == v0 + 1
    assert corr.base is base                              # same codes: the bank of every beacon is kept
    assert not corr.update_cell(a1)                       # the older version, republished: ignored
    # a beacon moved: the visibility is computed again
    moved = [dataclasses.replace(a1.beacons[0], position_m=np.asarray(a1.beacons[0].position_m) + (0.5, 0.0, 0.0))]
    assert corr.update_cell(dataclasses.replace(a1, beacons=moved + list(a1.beacons[1:]), version=a1.version + 2))
    assert corr.selector.grid is not sel.grid
    np.testing.assert_allclose(corr.site.cells[0].beacons[0].position_m, np.asarray(a1.beacons[0].position_m) + (0.5, 0, 0))
    # an unplanned code (A1-1 takes A2-1's, both seen through the door): refused, the site kept
    held = corr.site
    a2_code = site.cells[1].beacons[0]
    clash = dataclasses.replace(a1.beacons[0], code_index=a2_code.code_index, shift_samples=a2_code.shift_samples)
    with pytest.raises(ConfigError, match="share code"):
        corr.update_cell(dataclasses.replace(a1, beacons=[clash] + list(a1.beacons[1:]), version=a1.version + 3))
    assert corr.site is held
    with pytest.raises(ConfigError, match="no cell"):
        corr.update_cell(dataclasses.replace(a1, cell_id="Z9", version=9))


def test_lost_receiver_searches_once_then_keeps_the_bank_found(planned):
    from lps.site.plan import _receiver

    site, _opts, sel = planned
    corr = SiteCorrelation(site, sel)
    rx = _receiver(site, (2.0, 2.0, 0.0), WIDE, 20.0, "quadrant", 2)      # gains settled, as the plan's map
    banks = []
    for k in range(4):                                  # no fix arrives: lost throughout
        raw, _truth = rx.frame(k)
        _out, _res, peaks, bank = corr.process("rx", raw.to_proto(), k * 0.25)
        assert sum(p.detected for p in peaks) >= 4
        banks.append(bank)
    assert corr.searches == 1 and len(set(banks)) == 1 and {f"A1-{i}" for i in range(1, 5)} <= set(banks[0])
    corr.on_fix("rx", (2.0, 2.0, 0.0), 1.0)            # a fix: the bank of its tile, the search forgotten
    assert corr.bank("rx", 1.25) == sel.bank_for((2.0, 2.0, 0.0))
    # the fix grows stale (a pipeline latency beyond max_age_s): its bank is tried first, no search
    t = 1.0 + sel.max_age_s + 1.0
    assert corr.bank("rx", t) is None
    raw, _truth = rx.frame(9)
    _out, _res, peaks, bank = corr.process("rx", raw.to_proto(), t)
    assert corr.searches == 1 and bank == sel.bank_for((2.0, 2.0, 0.0)) and sum(p.detected for p in peaks) >= 4


def test_tile_stage_is_a_subset_of_the_site_bank_with_the_same_ratios(planned):
    from lps.pipeline import CorrelationStage
    from lps.site.plan import _receiver

    site, _opts, sel = planned
    corr = SiteCorrelation(site, sel)
    bank = sel.bank_for((3.5, 2.0, 0.0))                 # at the door: both rooms' beacons
    st = corr.stage(bank)
    assert st.bank._crosstalk.parent is corr.base.bank.crosstalk()     # no table of its own
    own = CorrelationStage(site.view(bank))
    raw, _ = _receiver(site, (3.5, 2.0, 0.0), WIDE, 20.0, "quadrant", 5).frame(0)
    a, b = st.process(raw.to_proto())[2], own.process(raw.to_proto())[2]
    assert [p.beacon_id for p in a] == list(bank) == [p.beacon_id for p in b]
    assert [p.detected for p in a] == [p.detected for p in b] and sum(p.detected for p in a) >= 4
    for p, q in zip(a, b):
        if p.detected:                                    # the same model; the noise floor over a wider window
            assert abs(p.p_x - q.p_x) < 1e-9 and abs(p.p_y - q.p_y) < 1e-9
            assert abs(p.sigma_p_x / q.sigma_p_x - 1) < 0.05


def test_pose_service_follows_a_site_cells_new_version(planned):
    """The pose shell solves site receivers against every cell's beacons (``Site.world_cell``): a newer
    version of one cell (a beacon moved) replaces that cell's beacons there, the other cells' stay; an older
    version is ignored; an invalid one is counted and the site kept."""
    import types

    from lps.pipeline import PoseStage
    from services.pose import PoseService

    site, _opts, _sel = planned
    events, errors = [], []
    shell = types.SimpleNamespace(site=site, cell=site.world_cell(), event=events.append,
                                  count_error=lambda kind, text: errors.append((kind, text)))
    shell.stages = {"rx0": PoseStage(shell.cell, ["aoa"], 2.6)}
    a1 = site.cells[0]
    moved_to = np.asarray(a1.beacons[0].position_m) + (0.5, 0.0, 0.0)
    moved = dataclasses.replace(a1, beacons=[dataclasses.replace(a1.beacons[0], position_m=moved_to)]
                                + list(a1.beacons[1:]), version=a1.version + 1)
    PoseService.on_site_cell(shell, a1.to_proto(), None)            # the version held: nothing changes
    assert shell.site is site and not events
    PoseService.on_site_cell(shell, moved.to_proto(), None)
    ids = shell.cell.beacon_ids()
    assert ids == site.world_cell().beacon_ids() and len(ids) == len(site.beacon_ids())
    np.testing.assert_allclose(shell.stages["rx0"].cell.beacon_positions_m()[ids.index(a1.beacons[0].id)], moved_to)
    assert len(events) == 1 and "version" in events[0]
    bad = moved.to_proto()
    bad.version += 1
    bad.beacons[0].position_m.x = float("nan")
    held = shell.site
    PoseService.on_site_cell(shell, bad, types.SimpleNamespace(key="lps/v1/cell/A1/config"))
    assert shell.site is held and errors and errors[0][0] == "invalid"

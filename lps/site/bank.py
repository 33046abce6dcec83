"""Which beacons a receiver's correlation bank holds on a site (issue 17). Pure.

A site's frame carries the codes of every beacon whose light reaches the receiver, whichever cell they
belong to, and codes are reused between cells no point sees together (:mod:`lps.site.plan`). So a bank is
not "every code of the site": it is the beacons **in range** of where the receiver is — lit at some grid
point within ``[plan] guard_m`` of it, the set the plan made free of repeated codes:

* **tracking**: from the receiver's last fix (:meth:`BankSelector.bank_for`), the in-range set of the
  nearest grid point (nearest receiver height of ``[plan] heights_m``) to where the fix puts it at the frame's
  time: the last fix moved on by the velocity of the last two (a fix arrives a pipeline latency after its
  frame, 0.3–2 s under load, in which a walking receiver crosses a tile: the bank of the stale position would
  be the previous room's at a door), for at most ``max_age_s``;
* **lost** (no fix yet, or none for ``max_age_s`` = 2 s of acquisition time): a **full search** (:meth:`BankSelector.search_banks`):
  the in-range set at each cell's centre, in turn — each free of repeated codes, together covering every
  beacon — and the bank that detects most beacons is kept. Before searching, a lost receiver tries the bank
  where its last fix, however old, puts it, then the bank its last search found, and keeps the first that
  detects at least ``[plan] min_beacons`` (a search costs one correlation per cell: under load the
  pipeline's latency alone, p99 up to 2.8 s, makes fixes older than ``max_age_s``, and searching every such
  frame made a loaded correlation process fall further behind — 94 searches for 6 receivers in one 60 s
  run). Any bank used away from its tile risks what the full search risks: a beacon outside the bank
  sharing a bank member's code; the pose stage's residual check is what catches such a fix.

**Cell changes**: :meth:`SiteCorrelation.update_cell` takes a new version of one cell (a ``CellConfig``
from beacon control): the site with that cell replaced, its banks checked again (an unplanned code is
refused, and the previous site kept), the correlation stages rebuilt from it; the visibility grid is
reused when only codes or shifts changed (:meth:`lps.site.model.Site.geometry_key`), and computed again
when a beacon moved or changed its beam or power; the bank of every beacon is kept unless a code or shift
changed. Only a version above the one held is taken (beacon control republishes its cells).

Hand-over between cells is nothing special: the bank follows the fix, the set of visible beacons changes,
and the pose and tracker (``lps.pipeline.PoseStage``) see the same beacon ids throughout.
"""

from __future__ import annotations

import numpy as np

from lps.errors import ConfigError
from lps.site.model import Site
from lps.site.plan import PlanOptions, visibility_grid

__all__ = ["BankSelector", "SiteCorrelation"]


class BankSelector:
    """Banks of a site with its configured codes (module docstring). Raises ConfigError naming a point
    and the two beacons when the configured codes put one code twice in a bank (an unplanned site)."""

    def __init__(self, site: Site, options: PlanOptions | None = None, max_age_s: float = 2.0, grid=None):
        self.site = site
        self.options = options or PlanOptions()
        self.max_age_s = float(max_age_s)
        self.grid = g = grid if grid is not None else visibility_grid(site, self.options)
        self.geometry = site.geometry_key()
        self.ids = site.beacon_ids()
        slots = [(int(b.code_index), int(b.shift_samples)) for b in site.beacons()]
        for j in np.flatnonzero(g.in_range.sum(axis=1) > 1):
            seen: dict = {}
            for k in np.flatnonzero(g.in_range[j]):
                if slots[k] in seen:
                    p = g.points_m[j]
                    raise ConfigError("cells", f"beacons {self.ids[seen[slots[k]]]} and {self.ids[k]} share code "
                                               f"{slots[k][0]} (shift {slots[k][1]}) and are both in range of a receiver "
                                               f"at ({p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f}) m: plan the site's codes with "
                                               f"`lps plan`", site.source)
                seen[slots[k]] = k
        n_t = len(g.tilts)
        self._layers = [np.flatnonzero(g.layer == zi * n_t) for zi in range(len(g.heights_m))]
        self._banks: dict[int, tuple[str, ...]] = {}
        banks = []
        for c in site.cells:
            centre = c.beacon_positions_m().mean(axis=0)
            banks.append(self.bank_for((centre[0], centre[1], g.heights_m[0])))
        covered = set().union(*banks) if banks else set()
        for i in self.ids:                        # a beacon no cell centre has in range: its own point
            if i not in covered:
                banks.append(self.bank_for(self._where_lit(i)))
                covered |= set(banks[-1])
        self.search = list(dict.fromkeys(b for b in banks if b))

    def _where_lit(self, beacon_id: str):
        k = self.ids.index(beacon_id)
        j = np.flatnonzero(self.grid.lit[:, k])
        return self.grid.points_m[j[0]] if j.size else self.site.beacon_positions_m()[k] * (1, 1, 0)

    def _nearest(self, position_m) -> int:
        g = self.grid
        p = np.asarray(position_m, dtype=float).reshape(3)
        zi = int(np.argmin(np.abs(np.asarray(g.heights_m) - p[2])))
        idx = self._layers[zi]
        d2 = (g.points_m[idx, 0] - p[0]) ** 2 + (g.points_m[idx, 1] - p[1]) ** 2
        return int(idx[int(np.argmin(d2))])

    def bank_for(self, position_m) -> tuple[str, ...]:
        """Beacon ids (site order) in range of the grid point nearest ``position_m``."""
        j = self._nearest(position_m)
        b = self._banks.get(j)
        if b is None:
            b = self._banks[j] = tuple(self.ids[k] for k in np.flatnonzero(self.grid.in_range[j]))
        return b

    def search_banks(self) -> list[tuple[str, ...]]:
        """The full search's banks (module docstring)."""
        return list(self.search)

    def is_lost(self, last_fix_time_s: float | None, now_s: float) -> bool:
        return last_fix_time_s is None or now_s - last_fix_time_s > self.max_age_s


def _codes_key(site: Site) -> tuple:
    return tuple((b.id, int(b.code_index), int(b.shift_samples)) for b in site.beacons())


class SiteCorrelation:
    """The correlation stage of a site's receivers: per receiver, the bank of :class:`BankSelector` from its
    last fix, or the full search when lost; one ``lps.pipeline.CorrelationStage`` per distinct bank (cached).

    ``process(rx, raw_msg)`` returns what ``CorrelationStage.process`` does plus the bank used;
    ``on_fix(rx, position_m, t_s)`` records a receiver's fix (the primary method's, status OK); times are the
    frames' acquisition times (a fix is as old as the frame it was computed from, however late it arrives).
    ``update_cell(cell)`` follows a new version of one cell (module docstring).
    """

    def __init__(self, site: Site, selector: BankSelector, **stage_options):
        self.site = site
        self.selector = selector
        self.stage_options = dict(stage_options)
        self.stages: dict[tuple[str, ...], object] = {}
        self.base = None                  # the stage of every beacon, whose bank the others are subsets of
        self.last_fix: dict[str, tuple[np.ndarray, float]] = {}
        self.velocity: dict[str, np.ndarray] = {}
        self.found: dict[str, tuple[tuple[str, ...], float]] = {}     # rx -> (bank a full search chose, time)
        self.searches = 0
        self.last_ms = 0.0

    def update_cell(self, cell) -> bool:
        """Follow a newer version of one of the site's cells; False when its version is not above the one held
        (beacon control republishes every few seconds: versions only move forward). Raises ConfigError (the
        site is then unchanged) for an unknown cell or codes the plan did not make."""
        held = {c.cell_id: c for c in self.site.cells}.get(cell.cell_id)
        if held is not None and cell.version <= held.version:
            return False
        site = self.site.with_cell(cell)
        old = self.selector
        grid = old.grid if site.geometry_key() == old.geometry else None
        self.selector = BankSelector(site, old.options, old.max_age_s, grid=grid)
        if self.base is not None and _codes_key(site) != _codes_key(self.site):
            self.base = None                      # new codes: the bank of every beacon is built again
        self.site = site
        self.stages.clear()
        self.found.clear()
        return True

    def stage(self, bank: tuple[str, ...]):
        """The ``CorrelationStage`` of one bank: a copy of the site's stage of every beacon with the bank's
        cell view and ``CorrelationBank.subset`` of its bank (no transform: a new tile's bank costs
        microseconds, where building its own bank and crosstalk took 0.5–2.4 s and stalled every receiver
        of the process — the site has 130 distinct banks)."""
        import copy

        st = self.stages.get(bank)
        if st is None:
            if self.base is None:
                from lps.pipeline import CorrelationStage

                self.base = CorrelationStage(self.site.world_cell(), **self.stage_options)
                self.base.bank.crosstalk()
                self._row = {b: i for i, b in enumerate(self.site.world_cell().beacon_ids())}
            if len(self.stages) >= 256:
                self.stages.pop(next(iter(self.stages)))
            view = self.site.view(bank)
            st = copy.copy(self.base)
            st.cell = view
            st.bank = self.base.bank.subset([self._row[b] for b in view.beacon_ids()])
            self.stages[bank] = st
        return st

    def on_fix(self, rx: str, position_m, t_s: float) -> None:
        p = np.asarray(position_m, dtype=float).reshape(3)
        if not np.all(np.isfinite(p)):
            return
        prev = self.last_fix.get(rx)
        if prev is not None:
            dt = float(t_s) - prev[1]
            if dt <= 0.0:                   # an older frame's fix, arriving late (another pose replica)
                return
            self.velocity[rx] = (p - prev[0]) / dt if dt <= self.selector.max_age_s else np.zeros(3)
        self.last_fix[rx] = (p, float(t_s))

    def predicted(self, rx: str, t_s: float) -> np.ndarray | None:
        """Where the last fix puts the receiver at ``t_s`` (module docstring), or None when it is lost."""
        fix = self.last_fix.get(rx)
        if fix is None or self.selector.is_lost(fix[1], t_s):
            return None
        dt = min(max(float(t_s) - fix[1], 0.0), self.selector.max_age_s)
        return fix[0] + self.velocity.get(rx, np.zeros(3)) * dt

    def bank(self, rx: str, t_s: float) -> tuple[str, ...] | None:
        """The tracking bank, or None when the receiver is lost."""
        p = self.predicted(rx, t_s)
        return None if p is None else self.selector.bank_for(p)

    def process(self, rx: str, msg, t_s: float):
        bank = self.bank(rx, t_s)
        if bank is not None:
            self.found.pop(rx, None)
            st = self.stage(bank)
            out = st.process(msg)
            self.last_ms = st.last_ms
            return (*out, bank)
        # lost: first the bank where the last fix, however old, puts the receiver, then the bank the last
        # search found; the first that detects at least min_beacons is kept, else a full search
        tries = []
        fix = self.last_fix.get(rx)
        if fix is not None:
            dt = min(max(float(t_s) - fix[1], 0.0), self.selector.max_age_s)
            tries.append(self.selector.bank_for(fix[0] + self.velocity.get(rx, np.zeros(3)) * dt))
        prev = self.found.get(rx)
        if prev is not None and t_s - prev[1] <= self.selector.max_age_s and prev[0] not in tries:
            tries.append(prev[0])
        total = 0.0
        for b in tries:
            st = self.stage(b)
            out = st.process(msg)
            total += st.last_ms
            if sum(1 for p in out[2] if p.detected) >= self.selector.options.min_beacons:
                self.found[rx] = (b, float(t_s))
                self.last_ms = total
                return (*out, b)
        best = self._search(msg)
        self.last_ms += total
        if sum(1 for p in best[2] if p.detected) >= self.selector.options.min_beacons:
            self.found[rx] = (best[-1], float(t_s))
        return best

    def _search(self, msg):
        self.searches += 1
        best, best_n, total = None, -1, 0.0
        for b in self.selector.search_banks():
            st = self.stage(b)
            out = st.process(msg)
            total += st.last_ms
            n = sum(1 for p in out[2] if p.detected)
            if n > best_n:
                best, best_n = (*out, b), n
        self.last_ms = total
        return best

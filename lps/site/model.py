"""A site: many cells of beacons, the walls between them, one synchronisation (issue 17).

TOML (a deployment file, or a site file for ``lps plan``)::

    [[cells]]                 # each table is a [cell] table (lps.beacons.cell.CellConfig.from_dict)
    id = "A1"
    family = "kasami"         # every cell of a site has the same family, length, carrier and sync
    code_length = 1023
    [cells.sync]
    period_s = 0.048
    [[cells.beacons]]
    id = "A1-1"               # beacon ids are unique over the site
    position_m = [1.0, 1.0, 3.0]
    code_index = 0            # assigned by ``lps plan`` (lps.site.plan)
    shift_samples = 0         # the same: code_index * the family's shift step

    [[walls]]                 # lps.world.walls: footprint segment, optional height (default floor to ceiling)
    from_m = [4.0, 0.0]
    to_m = [4.0, 1.5]

    [plan]                    # lps.site.plan.PlanOptions (grid, receiver heights, SNR, ...)

Why one synchronisation: a receiver correlates one frame against the codes of every beacon it can see,
whichever cell they belong to, so their emissions must start at the same sync pulse (known lags). Cells
differing in family, length, carrier or sync are refused, naming the key.

``Site.world_cell()`` is the union of every cell's beacons as one ``CellConfig`` (not validated as one cell:
codes are reused between cells), what the simulator's optical world emits; ``Site.view(ids)`` the same for a
subset, what a receiver's correlation bank holds.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from lps.beacons.cell import CellConfig
from lps.errors import ConfigError
from lps.world.walls import as_walls, walls_from_config

__all__ = ["Site", "site_from_deployment"]


def _rekey(exc: ConfigError, prefix: str, source: str | None) -> ConfigError:
    """A cell parser's ``cell.beacons[2].x`` error as ``cells[i].beacons[2].x``."""
    key = exc.key
    new = prefix + key[len("cell"):] if key == "cell" or key.startswith("cell.") else f"{prefix}.{key}"
    text = str(exc)
    i = text.find(f"{key}: ")
    msg = text[i + len(key) + 2:] if i >= 0 else text
    return ConfigError(new, msg, source or exc.source)


@dataclass
class Site:
    """Cells (``CellConfig``, codes as configured), walls ((W, 5) rows ``x0, y0, x1, y1, top_m``), name."""

    name: str
    cells: list[CellConfig]
    walls: np.ndarray
    source: str | None = None

    # --- construction --------------------------------------------------------------------------
    @classmethod
    def from_dict(cls, doc: Mapping, source: str | None = None, require_codes: bool = True) -> Site:
        """Read ``[[cells]]`` and ``[[walls]]`` of a document. ``require_codes=False`` (the planner) accepts
        beacons without ``code_index``/``shift_samples`` (they get placeholders, replaced by the plan)."""
        raw = doc.get("cells")
        if raw is None:
            raise ConfigError("cells", "missing: a site lists its cells as [[cells]] tables", source)
        if isinstance(raw, (str, bytes)) or not isinstance(raw, Sequence) or not raw:
            raise ConfigError("cells", "must be a non-empty array of [[cells]] tables", source)
        cells = []
        for i, table in enumerate(raw):
            if not isinstance(table, Mapping):
                raise ConfigError(f"cells[{i}]", f"must be a table, got {type(table).__name__}", source)
            if require_codes:
                for j, b in enumerate(table.get("beacons") or []):
                    if isinstance(b, Mapping) and "code_index" not in b:
                        raise ConfigError(f"cells[{i}].beacons[{j}].code_index",
                                          "missing: a site's codes are planned, run `lps plan SITE.toml -o PLAN.toml` "
                                          "and use its [[cells]]", source)
            try:
                cell = CellConfig.from_dict(table)
            except ConfigError as exc:
                raise _rekey(exc, f"cells[{i}]", source) from None
            cells.append(cell)
        site = cls(name=str((doc.get("deployment") or {}).get("name", "site")), cells=cells,
                   walls=as_walls(walls_from_config(doc.get("walls"), "walls", source)), source=source)
        site.check()
        return site

    def check(self) -> Site:
        """Site-level rules: unique cell and beacon ids, one family/length/carrier/sync over the site."""
        src = self.source
        ids: dict[str, int] = {}
        beacons: dict[str, tuple[int, int]] = {}
        c0 = self.cells[0]
        for i, c in enumerate(self.cells):
            if c.cell_id in ids:
                raise ConfigError(f"cells[{i}].id", f"duplicate cell id {c.cell_id!r} (also cells[{ids[c.cell_id]}])", src)
            ids[c.cell_id] = i
            for key, mine, first in (("family", c.family, c0.family), ("code_length", c.code_length, c0.code_length),
                                     ("carrier", c.carrier, c0.carrier), ("sync", c.sync, c0.sync)):
                if mine != first:
                    raise ConfigError(f"cells[{i}].{key}", f"{mine!r} differs from cells[0]'s {first!r}: the cells of a "
                                                            f"site share one code family, carrier and synchronisation "
                                                            f"(a receiver correlates one frame against all of them)", src)
            for j, b in enumerate(c.beacons):
                if b.id in beacons:
                    i0, j0 = beacons[b.id]
                    raise ConfigError(f"cells[{i}].beacons[{j}].id", f"duplicate beacon id {b.id!r} (also "
                                                                      f"cells[{i0}].beacons[{j0}]): ids are site-wide", src)
                beacons[b.id] = (i, j)
        return self

    # --- views ---------------------------------------------------------------------------------
    @property
    def family(self) -> str:
        return self.cells[0].family

    @property
    def code_length(self) -> int:
        return int(self.cells[0].code_length)

    def beacons(self):
        """Every beacon of the site, in cell order."""
        return [b for c in self.cells for b in c.beacons]

    def beacon_cells(self) -> list[str]:
        """The cell id of every beacon of :meth:`beacons`."""
        return [c.cell_id for c in self.cells for _ in c.beacons]

    def beacon_ids(self) -> list[str]:
        return [b.id for b in self.beacons()]

    def beacon_positions_m(self) -> np.ndarray:
        return np.array([b.position_m for b in self.beacons()], dtype=float).reshape(-1, 3)

    def cell_of(self) -> dict[str, str]:
        """{beacon id: cell id}."""
        return dict(zip(self.beacon_ids(), self.beacon_cells()))

    def view(self, beacon_ids=None, cell_id: str | None = None) -> CellConfig:
        """One ``CellConfig`` holding the given beacons (default: all) of the site, with the family's codes.

        Not validated as one cell (two beacons of different cells may share a code: the plan makes sure no
        point sees both); ``frame_samples`` covers the largest shift of the site, so every view of one site
        reads frames of the same length.
        """
        allb = self.beacons()
        if beacon_ids is None:
            chosen = allb
        else:
            wanted = set(beacon_ids)
            chosen = [b for b in allb if b.id in wanted]
        c0 = self.cells[0]
        size = max(int(b.code_index) for b in allb) + 1
        from lps.codes import code_family, family_size

        codes = code_family(c0.family, int(c0.code_length), min(family_size(c0.family, int(c0.code_length)), max(size, 4)))
        cell = CellConfig(cell_id=cell_id or self.name, family=c0.family, code_length=c0.code_length, beacons=list(chosen),
                          carrier=c0.carrier, sync=c0.sync, codes=codes,
                          version=int(sum(c.version for c in self.cells)))
        cell._site_max_shift = max(int(b.shift_samples) for b in allb)
        cell.site_walls = self.world_walls()          # the simulator's world blocks light at the walls
        return _SiteView.wrap(cell)

    def world_cell(self) -> CellConfig:
        """Every beacon of the site: what the simulator's optical world emits."""
        return self.view(None)

    def world_walls(self) -> tuple:
        """The walls as ``WorldOptions.walls`` rows."""
        return tuple(tuple(float(v) for v in row) for row in self.walls)

    def with_codes(self, assignment: Mapping[str, tuple[int, int]]) -> Site:
        """A copy whose beacons carry ``{beacon id: (code_index, shift_samples)}``."""
        cells = []
        for c in self.cells:
            bs = [dataclasses.replace(b, code_index=int(assignment[b.id][0]), shift_samples=int(assignment[b.id][1]))
                  if b.id in assignment else b for b in c.beacons]
            size = max([4] + [int(b.code_index) + 1 for b in bs])
            from lps.codes import code_family, family_size

            codes = code_family(c.family, int(c.code_length), min(family_size(c.family, int(c.code_length)), size))
            cells.append(dataclasses.replace(c, beacons=bs, codes=codes))
        return Site(self.name, cells, self.walls.copy(), self.source)

    def with_cell(self, cell: CellConfig) -> Site:
        """A copy with the cell of ``cell.cell_id`` replaced by ``cell`` (a new version from beacon control),
        checked (:meth:`check`); ConfigError naming ``cells`` when the site has no such cell."""
        ids = [c.cell_id for c in self.cells]
        if cell.cell_id not in ids:
            raise ConfigError("cells", f"the site has no cell {cell.cell_id!r} (cells: {', '.join(ids)})", self.source)
        cells = [cell if c.cell_id == cell.cell_id else c for c in self.cells]
        return Site(self.name, cells, self.walls.copy(), self.source).check()

    def geometry_key(self) -> tuple:
        """What the visibility of the beacons depends on (ids, positions, boresights, beams, powers, light, the
        walls), not their codes: two sites with one key share their visibility grid."""
        return tuple((b.id, np.asarray(b.position_m, dtype=float).tobytes(), np.asarray(b.boresight, dtype=float).tobytes(),
                      float(b.power_w), float(b.beam_angle_deg), str(b.light)) for b in self.beacons()) \
            + (self.walls.tobytes(),)

    def bounds_m(self, margin_m: float = 0.0) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of the beacons and walls."""
        pts = [self.beacon_positions_m()[:, :2]]
        if self.walls.shape[0]:
            pts += [self.walls[:, 0:2], self.walls[:, 2:4]]
        p = np.concatenate(pts)
        lo, hi = p.min(axis=0) - margin_m, p.max(axis=0) + margin_m
        return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


class _SiteView(CellConfig):
    """A ``CellConfig`` whose frame covers the largest shift of the whole site (every view, same frame)."""

    @classmethod
    def wrap(cls, cell: CellConfig) -> CellConfig:
        cell.__class__ = cls
        return cell

    @property
    def max_shift_samples(self) -> int:
        return int(max(getattr(self, "_site_max_shift", 0),
                       max((b.shift_samples for b in self.beacons), default=0)))


def site_from_deployment(dep_or_doc, source: str | None = None) -> Site | None:
    """The site of a deployment (its ``[[cells]]``), or None for a single-``[cell]`` deployment."""
    doc = dep_or_doc.data if hasattr(dep_or_doc, "data") else dep_or_doc
    if source is None and hasattr(dep_or_doc, "path"):
        source = str(dep_or_doc.path)
    if "cells" not in doc:
        return None
    if "cell" in doc:
        raise ConfigError("cells", "a deployment has either one [cell] or a site's [[cells]], not both", source)
    return Site.from_dict(doc, source)


def deployment_cell_ids(dep) -> list[str]:
    """Cell ids of a deployment: its ``[[cells]]``' ids, or the one ``[cell]``'s (default ``cell0``)."""
    doc = dep.data if hasattr(dep, "data") else dep
    cells = doc.get("cells")
    if isinstance(cells, list) and cells:
        return [str(c.get("id", f"cell{i}")) if isinstance(c, Mapping) else f"cell{i}" for i, c in enumerate(cells)]
    cell = doc.get("cell") if isinstance(doc.get("cell"), Mapping) else {}
    return [str(cell.get("id", "cell0"))]


def beacon_control_instance(dep) -> str:
    """One beacon-control process per site (instance: the deployment's name) publishing every cell's
    configuration; one per cell (instance: the cell id) for a single-``[cell]`` deployment."""
    doc = dep.data if hasattr(dep, "data") else dep
    if isinstance(doc.get("cells"), list):
        name = (doc.get("deployment") or {}).get("name") if isinstance(doc.get("deployment"), Mapping) else None
        return str(name or "site")
    return deployment_cell_ids(doc)[0]

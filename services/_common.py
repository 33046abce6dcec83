"""What several service shells share: fetching the cell configuration and frame references."""

from __future__ import annotations

from lps.beacons.cell import CellConfig
from lps.bus import keys
from lps.errors import LpsError
from lps.msg import pb


def default_stage_instance(dep, service: str) -> str:
    """Instance of a receiver stage when ``--instance`` is not given: the first the launcher would start."""
    from lps.config import stage_instances

    insts = stage_instances(dep, service)
    return insts[0] if insts else "main"


def cell_id(service) -> str:
    return str(service.deployment.table("cell").get("id", "cell0"))


def fetch_cell(service, timeout_s: float = 60.0) -> CellConfig:
    """Ask beacon control for the cell configuration (its queryable), waiting for it to come up."""
    key = keys.cell_config(cell_id(service))
    msg = service.request(key, pb.CellConfig, timeout_s=timeout_s)
    if msg is None:
        raise LpsError(f"no cell configuration from {key} within {timeout_s:.0f} s (is beacon_control running?)")
    return CellConfig.from_proto(msg)



"""Beacons: the cell configuration and the BPSK emissions of its LEDs (thesis §3.1).

Examples
--------
>>> from lps.beacons import default_cell, cell_emission
>>> cell = default_cell()
>>> cell_emission(cell, cell.frame_samples).shape
(4, 11560)
"""

from lps.beacons.cell import LIGHTS, Beacon, Carrier, CellConfig, SyncConfig, default_cell
from lps.beacons.emission import bpsk_waveform, carrier, cell_emission

__all__ = [
    "LIGHTS",
    "Beacon",
    "Carrier",
    "CellConfig",
    "SyncConfig",
    "bpsk_waveform",
    "carrier",
    "cell_emission",
    "default_cell",
]

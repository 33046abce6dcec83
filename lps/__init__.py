"""Optical local positioning with CDMA-coded LED beacons and a QADA receiver.

The package holds pure cores, one subpackage per stage of the data flow::

    beacons -> world (optical channel) -> acquisition -> correlation -> image_points -> pose -> fusion

plus ``bus`` (zenoh), ``recording`` (MCAP), ``viewer`` (rerun) and ``launcher`` (``lps up``).
Cores take arrays and dataclasses and know nothing of zenoh; the process shells live in ``services/``.
"""

__version__ = "0.1.0"

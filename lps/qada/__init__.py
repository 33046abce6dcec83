"""The QADA receiver: geometry of the aperture and the quadrant photodiode (thesis section 4.2).

``lps.qada.geometry`` is the one model used by the simulator (image point -> spot -> areas) and by
the estimators (ratios -> spot -> image point); ``lps.qada.coverage`` the coverage of Fig. 4.6.
"""

from lps.qada.geometry import (
    Intrinsics,
    RatioTables,
    image_point_from_spot_centre,
    lights_all_quadrants,
    quadrant_areas,
    ratio_tables,
    ratios,
    ratios_from_areas,
    spot_centre_from_image_point,
)

__all__ = [
    "Intrinsics",
    "RatioTables",
    "image_point_from_spot_centre",
    "lights_all_quadrants",
    "quadrant_areas",
    "ratio_tables",
    "ratios",
    "ratios_from_areas",
    "spot_centre_from_image_point",
]

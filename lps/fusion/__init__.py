"""fusion: the ultrasonic LPS simulation, trilateration and the IR/US Kalman filter (thesis §6.3).

* :mod:`lps.fusion.ultrasonic` -- Kasami-255 BPSK beacons, channel, 8-bit microphone, ToF.
* :mod:`lps.fusion.trilateration` -- damped Gauss-Newton trilateration.
* :mod:`lps.fusion.kalman` -- :class:`FusionFilter` (Eqs. 6.2-6.7, 35 cm gate, fallback).
* :mod:`lps.fusion.experiment` -- the robot experiment of §6.3.3 (Figs. 6.26/6.27).
"""

from lps.fusion.kalman import FIX_STATUSES, FusedEstimate, FusionConfig, FusionFilter
from lps.fusion.trilateration import Trilateration, range_residuals_m, trilaterate
from lps.fusion.ultrasonic import ToFDetection, UltrasonicSystem, corner_beacons, speed_of_sound_m_s

__all__ = [
    "FIX_STATUSES",
    "FusedEstimate",
    "FusionConfig",
    "FusionFilter",
    "ToFDetection",
    "Trilateration",
    "UltrasonicSystem",
    "corner_beacons",
    "range_residuals_m",
    "speed_of_sound_m_s",
    "trilaterate",
]

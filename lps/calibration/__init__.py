"""Receiver calibration (thesis §4.4, §6.2.2): the intrinsics of a QADA receiver from recordings at known poses.

* :func:`calibrate_thesis` — Algorithm 1 (Eq. 4.57, branch and bound, Eqs. 4.58-4.61).
* :func:`calibrate_joint` — every intrinsic at once by non-linear least squares, with uncertainties
  and an identifiability check.
* :func:`load_calibration_data` — recordings + ground truth → :class:`CalibrationData`.
* ``lps calibrate`` (:mod:`lps.calibration.cli`); ``python -m lps.calibration.simulate`` records and
  calibrates the §6.2.2 experiment (docs/calibration.md).

Only ``h_ap / λ`` (and ``l·λ`` in the linear model) is identifiable from image points: ``h_ap`` is
the reference height and ``λ`` is estimated (:mod:`lps.calibration.model`).
"""

from .data import CalibrationData, load_calibration_data, read_ground_truth_csv
from .joint import CalibrationResult, SingularDesign, calibrate_joint
from .model import DEFAULT_FREE, PARAMS, positioning_errors
from .thesis import ThesisOptions, calibrate_thesis

__all__ = [
           "DEFAULT_FREE",
           "PARAMS",
           "CalibrationData",
           "CalibrationResult",
           "SingularDesign",
           "ThesisOptions",
           "calibrate_joint",
           "calibrate_thesis",
           "load_calibration_data",
           "positioning_errors",
           "read_ground_truth_csv",
]

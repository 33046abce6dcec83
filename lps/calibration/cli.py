"""``lps calibrate FILE.mcap... --ground-truth GT.csv|recording [--method thesis|joint] -o CALIB.toml``.

``lps calibrate --simulate SCENARIO.toml -o DIR [--runs N] [--jobs J]`` instead records the §6.2.2
experiment in simulation, calibrates it with both methods and compares (:mod:`lps.calibration.simulate`).

Estimate a receiver's intrinsics from recordings of it at known poses (thesis §4.4, §6.2.2):

* the recordings' raw frames are correlated again (or their recorded peaks used) for the ratios of
  every beacon (:mod:`lps.calibration.data`);
* the ground truth is a CSV of timed poses (``t_ns,x_m,y_m,z_m,gamma_deg`` [+ ``alpha_deg,beta_deg``,
  ``label``], nearest acquisition time within ``--tolerance-s``), a CSV of labelled segments
  (``label,seq_from,seq_to,x_m,y_m,z_m,gamma_deg``: the pose held over those frame numbers), or
  ``recording`` for the simulator's GroundTruth messages;
* ``--method thesis`` runs Algorithm 1 (:mod:`lps.calibration.thesis`), ``--method joint`` (default)
  the joint least squares (:mod:`lps.calibration.joint`).

The output TOML holds ``method``, ``[receivers.<rx>.intrinsics]`` (what
``services/image_points.py``'s ``load_calibration`` reads: point ``[image_points] calibration`` at it),
``[receivers.<rx>.std]`` and notes (parameters the data cannot determine, residual RMS).
``h_ap`` is the reference height (``--nominal`` / ``--h-ap-mm``): only ``h_ap/λ`` is identifiable,
so ``λ`` is estimated relative to it.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from lps.errors import ConfigError
from lps.qada.geometry import Intrinsics, intrinsics_from_file

from .model import DEFAULT_FREE, PARAMS, with_params


def load_nominal(path, receiver_id: str) -> Intrinsics:
    """Intrinsics from a TOML with ``[receivers.<rx>.intrinsics]`` or ``[intrinsics]`` (a deployment or a
    calibration file)."""
    return intrinsics_from_file(path, receiver_id, "--nominal")[0]


def main(argv: list[str]) -> int:
    argv = list(argv)
    if "--simulate" in argv:
        from .simulate import main as simulate_main

        rest = list(argv)
        rest.remove("--simulate")
        return simulate_main(rest, prog="lps calibrate --simulate")
    p = argparse.ArgumentParser(prog="lps calibrate", description=__doc__.splitlines()[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="\n".join(__doc__.splitlines()[2:]))
    p.add_argument("recordings", nargs="+", help="MCAP recordings of the receiver at known poses")
    p.add_argument("--ground-truth", required=True, metavar="GT.csv|recording",
                   help="CSV of timed poses or labelled segments, or 'recording' (simulator truth messages)")
    p.add_argument("--method", choices=("thesis", "joint"), default="joint")
    p.add_argument("--receiver", default=None, help="receiver id (default: the only one recorded)")
    p.add_argument("--nominal", default=None, help="TOML with the nominal intrinsics ([receivers.<rx>.intrinsics] "
                                                   "or [intrinsics]); default lps.qada.geometry.Intrinsics()")
    p.add_argument("--h-ap-mm", type=float, default=None, help="reference aperture height (overrides --nominal)")
    p.add_argument("--side-mm", type=float, default=None, help="aperture side l (overrides --nominal)")
    p.add_argument("--free", default=",".join(DEFAULT_FREE),
                   help=f"joint: parameters to estimate, from {','.join(PARAMS)} (default %(default)s)")
    p.add_argument("--tolerance-s", type=float, default=0.05, help="timed ground truth: largest |t_frame - t_gt|")
    p.add_argument("--literal", action="store_true", help="thesis: Algorithm 1's own tolerances, one round")
    p.add_argument("--pose-method", default="aoa", help="thesis: the PositioningAlgorithm (default aoa)")
    p.add_argument("--unweighted", action="store_true", help="joint: ignore the ratio covariances")
    p.add_argument("-o", "--output", required=True, help="calibration TOML to write")
    args = p.parse_args(argv)

    from .data import load_calibration_data
    from .joint import calibrate_joint
    from .thesis import ThesisOptions, calibrate_thesis

    if not (args.tolerance_s >= 0):
        raise ConfigError("--tolerance-s", f"must be >= 0, got {args.tolerance_s}")
    free = [f.strip() for f in args.free.split(",") if f.strip()]
    for f in free:
        if f not in PARAMS:
            raise ConfigError("--free", f"unknown parameter {f!r} (choose from {', '.join(PARAMS)})")
    if not free:
        raise ConfigError("--free", "no parameter to estimate")
    gt = args.ground_truth
    data = load_calibration_data(args.recordings, "recording" if gt == "recording" else Path(gt), args.receiver,
                                 args.tolerance_s)
    rx = data.receiver_id
    nominal = load_nominal(args.nominal, rx) if args.nominal else Intrinsics()
    over = {k: v for k, v in (("h_ap_mm", args.h_ap_mm), ("side_mm", args.side_mm)) if v is not None}
    if over:
        nominal = with_params(nominal, **over)
    if args.method == "thesis":
        opt = ThesisOptions.literal(pose_method=args.pose_method) if args.literal else ThesisOptions(
            pose_method=args.pose_method)
        res = calibrate_thesis(data, nominal, opt)
    else:
        res = calibrate_joint(data, nominal, free, weighted=not args.unweighted)
    out = Path(args.output)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(res.to_toml(rx))
    i = res.intrinsics
    print(f"lps calibrate ({res.method}): {data.n_frames} frames, {len(data.group_labels)} poses -> {out}\n"
          f"  x_c = {i.x_c_mm * 1e3:+.2f} um, y_c = {i.y_c_mm * 1e3:+.2f} um, lambda = {i.lam:.4f}, "
          f"delta = {i.delta_rad:+.4f} rad (h_ap {i.h_ap_mm} mm, l {i.side_mm} mm)", file=sys.stderr)
    for n in res.notes:
        print(f"  note: {n}", file=sys.stderr)
    return 0

"""The default rerun layout for the viewer: the 3D world, the QADA image plane, the correlation
functions, the metrics and the text log (entity layout in :mod:`lps.viewer.logger`)."""

from __future__ import annotations

from collections.abc import Sequence

import rerun.blueprint as rrb

__all__ = ["METRIC_PLOTS", "default_blueprint"]

# metrics/<kind> folder -> plot title
METRIC_PLOTS = {
    "error_position_m": "position error (m)",
    "error_rotation_deg": "rotation error (deg)",
    "fix_rate_hz": "fixes per second",
    "residual_rms_mm": "residual RMS (mm)",
    "snr_db": "SNR (dB)",
    "psr_db": "PSR (dB)",
    "agc_gain": "AGC gain",
    "service_errors": "service errors",
}


def _per_receiver(kind: type, root: str, title: str, receivers: Sequence[str]):
    if not receivers:
        return kind(origin=root, name=title)
    views = [kind(origin=f"{root}/{rx}", name=f"{title} {rx}") for rx in receivers]
    return views[0] if len(views) == 1 else rrb.Tabs(*views)


def default_blueprint(receivers: Sequence[str] = ()) -> rrb.Blueprint:
    """Layout: world (3D) and log on the left; image plane, correlation and metrics on the right.

    With ``receivers`` given, the image plane and the correlation panel get one tab per receiver
    (otherwise every receiver's sensor plane is drawn in the same view).

    Examples
    --------
    >>> isinstance(default_blueprint(["rx1"]), rrb.Blueprint)
    True
    """
    metrics = rrb.Tabs(*[rrb.TimeSeriesView(origin=f"metrics/{k}", name=title) for k, title in METRIC_PLOTS.items()])
    left = rrb.Vertical(
        rrb.Spatial3DView(origin="world", name="World"),
        rrb.TextLogView(origin="log", name="Log"),
        row_shares=[3, 1],
    )
    right = rrb.Vertical(
        rrb.Horizontal(
            _per_receiver(rrb.Spatial2DView, "sensor", "QADA image plane", receivers),
            _per_receiver(rrb.Spatial2DView, "correlation", "Correlation", receivers),
        ),
        metrics,
        row_shares=[3, 2],
    )
    return rrb.Blueprint(rrb.Horizontal(left, right, column_shares=[3, 2]), collapse_panels=False)

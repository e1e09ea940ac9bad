"""The rerun viewer layout for intentd recordings, declared in code.

A 3D view of the workspace (``world/...``: goals, hand and trail, gaze, forecasts, robot, takeover
point) beside a column of time series: each goal's probability, the posterior entropy, and the
daemon's processing latency with its overrun count. The time panel opens on ``sample_time``.
Entity paths are listed in :mod:`intentd.sim_bridge.recorder`.
"""
from __future__ import annotations

import rerun.blueprint as rrb

SAMPLE_TIMELINE = "sample_time"
TICK_TIMELINE = "tick"


def default_blueprint(show_events: bool = True) -> rrb.Blueprint:
    """3D workspace on the left (three fifths), plots stacked on the right."""
    plots = [
        rrb.TimeSeriesView(name="goal probability", origin="plots/probability"),
        rrb.TimeSeriesView(name="entropy (nats)", origin="plots/entropy"),
        rrb.TimeSeriesView(name="latency (us) and overruns", contents=["plots/latency_us", "plots/overruns"]),
    ]
    if show_events:
        plots.append(rrb.TextLogView(name="events", origin="events"))
    return rrb.Blueprint(
        rrb.Horizontal(
            # The eye behind and above the user (origin), looking across the table at the goals.
            rrb.Spatial3DView(name="workspace", origin="world",
                              eye_controls=rrb.EyeControls3D(position=[0.0, -0.7, 1.1], look_target=[0.0, 0.7, 0.1],
                                                             eye_up=[0.0, 0.0, 1.0])),
            rrb.Vertical(*plots),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline=SAMPLE_TIMELINE),
        collapse_panels=True,
    )

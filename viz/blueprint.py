"""Default Rerun blueprint (viewer layout) of a swarm run.

Layout: the spatial view of ``world/**`` on the left (2-D or 3-D from the
run's dimension); on the right, F(t) and the minimum distance on top and,
below, tabs with the per-agent trigger signals (‖e_i‖, max_j ‖e_j − e_i‖ and
the trigger threshold), ‖ū_i‖ for all agents, the event counts τ¹/τ², and a
faults tab (agent state lanes, message counters, fault log).

Trails and event markers are drawn with per-entity *visible time ranges*
(a window of ticks behind the time cursor), so the recording holds each
sample once and the viewer accumulates the history.

The entity paths used here are the ones documented in :mod:`viz.rerun_log`.
``rerun`` is imported only when a blueprint is built.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # pragma: no cover
    from viz.rerun_log import RunMeta

#: Agents up to this many get one small plot each; more share one plot.
PER_AGENT_PLOTS_MAX = 12


def _agent_paths(n: int, leaf: str) -> list[str]:
    return [f"+ /agents/{i}/{leaf}" for i in range(n)]


def default_blueprint(
    meta: "RunMeta",
    *,
    trail_ticks: int = 150,
    event_ticks: int = 4,
) -> Any:
    """Build the default blueprint for a run.

    Parameters
    ----------
    meta:
        The run's :class:`viz.rerun_log.RunMeta` (uses ``N``, ``D``,
        ``scenario``, ``mode``).
    trail_ticks:
        Length of the robot trails, in ticks behind the time cursor.
    event_ticks:
        How many ticks a trigger / τ² / fault marker stays visible
        (0: only at the tick it happened).

    Returns
    -------
    rerun.blueprint.Blueprint
    """
    import rerun.blueprint as rrb

    n = int(meta.N)
    window = lambda ticks: rrb.VisibleTimeRanges(  # noqa: E731
        timeline="tick",
        start=rrb.TimeRangeBoundary.cursor_relative(seq=-int(ticks)),
        end=rrb.TimeRangeBoundary.cursor_relative(seq=0),
    )
    overrides = {
        "world/trails": window(trail_ticks),
        "world/events/trigger": window(event_ticks),
        "world/events/cbf": window(event_ticks),
        "world/faults/messages": window(max(event_ticks, 10)),
    }
    title = f"{meta.scenario} · N={n} · {meta.mode}"
    if int(meta.D) == 3:
        spatial = rrb.Spatial3DView(origin="/world", name=title, overrides=overrides)
    else:
        spatial = rrb.Spatial2DView(origin="/world", name=title, overrides=overrides)

    top = rrb.Horizontal(
        rrb.TimeSeriesView(name="F(t) [m²]", origin="/metrics", contents=["+ /metrics/F"]),
        rrb.TimeSeriesView(name="min distance [m]", origin="/metrics", contents=["+ /metrics/min_dist"]),
    )

    if n <= PER_AGENT_PLOTS_MAX:
        trig = rrb.Grid(
            *[
                rrb.TimeSeriesView(
                    name=f"agent {i}: trigger [m]",
                    origin=f"/agents/{i}",
                    contents=[f"+ /agents/{i}/e_norm", f"+ /agents/{i}/trigger_lhs",
                              f"+ /agents/{i}/threshold"],
                )
                for i in range(n)
            ],
            name="trigger per agent",
        )
    else:
        trig = rrb.TimeSeriesView(name="‖e_i‖ [m]", origin="/agents", contents=_agent_paths(n, "e_norm"))
    u_bar = rrb.TimeSeriesView(name="‖ū_i‖ [m/s]", origin="/agents", contents=_agent_paths(n, "u_bar_norm"))
    events = rrb.TimeSeriesView(name="events τ¹, τ² (cumulative mean)", origin="/metrics",
                                contents=["+ /metrics/tau1", "+ /metrics/tau2"])
    faults = rrb.Vertical(
        rrb.StateTimelineView(name="agent states", origin="/agents", contents=_agent_paths(n, "state")),
        rrb.TimeSeriesView(name="messages (cumulative)", origin="/metrics",
                           contents=["+ /metrics/messages/**"]),
        rrb.TextLogView(name="fault log", origin="/log"),
        name="faults",
    )
    right = rrb.Vertical(
        top,
        rrb.Tabs(trig, u_bar, events, faults, active_tab=0),
        row_shares=[1, 2],
    )
    return rrb.Blueprint(
        rrb.Horizontal(spatial, right, column_shares=[3, 2]),
        rrb.TimePanel(timeline="tick", expanded=True),
        rrb.BlueprintPanel(expanded=True),
        rrb.SelectionPanel(expanded=False),
        collapse_panels=False,
    )

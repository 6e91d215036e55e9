"""The default blueprint: the map, the distances time series (one example track per movement,
and all replayed tracks), the decision text log, and the video view with video input; sent
with the recording (make_active, make_default). It opens on the interesting part: the map
framed on the model region with the example tracks highlighted and the threshold distributions
hidden, the per-track timeline, the decision log showing its body only (track, decision and
time in one readable column), no legend over the curves (the colours are the map's labels) and
the blueprint / selection panels collapsed. View and container ids are derived from the
recording id (uuid5), so the blueprint is deterministic."""

from __future__ import annotations

import uuid

from tracelab.sinks.rerun.layout import TRACK_TIMELINE


def fix_ids(node, seed: str, path: str = "root") -> None:
    """Deterministic blueprint ids (uuid5 of the recording id and the node's place)."""
    if hasattr(node, "id"):
        node.id = uuid.uuid5(uuid.NAMESPACE_URL, f"tracelab:{seed}:{path}")
    contents = getattr(node, "contents", None)
    if isinstance(contents, (list, tuple)):
        for i, child in enumerate(contents):
            if hasattr(child, "id"):
                fix_ids(child, seed, f"{path}/{i}")


def default_blueprint(*, video: bool = False, units: str = "m", seed: str = "tracelab", examples: list[str] | None = None,
                      bounds=None, hidden: list[str] | None = None, timeline: str = TRACK_TIMELINE,
                      y_max: float | None = None, predictions: bool = False):
    """Map view | (video), distances time series, decision text log.

    ``examples``: replay entity paths shown in the first distances tab, on the map and in the
    decision log (one example track per movement reads at a glance; every replayed track in
    the second distances tab). ``bounds``: ``(x_range, y_range)`` the map view opens on (in
    the view's coordinates, i.e. y flipped for metres). ``hidden``: entity paths present but
    hidden on the map (the threshold distributions, the training points). ``timeline``: the
    timeline the recording opens on (the per-track clock, so replayed tracks overlay from 0;
    ``frame`` for recordings with video, whose frames are on that timeline only).
    ``y_max``: the distances range the example tab opens on (zoom out to see all).
    ``predictions``: the recording has trajectory predictions (``/map/predict``, see
    :mod:`tracelab.sinks.rerun.prediction`): the example tracks' are on the map, and their
    movement probabilities in a plot under the distances."""
    import rerun.blueprint as rrb  # lazy: rerun is heavy (~0.5 s) and optional for the rest of tracelab

    ex = [f"/{e.lstrip('/')}" for e in (examples or [])]
    map_contents = ["+ /map/**"]
    pex = ["/map/predict/" + e[len("/map/replay/"):] for e in ex if e.startswith("/map/replay/")]
    if ex:
        map_contents += ["- /map/replay/**", *[f"+ {e}/**" for e in ex]]
        if predictions:
            map_contents += ["- /map/predict/**", *[f"+ {e}/**" for e in pex]]
    map_view = rrb.Spatial2DView(
        name=f"map [{units}]", origin="/", contents=map_contents,
        visual_bounds=rrb.VisualBounds2D(x_range=bounds[0], y_range=bounds[1]) if bounds is not None else None,
        overrides={h: rrb.EntityBehavior(visible=False) for h in (hidden or [])} or None,
    )
    legend = rrb.PlotLegend(visible=False)  # it would cover curves; the colours are the map's labels
    all_series = rrb.TimeSeriesView(name="distances: all replayed tracks", origin="/map/replay", plot_legend=legend)
    if ex:
        ex_view = rrb.TimeSeriesView(name="distances: one track per movement", origin="/map/replay",
                                     contents=[f"+ {e}/**" for e in ex], plot_legend=legend,
                                     axis_y=rrb.ScalarAxis(range=(0.0, y_max)) if y_max else None)
        series = rrb.Tabs(ex_view, all_series, active_tab=0)
    else:
        series = all_series
    log = rrb.TextLogView(
        name="decisions", origin="/map/replay", contents=[f"+ {e}/**" for e in ex] if ex else "$origin/**",
        columns=rrb.TextLogColumns(  # the body says which track, what and when: nothing cut off
            timeline_columns=[rrb.encodings.TimelineColumn(timeline, visible=False)],
            text_log_columns=[rrb.encodings.TextLogColumn("Body"),
                              rrb.encodings.TextLogColumn("EntityPath", visible=False),
                              rrb.encodings.TextLogColumn("LogLevel", visible=False)],
        ),
    )
    right = [series, log]
    shares = [3, 2]
    if predictions:
        right.insert(1, rrb.TimeSeriesView(name="movement probability (prediction)", origin="/map/predict",
                                           contents=[f"+ {e}/movement" for e in pex] if pex else "$origin/**",
                                           axis_y=rrb.ScalarAxis(range=(0.0, 1.0)), plot_legend=legend))
        shares = [3, 2, 2]
    if video:
        right.insert(0, rrb.Spatial2DView(name="video [px]", origin="/video"))
        shares = [2, 2, 1, 1] if predictions else [2, 2, 1]
    root = rrb.Horizontal(map_view, rrb.Vertical(*right, row_shares=shares), column_shares=[3, 2])
    fix_ids(root, seed)
    return rrb.Blueprint(root, rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"),
                         rrb.TimePanel(timeline=timeline, state="collapsed"))


def send_blueprint(rec, application_id: str, blueprint) -> None:
    """``rec.send_blueprint(blueprint)`` without the wall-clock ``log_time`` column that the
    SDK's internal blueprint stream adds (rerun 0.41 ``blueprint.api.create_in_memory_blueprint``
    creates it with log_time enabled): the same steps with log_time disabled. The blueprint
    store's own id stays random (the SDK draws it); its contents are deterministic."""
    import rerun_bindings as bindings  # lazy: rerun is heavy (~0.5 s) and optional for the rest of tracelab
    from rerun.recording_stream import RecordingStream  # lazy: as above

    bp = blueprint.to_blueprint()
    stream = RecordingStream._from_native(
        bindings.new_blueprint(application_id=application_id, make_default=False, make_thread_default=False, default_enabled=True)
    )
    stream.set_log_time_enabled(False)
    stream.set_time("blueprint", sequence=0)
    bp._log_to_stream(stream)
    bindings.send_blueprint(stream.memory_recording().storage, True, True, recording=rec.to_native())

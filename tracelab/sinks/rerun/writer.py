"""Rerun recordings (``.rrd``) of every stage: detections, reconstructions, the traffic model,
the threshold distributions and the online classification replay, with a default blueprint.

Written with the pinned ``rerun-sdk==0.41.0`` (checked against its installed source, not
memory). Entry point: :func:`write_recording`; the pipeline and ``tracelab view`` call it
with plain in-memory objects. The entity layout is described in
:mod:`tracelab.sinks.rerun.layout`, the replay in :mod:`tracelab.sinks.rerun.replay`, the
blueprint in :mod:`tracelab.sinks.rerun.blueprint`.

Determinism: ``send_properties=False`` (no recording start time), ``log_time`` and
``log_tick`` disabled, a fixed recording id (``recording_id``, e.g. the session name),
blueprint view/container ids derived from it (uuid5), the never-flush batcher (chunking does
not depend on timing) and a fixed logging order. Rerun's row and chunk ids are time-based
TUIDs, so two runs are not byte-identical, but ``rerun rrd compare`` agrees.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tracelab.data.detections import Detections, Tracks
from tracelab.errors import UsageError
from tracelab.method.align.online import UNKNOWN
from tracelab.method.model import TrafficModel
from tracelab.session.files import AtomicFile
from tracelab.sinks.rerun.blueprint import default_blueprint, send_blueprint
from tracelab.sinks.rerun.inputs import (
    TestInput,
    TrainInput,
    VideoInput,
    coerce,
    recon_mean,
)
from tracelab.sinks.rerun.layout import (
    CLEAR_AFTER,
    DEFAULT_MAX_REPLAY,
    DETECTION_RGBA,
    DRAW_ORDER,
    FAINT_ALPHA,
    GREY,
    MAX_SOURCE_ENTITIES,
    TRACK_TIMELINE,
    TRAJECTORY_ALPHA,
    Style,
    band_strips,
    cluster_names,
    ellipse_strips,
    entity_name,
    label_entity,
    label_positions,
    model_bounds,
    movement_labels,
    replay_path,
    threshold_colors,
    threshold_names,
    with_alpha,
    xy_cov,
)
from tracelab.sinks.rerun.prediction import (
    DEFAULT_MAX_TRACKS,
    PredictionInput,
    PredictionWriter,
    check_predictions,
)
from tracelab.sinks.rerun.replay import (
    ReplayWriter,
    choose_replay,
    distance_range,
    example_tracks,
    frame_mapper,
)
from tracelab.sinks.rerun.video import log_video


class MapWriter:
    """Logs the static map: the model, the threshold distributions, detections, training and
    test points."""

    def __init__(self, rec, style: Style):
        self.rec = rec
        self.style = style

    def log_model(self) -> None:
        import rerun as rr  # lazy: rerun is heavy (~0.5 s) and optional for the rest of tracelab

        st = self.style
        m = st.model
        cross = getattr(m, "cov_xy", None)
        centers, S = xy_cov(m.mean, m.cov, st.ix, st.iy, cross)
        for c in range(m.k):
            base = f"map/model/{entity_name(st.names[c])}"
            col = st.colors[c]
            rr_strips = ellipse_strips(centers[c], S[c]).astype(np.float32)
            self.rec.log(f"{base}/mean", rr.LineStrips2D([centers[c].astype(np.float32)], colors=[col], radii=[st.r_mean],
                                                         draw_order=DRAW_ORDER["mean"]), static=True)
            self.rec.log(f"{base}/ellipses", rr.LineStrips2D(rr_strips, colors=[with_alpha(col, 170)], radii=[st.r_ellipse],
                                                             draw_order=DRAW_ORDER["ellipses"]), static=True)
            self.rec.log(f"{base}/band", rr.LineStrips2D(band_strips(centers[c], S[c]).astype(np.float32), colors=[with_alpha(col, 255)],
                                                         radii=[st.r_band], draw_order=DRAW_ORDER["ellipses"]), static=True)
        # one label per cluster, at the exit of its mean path, kept apart from the others
        (x0, x1), (y0, y1) = model_bounds(m)
        span = max(x1 - x0, y1 - y0)  # the map opens on these bounds: a label is ~1/8 of it wide, 1/25 high
        pos = label_positions(list(centers), gap=(0.13 * span, 0.04 * span), beyond=0.05 * span)
        self.rec.log(label_entity(), rr.Points2D(pos.astype(np.float32), colors=st.colors, radii=[st.r_label],
                                                 labels=st.labels, show_labels=True, draw_order=DRAW_ORDER["labels"]), static=True)
        if m.thr_pairs.shape[0]:
            tcross = getattr(m, "thr_cov_xy", None)
            tc, tS = xy_cov(m.thr_mean, m.thr_cov, st.ix, st.iy, tcross)
            tcol = threshold_colors(m)
            for i, name in enumerate(threshold_names(m)):
                base = f"map/thresholds/{entity_name(name)}"
                self.rec.log(f"{base}/mean", rr.LineStrips2D([tc[i].astype(np.float32)], colors=[tcol[i]], radii=[2 * st.r_threshold],
                                                             labels=[name], draw_order=DRAW_ORDER["thresholds"]), static=True)
                self.rec.log(f"{base}/ellipses", rr.LineStrips2D(ellipse_strips(tc[i], tS[i]).astype(np.float32), colors=[tcol[i]],
                                                                 radii=[st.r_threshold], draw_order=DRAW_ORDER["thresholds"]), static=True)

    def log_detections(self, det: Detections) -> None:
        import rerun as rr  # lazy: rerun is heavy (~0.5 s) and optional for the rest of tracelab

        if len(det) == 0:
            return
        r, col, order_ = self.style.r_detection, DETECTION_RGBA, DRAW_ORDER["detections"]
        src = np.asarray(det.source).astype(str)
        uniq, inv = np.unique(src, return_inverse=True)
        xy = np.stack([det.x, det.y], axis=1).astype(np.float32)
        if len(uniq) > MAX_SOURCE_ENTITIES:
            self.rec.log("map/detections/all", rr.Points2D(xy, colors=[col], radii=[r], draw_order=order_), static=True)
            return
        order = np.argsort(inv, kind="stable")
        bounds = np.searchsorted(inv[order], np.arange(len(uniq) + 1))
        for j, s in enumerate(uniq):
            rows = order[bounds[j]:bounds[j + 1]]
            self.rec.log(f"map/detections/{entity_name(s or 'detections')}",
                         rr.Points2D(xy[rows], colors=[col], radii=[r], draw_order=order_), static=True)

    def log_train(self, train: TrainInput) -> None:
        import rerun as rr  # lazy: rerun is heavy (~0.5 s) and optional for the rest of tracelab

        st = self.style
        tr = train.tracks
        labels = np.asarray(train.labels, dtype=np.int64)
        if labels.shape != (len(tr),):
            raise UsageError(f"one label per training track is needed ({len(tr)} tracks, {labels.shape} labels)")
        rt = tr.row_track()
        lab_row = labels[rt]
        xy = np.stack([tr.x, tr.y], axis=1).astype(np.float32)
        rec_mean = recon_mean(train.reconstruction) if train.reconstruction is not None else None
        if rec_mean is not None and rec_mean.shape[0] != len(tr):
            raise UsageError(f"the reconstruction has {rec_mean.shape[0]} tracks, the training set {len(tr)}")
        for c in range(st.model.k):
            base = f"map/train/{entity_name(st.names[c])}"
            col = st.colors[c]
            sel = lab_row == c
            if sel.any():
                self.rec.log(f"{base}/points", rr.Points2D(xy[sel], colors=[with_alpha(col, FAINT_ALPHA)], radii=[st.r_point],
                                                           draw_order=DRAW_ORDER["train_points"]), static=True)
            if rec_mean is not None:
                members = labels == c
                if members.any():
                    strips = np.stack([rec_mean[members, 0], rec_mean[members, 1]], axis=-1).astype(np.float32)
                    self.rec.log(f"{base}/trajectories", rr.LineStrips2D(strips, colors=[with_alpha(col, TRAJECTORY_ALPHA)], radii=[st.r_track],
                                                                         draw_order=DRAW_ORDER["train_trajectories"]), static=True)

    def log_test_points(self, tracks: Tracks, final: np.ndarray) -> None:
        import rerun as rr  # lazy: rerun is heavy (~0.5 s) and optional for the rest of tracelab

        st = self.style
        rt = tracks.row_track()
        xy = np.stack([tracks.x, tracks.y], axis=1).astype(np.float32)
        fr = final[rt]
        for c in range(st.model.k):
            sel = fr == c
            if sel.any():
                self.rec.log(f"map/test/{entity_name(st.names[c])}/points",
                             rr.Points2D(xy[sel], colors=[with_alpha(st.colors[c], FAINT_ALPHA)], radii=[st.r_point],
                                         draw_order=DRAW_ORDER["test_points"]), static=True)
        for name, sel in (("undecided", (fr < 0) & (fr != UNKNOWN)), ("unknown", fr == UNKNOWN)):
            if sel.any():
                self.rec.log(f"map/test/{name}/points", rr.Points2D(xy[sel], colors=[with_alpha(GREY, FAINT_ALPHA)],
                                                                    radii=[st.r_point], draw_order=DRAW_ORDER["test_points"]),
                             static=True)


def write_recording(
    path,
    *,
    model: TrafficModel,
    train=None,
    test=None,
    detections: Detections | None = None,
    video=None,
    recording_id: str = "tracelab",
    application_id: str = "tracelab",
    units: str | None = None,
    max_replay: int | None = DEFAULT_MAX_REPLAY,
    clear_after: float | None = CLEAR_AFTER,
    connect: str | None = None,
    predictions: PredictionInput | None = None,
    max_predict: int | None = DEFAULT_MAX_TRACKS,
) -> Path:
    """Write the ``.rrd`` recording of a run (see the module docstring for the layout).

    ``train``: :class:`TrainInput` (or a ``(tracks, labels, reconstruction)`` tuple / dict);
    ``test``: :class:`TestInput` (or ``(tracks, replay[, values])``); ``detections``: the raw
    table; ``video``: :class:`VideoInput`. ``units``: ``"m"`` or ``"px"`` (default: the model's
    ``params["units"]``, else metres). ``max_replay``: replay at most this many test tracks
    (None: all). ``clear_after``: seconds after its last row at which a replayed track's marker
    and path leave the map (a last row with empty lists; None: they stay). ``recording_id``: a fixed
    string (the session name) so that identical runs give identical recordings. ``connect``: a Rerun gRPC proxy URL (``rerun+http://HOST:PORT/proxy``, a
    running viewer) that receives the same stream as the file. ``predictions``: the
    trajectory predictions of the test tracks (:class:`tracelab.sinks.rerun.prediction.PredictionInput`),
    drawn beside the replay of at most ``max_predict`` replayed tracks (the example tracks
    first; None: every replayed track). Returns the path written.
    """
    import rerun as rr  # lazy: rerun is heavy (~0.5 s) and optional for the rest of tracelab

    train = coerce(train, TrainInput, "train")
    test = coerce(test, TestInput, "test")
    video = coerce(video, VideoInput, "video")
    if units is None:
        units = str(model.params.get("units", "m")) if isinstance(model.params, dict) else "m"
    if units not in ("m", "px"):
        raise UsageError(f"units must be 'm' or 'px', not {units!r}")
    if "x" not in model.dims or "y" not in model.dims:
        raise UsageError(f"the model has no x and y dimensions (dims {model.dims})")
    if train is not None and train.movements is not None and len(train.movements) != len(train.labels):
        raise UsageError(f"one movement label per training track is needed ({len(train.labels)} tracks, "
                         f"{len(train.movements)} movement labels)")
    check_predictions(predictions)
    if predictions is not None and test is None:
        raise UsageError("predictions are drawn beside the replay of the test tracks: give test too")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)

    # the replay set and its times (decides the time kind and the frame mapping)
    chosen = np.arange(0)
    t_all = np.zeros(0)
    if test is not None:
        chosen = choose_replay(len(test.tracks), max_replay)
        rp = test.replay
        t_all = rp.t + test.tracks.t0[rp.track]  # every test row: frame numbers do not depend on the cap
    time_kind = "timestamp" if t_all.size and float(np.nanmax(np.abs(t_all))) > 1e8 else "duration"
    frame_of = frame_mapper(t_all, video)

    rec = rr.RecordingStream(application_id, recording_id=str(recording_id), send_properties=False,
                             batcher_config=rr.ChunkBatcherConfig.NEVER())
    rec.set_log_time_enabled(False)
    rec.set_log_tick_enabled(False)
    out = AtomicFile(path)  # a fresh random temporary beside the file: no planted name or link is written through
    tmp = out.tmp
    if connect:
        rec.set_sinks(rr.FileSink(str(tmp)), rr.GrpcSink(connect))
    else:
        rec.save(tmp)
    try:
        ex_idx = example_tracks(test, chosen, model.k) if test is not None else np.zeros(0, np.int64)
        examples = [replay_path(test.tracks, int(i)) for i in ex_idx]
        y_max = distance_range(test, ex_idx) if ex_idx.size else None
        labels = movement_labels(model, tracks=train.tracks if train is not None else None,
                                 labels=train.labels if train is not None else None,
                                 movements=train.movements if train is not None else None, y_up=units == "m")
        (x0, x1), (y0, y1) = model_bounds(model)
        view_bounds = ((x0, x1), (-y1, -y0) if units == "m" else (y0, y1))  # the map's y flip for metres
        hidden = ["/map/thresholds"] + [f"/map/{part}/{entity_name(n)}/{leaf}" for n in cluster_names(model)
                                        for part, leaf in (("train", "points"), ("model", "ellipses"))]
        send_blueprint(rec, application_id, default_blueprint(video=video is not None, units=units, seed=str(recording_id),
                                                              examples=examples, bounds=view_bounds, hidden=hidden,
                                                              y_max=y_max, predictions=predictions is not None,
                                                              # with video, open where the video plays along the map
                                                              timeline="frame" if video is not None else TRACK_TIMELINE))
        style = Style(model, units, labels)
        w = MapWriter(rec, style)
        if units == "m":
            rec.log("map", rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
        w.log_model()
        if detections is not None:
            w.log_detections(detections)
        if train is not None:
            w.log_train(train)
        if test is not None:
            final = test.replay.final_decisions(len(test.tracks))
            w.log_test_points(test.tracks, final)
            rw = ReplayWriter(rec, style, time_kind, clear_after=clear_after)
            ents = rw.log(test, chosen, frame_of)
            if predictions is not None:
                PredictionWriter(rec, style, rw.time_col, clear_after=clear_after).log(
                    predictions, test.tracks, np.array(sorted(ents), dtype=np.int64), ents, frame_of, max_predict, first=ex_idx)
        if video is not None:
            log_video(rec, video)
        rec.flush()
    except BaseException as e:
        rec.disconnect()
        out.__exit__(type(e), e, e.__traceback__)
        raise
    rec.disconnect()
    with out:
        pass
    return path

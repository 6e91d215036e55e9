"""Rerun recordings (``.rrd``) of every stage: detections, reconstructions, the traffic model,
the threshold distributions and the online classification replay, with a default blueprint.

Written with the pinned ``rerun-sdk==0.41.0`` (checked against its installed source, not
memory). Entry point: :func:`write_recording`; the pipeline and ``tracelab view`` call it
with plain in-memory objects.

Entity layout (K clusters, T threshold distributions; ``<c>`` a cluster name, ``<thr>`` a
threshold name such as ``thr_c1_c0``, ``<track>`` ``"<source>:<track_id>"`` escaped)
-------------------------------------------------------------------------------------------
Static (logged once, ``static=True``):

* ``/map``                             a ``Transform3D`` flipping y when units are metres (the
  2-D view draws y down, so without it a map would be mirrored and left turns would look like
  right turns); logged values are the model's own coordinates. Pixels: no flip.
* ``/map/detections/<source>``         raw detections, ``Points2D`` (one entity per source;
  more than ``MAX_SOURCE_ENTITIES`` sources share ``/map/detections/all``)
* ``/map/train/<c>/points``            training track points of cluster c, ``Points2D``
* ``/map/train/<c>/trajectories``      reconstructed training trajectories, ``LineStrips2D``
  (one strip per track)
* ``/map/test/<c>/points``             test track points by final decision, ``Points2D``
* ``/map/model/<c>/mean``              cluster mean path, one strip
* ``/map/model/<c>/ellipses``          2-sigma ellipses at the N model grid points, N closed strips
* ``/map/thresholds/<thr>/mean`` and ``.../ellipses``  the same for each Wasserstein threshold
  distribution

Temporal (timelines ``time``: source log time = track t + ``Tracks.t0``, a duration in seconds
or a timestamp when it looks like Unix time; ``frame``: the frame sequence, see below):

* ``/map/replay/<track>``  ONE entity per replayed track holding: ``Points2D`` (the current
  observation, coloured by the current decision), ``LineStrips2D`` (the online reconstruction
  on the model grid so far), ``Scalars`` (K + T columns: the prefix Mahalanobis distance to
  each cluster, then the distance to each threshold distribution; names and colours from the
  map, ``SeriesLines`` static) and ``TextLog`` (a row whenever the decision changes, the first
  decision included; decision -1, "undecided", is grey). Arc-length models do not expose their
  online path, so there the "reconstruction so far" is the observed path so far. A ``Clear``
  ``clear_after`` seconds (default 1 s) after a track's last row takes its marker and path off
  the map (the plot keeps its series; the text log keeps its entries).
* ``/video/frame`` (``AssetVideo`` + ``VideoFrameReference`` when Rerun decodes the codec, else
  JPEG ``EncodedImage`` frames) and ``/video/tracks`` (``Points2D`` centroids with track-id
  labels + ``Boxes2D``, one row per frame) on the ``frame`` timeline when video input is given.

Blueprint: the map (2-D view of ``/map/**``), a distances time-series view in two tabs (one
example track per movement, and all replayed tracks), the decision text log, and the video
view with video input; sent with the recording (make_active, make_default).

Entity count: 5 + 4K + 2T + sources + replayed tracks (+ 2 with video). The replay is capped
at ``max_replay`` tracks (default 200, evenly spaced over the test set so all movements appear;
``None`` replays every test track); the remaining test tracks still appear as points.

What the ellipses show: at grid point n, the 2-sigma contour (Mahalanobis radius 2) of the
model's marginal 2-D Gaussian of the position (x(g_n), y(g_n)): centre the cluster mean, and
covariance [[Kx[n,n], Cxy[n]], [Cxy[n], Ky[n,n]]] where Kx, Ky are the (regularised) per-
dimension covariances. The model keeps x and y independent (no cross term), so Cxy = 0 and the
ellipses are axis-aligned; they are still drawn as rotated ellipses from the eigen-decomposition
(a model attribute ``cov_xy`` (K, N), if present, is used) so a cross term drops in later.
Threshold ellipses use the barycenter covariances the same way.

Frame sequence: the video frame index when video input is given (log times are mapped to
frames through the video's (time, frame) pairs); otherwise the rank of the log time among all
distinct test replay times (rounded to 1 us), which for camera-clock data is the frame number.

Determinism: ``send_properties=False`` (no recording start time), ``log_time`` and
``log_tick`` disabled, a fixed recording id (``recording_id``, e.g. the session name),
blueprint view/container ids derived from it (uuid5), the never-flush batcher (chunking does
not depend on timing) and a fixed logging order. Rerun's row and chunk ids are time-based
TUIDs, so two runs are not byte-identical, but ``rerun rrd compare`` agrees.
"""

from __future__ import annotations

import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tracelab.data.detections import Detections, Tracks
from tracelab.errors import UsageError
from tracelab.method.model import TrafficModel

__all__ = [
    "TrainInput", "TestInput", "VideoInput", "write_recording", "default_blueprint", "ellipse_strips",
    "online_values", "entity_name", "replay_path", "session_inputs", "PALETTE", "MAX_SOURCE_ENTITIES", "DEFAULT_MAX_REPLAY",
]

DEFAULT_MAX_REPLAY = 200
CLEAR_AFTER = 1.0  # s after a replayed track's last row before its marker and path are cleared
MAX_SOURCE_ENTITIES = 32
ELLIPSE_POINTS = 33  # points per closed ellipse strip (first == last)
N_SIGMA = 2.0

#: cluster colours (RGB), cycled; tab10 without grey
PALETTE = np.array(
    [
        [31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189],
        [140, 86, 75], [227, 119, 194], [188, 189, 34], [23, 190, 207],
    ],
    dtype=np.uint8,
)
GREY = np.array([150, 150, 150], dtype=np.uint8)


# ---------------------------------------------------------------------------------- inputs
@dataclass
class TrainInput:
    """Training set: tracks, their cluster labels and (optionally) their reconstruction,
    anything with ``.mean`` (B, 2+, G) or the (B, 2+, G) array itself (x, y first)."""

    tracks: Tracks
    labels: np.ndarray
    reconstruction: Any = None


@dataclass
class TestInput:
    """Test set and its classification replay. ``values`` (B, 2, N): the online
    reconstruction on the model grid (what the classifier compared); None: recomputed with
    :func:`online_values` (costs one more classification pass)."""

    tracks: Tracks
    replay: Any  # tracelab.method.classify.Replay
    values: np.ndarray | None = None
    rule: str = "exclusion"
    __test__ = False  # not a pytest class


@dataclass
class VideoInput:
    """Video detections (pixels): one row per detection with its frame index, centroid (the
    tracked image point) and optionally its box (x0, y0, x1, y1). ``t`` (optional): the
    detection's time on the same clock as the tracks, used to map replay times to frames.
    ``path``: the video file. Frames: with ``embed`` the file is embedded as an ``AssetVideo``
    (+ ``VideoFrameReference`` per frame) when Rerun can decode its codec (AV1, H.264, H.265,
    VP9); otherwise (e.g. OpenCV's ``mp4v``) every ``frame_step``-th frame is decoded with
    OpenCV, downscaled to at most ``max_width`` and stored as JPEG (``EncodedImage``), at most
    ``max_frames`` frames (the step grows to fit), which bounds the file size."""

    frame: np.ndarray
    x: np.ndarray
    y: np.ndarray
    track_id: np.ndarray | None = None
    boxes: np.ndarray | None = None
    t: np.ndarray | None = None
    path: str | Path | None = None
    embed: bool = True
    frame_step: int = 1
    max_frames: int = 1200
    max_width: int = 480
    jpeg_quality: int = 70

    @classmethod
    def from_result(cls, result, path=None, **kw) -> "VideoInput":
        """From a :class:`tracelab.ingest.video.VideoResult`: pixels and boxes per detection,
        frame index ``round(t * fps)`` (the importer's clock starts at the first frame)."""
        det = result.detections
        fps = float(result.summary.get("fps") or 0.0)
        if not fps > 0:
            raise UsageError("the video result has no frame rate; pass frame indices yourself")
        frame = np.rint(np.asarray(det.t, dtype=np.float64) * fps).astype(np.int64)
        px = np.asarray(result.pixels, dtype=np.float64)
        return cls(frame=frame, x=px[:, 0], y=px[:, 1], track_id=np.asarray(det.track_id), boxes=result.boxes,
                   t=np.asarray(det.t), path=path, **kw)


def _coerce(obj, cls, what):
    if obj is None or isinstance(obj, cls):
        return obj
    # stages.TrainResult / stages.TestResult
    if cls is TrainInput and hasattr(obj, "clusters") and hasattr(obj, "trajectories"):
        tracks, traj = obj.tracks, obj.trajectories
        if len(traj) != len(tracks):  # arc-length: tracks that never reached the gate were dropped
            index = {(str(a), str(b)): i for i, (a, b) in enumerate(zip(tracks.source, tracks.track_id))}
            tracks = tracks.subset(np.array([index[(str(a), str(b))] for a, b in zip(traj.source, traj.track_id)], dtype=np.int64))
        return TrainInput(tracks, obj.clusters.labels, traj)
    if cls is TestInput and hasattr(obj, "replay") and hasattr(obj, "tracks"):
        return TestInput(obj.tracks, obj.replay)
    if isinstance(obj, dict):
        return cls(**obj)
    if isinstance(obj, (tuple, list)):
        return cls(*obj)
    raise UsageError(f"{what} must be a {cls.__name__}, a dict or a tuple, not {type(obj).__name__}")


# --------------------------------------------------------------------------------- helpers
def entity_name(s: str) -> str:
    """One escaped entity path part."""
    import rerun as rr

    return rr.escape_entity_path_part(str(s) if str(s) else "_")


def cluster_colors(k: int) -> np.ndarray:
    """(k, 3) uint8: the palette, or for more clusters than it holds, k evenly spaced hues."""
    if k <= len(PALETTE):
        return PALETTE[:k].copy()
    import colorsys

    return np.array([[round(255 * c) for c in colorsys.hsv_to_rgb(i / k, 0.75, 0.9)] for i in range(k)], dtype=np.uint8)


def threshold_colors(model: TrafficModel) -> np.ndarray:
    """Each threshold distribution: the mean of its pair's colours, lightened."""
    cc = cluster_colors(model.k).astype(np.float64)
    if model.thr_pairs.shape[0] == 0:
        return np.zeros((0, 3), dtype=np.uint8)
    mix = 0.5 * (cc[model.thr_pairs[:, 0]] + cc[model.thr_pairs[:, 1]])
    return np.clip(0.6 * mix + 0.4 * 255, 0, 255).astype(np.uint8)


def threshold_names(model: TrafficModel) -> list[str]:
    names = model.names or [f"c{c}" for c in range(model.k)]
    return [f"thr_{names[a]}_{names[b]}" for a, b in model.thr_pairs]


def ellipse_strips(centers: np.ndarray, covs: np.ndarray, n_sigma: float = N_SIGMA, n_points: int = ELLIPSE_POINTS) -> np.ndarray:
    """Closed ellipse polylines (M, n_points, 2) for M 2-D Gaussians: centres (M, 2), covariances
    (M, 2, 2); the contour at Mahalanobis radius ``n_sigma``, rotated by the eigenvectors."""
    centers = np.asarray(centers, dtype=np.float64)
    covs = np.asarray(covs, dtype=np.float64)
    w, V = np.linalg.eigh(covs)  # (M, 2), (M, 2, 2) columns eigenvectors
    a = np.linspace(0.0, 2.0 * np.pi, n_points)
    a[-1] = 0.0  # exactly closed
    unit = np.stack([np.cos(a), np.sin(a)], axis=-1)  # (P, 2)
    scaled = unit[None] * (n_sigma * np.sqrt(np.clip(w, 0.0, None)))[:, None, :]  # (M, P, 2)
    return centers[:, None, :] + np.einsum("mij,mpj->mpi", V, scaled)


def _xy_cov(mean: np.ndarray, cov: np.ndarray, ix: int, iy: int, cross: np.ndarray | None):
    """Per group g and grid point n: centres (G, N, 2) and 2x2 covariances (G, N, 2, 2)."""
    G, _, N = mean.shape
    centers = np.stack([mean[:, ix], mean[:, iy]], axis=-1)
    vx = np.einsum("gnn->gn", cov[:, ix])
    vy = np.einsum("gnn->gn", cov[:, iy])
    c = np.zeros((G, N)) if cross is None else np.asarray(cross, dtype=np.float64)
    S = np.empty((G, N, 2, 2))
    S[..., 0, 0], S[..., 1, 1], S[..., 0, 1], S[..., 1, 0] = vx, vy, c, c
    return centers, S


def _recon_mean(rec) -> np.ndarray:
    if isinstance(rec, np.ndarray):
        m = rec
    elif hasattr(rec, "values") and hasattr(rec, "dims"):  # stages.Trajectories
        m = rec.values[:, [rec.dims.index("x"), rec.dims.index("y")]]
    else:  # gp.fit.Reconstruction
        m = rec.mean
    m = np.asarray(m, dtype=np.float64)
    if m.ndim != 3 or m.shape[1] < 2:
        raise UsageError(f"a reconstruction must be (tracks, 2, grid points), got {m.shape}")
    return m


def online_values(model: TrafficModel, tracks: Tracks, rule: str = "exclusion", horizon: float | None = None) -> np.ndarray:
    """The online reconstruction (B, 2, N) on the model grid that :func:`classify_tracks`
    compares with the clusters, recomputed with the classifier's own online reconstructor
    (:func:`tracelab.method.classify.online_values`). Filled grid points never change, so the first k
    points are the reconstruction after k points were filled."""
    from tracelab.method import classify

    n = len(tracks)
    if n == 0:
        return np.zeros((0, 2, model.grid.n))
    clf = classify.OnlineClassifier(model, rule=rule, capacity=n)
    horizon = float(model.grid.values[-1]) if horizon is None else horizon
    return classify.online_values(clf.recon, tracks, horizon=horizon)


# ------------------------------------------------------------------------------- blueprint
def _fix_ids(node, seed: str, path: str = "root") -> None:
    """Deterministic blueprint ids (uuid5 of the recording id and the node's place)."""
    if hasattr(node, "id"):
        node.id = uuid.uuid5(uuid.NAMESPACE_URL, f"tracelab:{seed}:{path}")
    contents = getattr(node, "contents", None)
    if isinstance(contents, (list, tuple)):
        for i, child in enumerate(contents):
            if hasattr(child, "id"):
                _fix_ids(child, seed, f"{path}/{i}")


def default_blueprint(*, video: bool = False, units: str = "m", seed: str = "tracelab", examples: list[str] | None = None):
    """Map view | (video), distances time series, decision text log.

    ``examples``: replay entity paths shown in the first distances tab (one example track per
    movement reads at a glance; every replayed track in the second tab)."""
    import rerun.blueprint as rrb

    map_view = rrb.Spatial2DView(name=f"map [{units}]", origin="/", contents=["+ /map/**"])
    all_series = rrb.TimeSeriesView(name="distances: all replayed tracks", origin="/map/replay")
    if examples:
        ex = rrb.TimeSeriesView(name="distances: one track per movement", origin="/map/replay",
                                contents=[f"+ /{e.lstrip('/')}" for e in examples])
        series = rrb.Tabs(ex, all_series, active_tab=0)
    else:
        series = all_series
    log = rrb.TextLogView(name="decisions", origin="/map/replay")
    right = [series, log]
    if video:
        right.insert(0, rrb.Spatial2DView(name="video [px]", origin="/video"))
    root = rrb.Horizontal(map_view, rrb.Vertical(*right, row_shares=[2, 2, 1] if video else [3, 1]), column_shares=[3, 2])
    _fix_ids(root, seed)
    return rrb.Blueprint(root, rrb.TimePanel(timeline="time", expanded=True), collapse_panels=False)


def _send_blueprint(rec, application_id: str, blueprint) -> None:
    """``rec.send_blueprint(blueprint)`` without the wall-clock ``log_time`` column that the
    SDK's internal blueprint stream adds (rerun 0.41 ``blueprint.api.create_in_memory_blueprint``
    creates it with log_time enabled): the same steps with log_time disabled. The blueprint
    store's own id stays random (the SDK draws it); its contents are deterministic."""
    import rerun_bindings as bindings
    from rerun.recording_stream import RecordingStream

    bp = blueprint.to_blueprint()
    stream = RecordingStream._from_native(
        bindings.new_blueprint(application_id=application_id, make_default=False, make_thread_default=False, default_enabled=True)
    )
    stream.set_log_time_enabled(False)
    stream.set_time("blueprint", sequence=0)
    bp._log_to_stream(stream)
    bindings.send_blueprint(stream.memory_recording().storage, True, True, recording=rec.to_native())


# ---------------------------------------------------------------------------------- writer
class _Writer:
    def __init__(self, rec, model: TrafficModel, units: str, time_kind: str, clear_after: float | None = None):
        self.rec = rec
        self.clear_after = clear_after
        self.model = model
        self.units = units
        self.time_kind = time_kind  # "duration" | "timestamp"
        self.names = model.names or [f"c{c}" for c in range(model.k)]
        self.colors = cluster_colors(model.k)
        ix, iy = model.dims.index("x"), model.dims.index("y")
        self.ix, self.iy = ix, iy
        scale = 1.0 if units == "m" else 10.0
        self.r_point = 0.06 * scale
        self.r_line = 0.04 * scale

    def decision_colors(self, dec: np.ndarray) -> np.ndarray:
        """Colour of each decision as packed 0xRRGGBBAA; -1 (no decision yet, arc models
        before the gate): grey."""
        dec = np.asarray(dec, dtype=np.int64)
        rgb = np.where((dec >= 0)[:, None], self.colors[np.clip(dec, 0, None) % len(self.colors)], GREY).astype(np.uint32)
        return (rgb[:, 0] << 24) | (rgb[:, 1] << 16) | (rgb[:, 2] << 8) | np.uint32(255)

    def name_of(self, d) -> str:
        return self.names[int(d)] if 0 <= int(d) < len(self.names) else "undecided"

    def time_col(self, t: np.ndarray):
        import rerun as rr

        if self.time_kind == "timestamp":
            return rr.TimeColumn("time", timestamp=np.asarray(t, dtype=np.float64))
        return rr.TimeColumn("time", duration=np.asarray(t, dtype=np.float64))

    # -- static ------------------------------------------------------------------------
    def log_model(self) -> None:
        import rerun as rr

        m = self.model
        cross = getattr(m, "cov_xy", None)
        centers, S = _xy_cov(m.mean, m.cov, self.ix, self.iy, cross)
        for c in range(m.k):
            base = f"map/model/{entity_name(self.names[c])}"
            col = self.colors[c]
            rr_strips = ellipse_strips(centers[c], S[c]).astype(np.float32)
            self.rec.log(f"{base}/mean", rr.LineStrips2D([centers[c].astype(np.float32)], colors=[col], radii=[2 * self.r_line],
                                                         labels=[self.names[c]], show_labels=True), static=True)
            self.rec.log(f"{base}/ellipses", rr.LineStrips2D(rr_strips, colors=[col], radii=[0.5 * self.r_line]), static=True)
        if m.thr_pairs.shape[0]:
            tcross = getattr(m, "thr_cov_xy", None)
            tc, tS = _xy_cov(m.thr_mean, m.thr_cov, self.ix, self.iy, tcross)
            tcol = threshold_colors(m)
            for i, name in enumerate(threshold_names(m)):
                base = f"map/thresholds/{entity_name(name)}"
                self.rec.log(f"{base}/mean", rr.LineStrips2D([tc[i].astype(np.float32)], colors=[tcol[i]], radii=[1.5 * self.r_line],
                                                             labels=[name]), static=True)
                self.rec.log(f"{base}/ellipses", rr.LineStrips2D(ellipse_strips(tc[i], tS[i]).astype(np.float32), colors=[tcol[i]],
                                                                 radii=[0.5 * self.r_line]), static=True)

    def log_detections(self, det: Detections) -> None:
        import rerun as rr

        if len(det) == 0:
            return
        src = np.asarray(det.source).astype(str)
        uniq, inv = np.unique(src, return_inverse=True)
        xy = np.stack([det.x, det.y], axis=1).astype(np.float32)
        if len(uniq) > MAX_SOURCE_ENTITIES:
            self.rec.log("map/detections/all", rr.Points2D(xy, colors=[GREY], radii=[0.5 * self.r_point]), static=True)
            return
        order = np.argsort(inv, kind="stable")
        bounds = np.searchsorted(inv[order], np.arange(len(uniq) + 1))
        for j, s in enumerate(uniq):
            rows = order[bounds[j]:bounds[j + 1]]
            self.rec.log(f"map/detections/{entity_name(s or 'detections')}", rr.Points2D(xy[rows], colors=[GREY], radii=[0.5 * self.r_point]),
                         static=True)

    def log_train(self, train: TrainInput) -> None:
        import rerun as rr

        tr = train.tracks
        labels = np.asarray(train.labels, dtype=np.int64)
        if labels.shape != (len(tr),):
            raise UsageError(f"one label per training track is needed ({len(tr)} tracks, {labels.shape} labels)")
        rt = tr.row_track()
        lab_row = labels[rt]
        xy = np.stack([tr.x, tr.y], axis=1).astype(np.float32)
        rec_mean = _recon_mean(train.reconstruction) if train.reconstruction is not None else None
        if rec_mean is not None and rec_mean.shape[0] != len(tr):
            raise UsageError(f"the reconstruction has {rec_mean.shape[0]} tracks, the training set {len(tr)}")
        for c in range(self.model.k):
            base = f"map/train/{entity_name(self.names[c])}"
            col = self.colors[c]
            sel = lab_row == c
            if sel.any():
                self.rec.log(f"{base}/points", rr.Points2D(xy[sel], colors=[col], radii=[0.5 * self.r_point]), static=True)
            if rec_mean is not None:
                members = labels == c
                if members.any():
                    strips = np.stack([rec_mean[members, 0], rec_mean[members, 1]], axis=-1).astype(np.float32)
                    self.rec.log(f"{base}/trajectories", rr.LineStrips2D(strips, colors=[col], radii=[0.3 * self.r_line]), static=True)

    def log_test_points(self, tracks: Tracks, final: np.ndarray) -> None:
        import rerun as rr

        rt = tracks.row_track()
        xy = np.stack([tracks.x, tracks.y], axis=1).astype(np.float32)
        fr = final[rt]
        for c in range(self.model.k):
            sel = fr == c
            if sel.any():
                self.rec.log(f"map/test/{entity_name(self.names[c])}/points",
                             rr.Points2D(xy[sel], colors=[self.colors[c]], radii=[0.4 * self.r_point]), static=True)
        sel = fr < 0
        if sel.any():
            self.rec.log("map/test/undecided/points", rr.Points2D(xy[sel], colors=[GREY], radii=[0.4 * self.r_point]), static=True)

    # -- replay ------------------------------------------------------------------------
    def log_replay(self, test: TestInput, chosen: np.ndarray, frame_of) -> dict:
        import rerun as rr

        m = self.model
        tracks, rp = test.tracks, test.replay
        K, T = m.k, m.thr_pairs.shape[0]
        values = test.values
        if values is None and m.along == "time":
            values = online_values(m, tracks.subset(chosen), rule=test.rule)
            vals_of = {int(i): j for j, i in enumerate(chosen)}
        elif values is not None:
            values = np.asarray(values, dtype=np.float64)
            if values.shape[0] != len(tracks) or values.shape[-1] != m.grid.n:
                raise UsageError(f"test values must be ({len(tracks)}, 2, {m.grid.n}), got {values.shape}")
            vals_of = {int(i): int(i) for i in chosen}
        else:  # arc-length models: the online path is not exposed; draw the observations so far
            vals_of = None
        values32 = values[:, :2].transpose(0, 2, 1).astype(np.float32) if values is not None else None  # (B, N, 2)
        thr_names = threshold_names(m)
        series_names = list(self.names) + thr_names
        series_colors = np.concatenate([self.colors, threshold_colors(m)]) if T else self.colors
        series = rr.SeriesLines(names=series_names, colors=series_colors, widths=[1.5] * K + [1.0] * T)
        # rows of every chosen track, sorted by (track, t, final); per-row values computed for
        # all rows at once, the loop only slices
        sel_rows = np.flatnonzero(np.isin(rp.track, chosen))
        order = sel_rows[np.lexsort((rp.final[sel_rows], rp.t[sel_rows], rp.track[sel_rows]))]
        tr_o = rp.track[order]
        lo = np.searchsorted(tr_o, chosen, side="left")
        hi = np.searchsorted(tr_o, chosen, side="right")
        t_o = rp.t[order]
        t_log_all = t_o + tracks.t0[tr_o]
        frame_all = np.asarray(frame_of(t_log_all), dtype=np.int64)
        dec_all = np.asarray(rp.decision[order], dtype=np.int64)
        col_all = self.decision_colors(dec_all)
        scal_all = np.concatenate([rp.distances[order], rp.thresholds[order]], axis=1)
        k_all = np.asarray(rp.k[order], dtype=np.int64)
        static = [series, rr.Points2D.from_fields(radii=[2.0 * self.r_point]), rr.LineStrips2D.from_fields(radii=[self.r_line])]
        ents = {}
        for j, i in enumerate(chosen):
            a, b = lo[j], hi[j]
            if a == b:
                continue
            path = replay_path(tracks, i)
            ents[int(i)] = path
            t_rows = t_o[a:b]
            final = rp.final[order[a:b]]
            ts, xs, ys = tracks.track(i)
            # observation rows are the track's first observations in order; the final
            # (horizon) row repeats the last observation at or before the horizon
            obs = np.searchsorted(ts, t_rows + 1e-9, side="right") - 1
            obs = np.clip(np.where(final, obs, np.minimum(obs, np.searchsorted(ts, t_rows - 1e-9, side="left"))), 0, len(ts) - 1)
            pos = np.stack([xs[obs], ys[obs]], axis=1).astype(np.float32)
            if values32 is not None:
                k = k_all[a:b]
                v = values32[vals_of[int(i)]]
            else:
                k = obs + 1
                v = np.stack([xs, ys], axis=1).astype(np.float32)
            tot = int(k.sum())
            strips_pts = v[np.arange(tot) - np.repeat(np.cumsum(k) - k, k)] if tot else np.zeros((0, 2), np.float32)
            col = col_all[a:b]
            t_log = t_log_all[a:b]
            frames = frame_all[a:b]
            self.rec.log(path, *static, static=True)
            self.rec.send_columns(
                path,
                indexes=[self.time_col(t_log), rr.TimeColumn("frame", sequence=frames)],
                columns=[
                    *rr.Points2D.columns(positions=pos, colors=col),
                    *rr.LineStrips2D.columns(strips=_strips(strips_pts, k), colors=col),
                    *rr.Scalars.columns(scalars=scal_all[a:b]),
                ],
            )
            if self.clear_after is not None:  # hide the track's marker and path once it has ended
                self.rec.send_columns(
                    path,
                    indexes=[self.time_col(t_log[-1:] + self.clear_after),
                             rr.TimeColumn("frame", sequence=[max(int(frame_of(t_log[-1:] + self.clear_after)[0]), int(frames[-1]) + 1)])],
                    columns=rr.Clear.columns(is_recursive=[False]),
                )
            dec = dec_all[a:b]
            ci = np.flatnonzero(np.concatenate([[True], dec[1:] != dec[:-1]]))
            texts = [
                f"{tracks.track_id[i]}: {self.name_of(dec[c])}" + (f" (was {self.name_of(dec[c - 1])})" if c else "")
                + f" at t={t_rows[c]:.2f} s" + (", final" if final[c] else "")
                for c in ci
            ]
            self.rec.send_columns(
                path,
                indexes=[self.time_col(t_log[ci]), rr.TimeColumn("frame", sequence=frames[ci])],
                columns=rr.TextLog.columns(text=texts, level=["INFO"] * len(ci), color=col[ci]),
            )
        return ents

    # -- video -------------------------------------------------------------------------
    def log_video(self, video: VideoInput) -> dict:
        import rerun as rr

        info: dict = {"frames": "none"}
        frame = np.asarray(video.frame, dtype=np.int64)
        if video.path is not None and video.embed:
            info = self._video_frames(video)
        if frame.size == 0:
            return info
        order = np.argsort(frame, kind="stable")
        f_sorted = frame[order]
        frames, counts = np.unique(f_sorted, return_counts=True)
        xy = np.stack([np.asarray(video.x)[order], np.asarray(video.y)[order]], axis=1).astype(np.float32)
        labels = None if video.track_id is None else np.asarray(video.track_id).astype(str)[order].tolist()
        cols = [*rr.Points2D.columns(positions=xy, labels=labels, radii=np.full(len(xy), 3.0, np.float32)).partition(counts)]
        if video.boxes is not None:
            b = np.asarray(video.boxes, dtype=np.float64)[order]
            centers = 0.5 * (b[:, :2] + b[:, 2:])
            half = 0.5 * np.abs(b[:, 2:] - b[:, :2])
            cols += [*rr.Boxes2D.columns(centers=centers.astype(np.float32), half_sizes=half.astype(np.float32)).partition(counts)]
        self.rec.send_columns("video/tracks", indexes=[rr.TimeColumn("frame", sequence=frames)], columns=cols)
        return info

    def _video_frames(self, video: VideoInput) -> dict:
        import rerun as rr

        path = Path(video.path)
        if not path.is_file():
            raise UsageError(f"video file not found: {path}")
        asset = rr.AssetVideo(path=str(path))
        try:
            ts = asset.read_frame_timestamps_nanos()
        except RuntimeError:  # a codec Rerun cannot decode (e.g. mp4v): store JPEG frames
            return self._jpeg_frames(video, path)
        self.rec.log("video/frame", asset, static=True)
        self.rec.send_columns("video/frame", indexes=[rr.TimeColumn("frame", sequence=np.arange(len(ts)))],
                              columns=rr.VideoFrameReference.columns_nanos(ts))
        return {"frames": "asset", "count": int(len(ts))}

    def _jpeg_frames(self, video: VideoInput, path: Path) -> dict:
        import cv2
        import rerun as rr

        cap = cv2.VideoCapture(str(path))
        if not cap.isOpened():
            raise UsageError(f"cannot open video {path}")
        try:
            n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
            step = max(1, int(video.frame_step), -(-n // max(1, int(video.max_frames))) if n > 0 else 1)
            blobs, index = [], []
            scale = 1.0
            i = 0
            while len(blobs) < video.max_frames:
                ok = cap.grab()
                if not ok:
                    break
                if i % step == 0:
                    ok, img = cap.retrieve()
                    if not ok:
                        break
                    h, w = img.shape[:2]
                    scale = min(1.0, video.max_width / float(w))
                    if scale < 1.0:
                        img = cv2.resize(img, (int(round(w * scale)), int(round(h * scale))), interpolation=cv2.INTER_AREA)
                    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(video.jpeg_quality)])
                    if ok:
                        blobs.append(buf.tobytes())
                        index.append(i)
                i += 1
        finally:
            cap.release()
        if not blobs:
            return {"frames": "none"}
        if scale < 1.0:  # show the downscaled frames over the original pixel coordinates
            self.rec.log("video/frame", rr.Transform3D(scale=[1.0 / scale, 1.0 / scale, 1.0]), static=True)
        self.rec.send_columns(
            "video/frame", indexes=[rr.TimeColumn("frame", sequence=np.asarray(index, dtype=np.int64))],
            columns=rr.EncodedImage.columns(blob=blobs, media_type=["image/jpeg"] * len(blobs)),
        )
        return {"frames": "jpeg", "count": len(blobs), "step": step, "scale": scale}


def _strips(points: np.ndarray, lengths: np.ndarray):
    """``LineStrip2D`` Arrow array of len(lengths) strips, strip j the next lengths[j] rows of
    ``points`` (P, 2): built directly, the SDK's per-strip conversion is the bottleneck."""
    import pyarrow as pa
    import rerun as rr

    pts = np.ascontiguousarray(points, dtype=np.float32).reshape(-1)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int32)
    inner = pa.FixedSizeListArray.from_arrays(pa.array(pts, type=pa.float32()), 2)
    dt = rr.components.LineStrip2DBatch._ARROW_DATATYPE
    return pa.ListArray.from_arrays(pa.array(offsets, type=pa.int32()), inner.cast(dt.value_type), type=dt)


def replay_path(tracks: Tracks, i: int) -> str:
    """Entity path of replayed track i: ``map/replay/<source>:<track_id>`` (escaped; the
    source is left out when empty)."""
    src, tid = str(tracks.source[i]), str(tracks.track_id[i])
    return f"map/replay/{entity_name(f'{src}:{tid}' if src else tid)}"


def _examples(test: "TestInput", chosen: np.ndarray, k: int) -> list[str]:
    """One replayed track per final decision (the first of each), for the blueprint."""
    final = test.replay.final_decisions(len(test.tracks))
    out = []
    for c in range(k):
        hit = chosen[final[chosen] == c]
        if hit.size:
            out.append(replay_path(test.tracks, int(hit[0])))
    return out


def _choose_replay(n: int, max_replay: int | None) -> np.ndarray:
    if max_replay is None or n <= max_replay:
        return np.arange(n)
    if max_replay <= 0:
        return np.arange(0)
    return np.unique(np.round(np.linspace(0, n - 1, max_replay)).astype(np.int64))


def _frame_mapper(times: np.ndarray, video: VideoInput | None):
    if video is not None and video.t is not None and len(video.t):
        vt = np.asarray(video.t, dtype=np.float64)
        vf = np.asarray(video.frame, dtype=np.int64)
        o = np.argsort(vt, kind="stable")
        vt, vf = vt[o], vf[o]

        def frame_of(t):
            j = np.clip(np.searchsorted(vt, np.asarray(t) - 1e-6, side="left"), 0, len(vt) - 1)
            return vf[j]

        return frame_of
    uniq = np.unique(np.round(np.asarray(times, dtype=np.float64), 6))

    def frame_of(t):
        return np.searchsorted(uniq, np.round(np.asarray(t, dtype=np.float64), 6))

    return frame_of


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
) -> Path:
    """Write the ``.rrd`` recording of a run (see the module docstring for the layout).

    ``train``: :class:`TrainInput` (or a ``(tracks, labels, reconstruction)`` tuple / dict);
    ``test``: :class:`TestInput` (or ``(tracks, replay[, values])``); ``detections``: the raw
    table; ``video``: :class:`VideoInput`. ``units``: ``"m"`` or ``"px"`` (default: the model's
    ``params["units"]``, else metres). ``max_replay``: replay at most this many test tracks
    (None: all). ``clear_after``: seconds after its last row at which a replayed track's marker
    and path are cleared (``rr.Clear``; None: they stay on the map). ``recording_id``: a fixed string (the session name) so that identical runs give
    identical recordings. Returns the path written.
    """
    import rerun as rr

    train = _coerce(train, TrainInput, "train")
    test = _coerce(test, TestInput, "test")
    video = _coerce(video, VideoInput, "video")
    if units is None:
        units = str(model.params.get("units", "m")) if isinstance(model.params, dict) else "m"
    if units not in ("m", "px"):
        raise UsageError(f"units must be 'm' or 'px', not {units!r}")
    if "x" not in model.dims or "y" not in model.dims:
        raise UsageError(f"the model has no x and y dimensions (dims {model.dims})")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)

    # the replay set and its times (decides the time kind and the frame mapping)
    chosen = np.arange(0)
    t_all = np.zeros(0)
    if test is not None:
        chosen = _choose_replay(len(test.tracks), max_replay)
        rp = test.replay
        t_all = rp.t + test.tracks.t0[rp.track]  # every test row: frame numbers do not depend on the cap
    time_kind = "timestamp" if t_all.size and float(np.nanmax(np.abs(t_all))) > 1e8 else "duration"
    frame_of = _frame_mapper(t_all, video)

    rec = rr.RecordingStream(application_id, recording_id=str(recording_id), send_properties=False,
                             batcher_config=rr.ChunkBatcherConfig.NEVER())
    rec.set_log_time_enabled(False)
    rec.set_log_tick_enabled(False)
    tmp = path.with_name(path.name + ".tmp")
    rec.save(tmp)
    try:
        examples = _examples(test, chosen, model.k) if test is not None else []
        _send_blueprint(rec, application_id, default_blueprint(video=video is not None, units=units, seed=str(recording_id),
                                                               examples=examples))
        w = _Writer(rec, model, units, time_kind, clear_after=clear_after)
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
            w.log_replay(test, chosen, frame_of)
        if video is not None:
            w.log_video(video)
        rec.flush()
    finally:
        rec.disconnect()
    tmp.replace(path)
    return path


# ------------------------------------------------------------------------- from a session
def session_inputs(s) -> dict:
    """``write_recording`` keyword arguments rebuilt from a :class:`tracelab.session.directory.Session`'s
    artifacts (train/test via :func:`tracelab.pipeline.core._results_for_record`), with the
    recording id ``tracelab-<model stage key[:12]>``, the units (pixels when every input is an
    uncalibrated video) and the video overlay of a one-video session. ``tracelab view
    SESSION`` uses it; ``tracelab run --rrd`` can (``write_recording(path, **session_inputs(s))``)
    so that both write the same recording."""
    try:
        key = s.manifest["stages"]["model"]["key"]
    except (KeyError, TypeError):
        raise UsageError(f"session {s.path} has no model yet; run tracelab run first") from None
    out: dict = {"model": s.model(), "recording_id": f"tracelab-{key[:12]}"}
    units = _session_units(s)
    if units:
        out["units"] = units
    video = _session_video(s, units)
    if video is not None:
        out["video"] = video
    if s.has("classifications.parquet") and s.has("clusters.parquet"):
        from tracelab.pipeline.core import _results_for_record

        out["train"], out["test"], out["detections"] = _results_for_record(s, None)
    elif s.has("detections.parquet"):
        out["detections"] = s.detections()
    return out


def _session_units(s) -> str | None:
    """"px" when every ingested input reports pixel coordinates (uncalibrated video), else None
    (metres, the default). Looks for ``units`` in the ingest summaries: a string ("px"/"m") or
    a mapping with an ``x`` entry."""
    try:
        ing = s.json("ingest.json") if s.has("ingest.json") else None
    except Exception:  # an unreadable summary must not stop the recording
        return None
    found = []

    def walk(o):
        if isinstance(o, dict):
            for k, v in o.items():
                if k == "units":
                    found.append(v.get("x") if isinstance(v, dict) else v)
                else:
                    walk(v)
        elif isinstance(o, list):
            for v in o:
                walk(v)

    walk(ing)
    found = [f for f in found if isinstance(f, str)]
    return "px" if found and all(f == "px" for f in found) else None


def _session_video(s, units: str | None):
    """The video overlay of a session made from one uncalibrated video: its detections (pixels)
    on the frame timeline (frame = round(t * fps)) and the video file when it is still there.
    Boxes are not kept in sessions, so only centroids are shown. None otherwise."""
    if units != "px" or not s.has("ingest.json"):
        return None
    videos = {}
    for inp in s.json("ingest.json").get("inputs", []):
        for vpath, vs in ((inp.get("summary") or {}).get("video") or {}).items():
            videos[vpath] = vs
    if len(videos) != 1:
        return None
    (vpath, vs), = videos.items()
    fps = float(vs.get("fps") or 0.0)
    if not fps > 0:
        return None
    dets = [s.detections(name) for name in ("detections.parquet", "test_detections.parquet") if s.has(name)]
    dets = [d for d in dets if len(d)]
    if not dets:
        return None
    t = np.concatenate([d.t for d in dets])
    return VideoInput(
        frame=np.rint(t * fps).astype(np.int64), x=np.concatenate([d.x for d in dets]), y=np.concatenate([d.y for d in dets]),
        track_id=np.concatenate([d.track_id for d in dets]), t=t, path=vpath if Path(vpath).is_file() else None,
    )

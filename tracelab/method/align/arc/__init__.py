r"""Arc-length parameterisation (``along="arc"``, docs/method.md §20): tracks on a path-length grid from a gate.

Why. The paper aligns every track at its first detection and models the next 3 s. On real
intersections vehicles are first seen 20-40 m before the junction and many wait at the stop
line, so a time-aligned model sees the entry lane and the waiting time, not the movement.
Along the path, standing still adds nothing, and every track is aligned where it enters a
region that every movement crosses (the *gate*).

Pipeline (offline, :func:`.offline.reconstruct`)
---------------------------------------
1. **GP in time.** Every track is smoothed by the Wiener-velocity GP
   (:func:`tracelab.method.gp.fit.reconstruct`, hyperparameters fitted per track) on a fine time
   grid (half the median observation interval).
2. **Path polyline.** The smoothed positions are followed with a dead band ``eps``: a new
   vertex is taken when the position is at least ``eps`` from the last vertex (``eps`` =
   ``EPS_FRACTION`` of the grid spacing) *and* the posterior velocity differs from zero
   (``vx^2/var_x + vy^2/var_y >= MOVING_CHI2``, 99 % for 2 dof; the displacement of a slow
   creep is not lost, it is counted when the motion becomes clear). The arc length s(t) is
   the length of that polyline (the length of the smoothed path), so a vehicle standing
   still adds no arc length even though its smoothed position jitters. Each vertex keeps the last time the vehicle was
   near it, so waiting time is attributed to the point where the vehicle waited. The online
   classifier follows its filtered positions with the same rule.
3. **Gate** (:class:`tracelab.data.gate.Gate`, chosen by :mod:`.gate`), where s = 0:

   * ``"auto"`` (default): a circle around the scene centre. The centre is the point where
     paths of the most tracks cross at the most different headings (a histogram of the
     smoothed paths; per cell, the number of tracks times one minus the axial mean
     resultant length of their headings, smoothed; the peak, refined by a weighted
     centroid). The radius is ``GATE_MARGIN`` (1.1) times the largest per-track closest
     approach to the centre that is *supported* by at least ``max(3, 0.5 %)`` of the tracks
     within 10 % below it, i.e. slightly above the largest closest approach, ignoring
     isolated outliers (a track parked at the edge of the picture), never a group of tracks
     (a side street off the centre). Only tracks whose path is at least half the median
     path length size the circle (fragments, tracks found or lost half-way, do not).
   * ``"first"``: the first detection (s = 0 at the start of every track).
   * a path to a JSON file of entry lines, ``{"lines": [[[x1, y1], [x2, y2]], ...]}``
     (or a plain list of such segments, or ``{"lines": [{"name": "S", "a": [x, y],
     "b": [x, y]}, ...]}``): s = 0 where a track first crosses a line moving towards the
     centroid of the lines; "inside" is the convex hull of the line end points.

   Tracks that never reach the gate are dropped and listed (``traj.extra["arc_dropped"]``),
   unless they pass by it along a known movement (item 6). The gate and grid length can be
   chosen once for many batches with :func:`freeze`; the gate is stored in the model file
   (``TrafficModel.arc``, an :class:`tracelab.method.model.ArcState`).
4. **Resampling** on the uniform grid ``u = 0 .. L`` (``N = arc_n`` points, default 60;
   ``L = arc_factor * radius``, default twice the gate radius, so about 1 m spacing for a
   30 m gate, but at least ``POST_FRACTION`` (half) of the median path length after the
   gate (a one-approach scene, whose paths never cross, gets a small circle at the common
   entry lane: the grid must still reach where the movements part); for line gates the radius is the mean distance of the line midpoints from
   their centroid, for ``"first"`` L is the median path length). Dimensions: ``x(u)``,
   ``y(u)`` and ``t(u)``, the time since the gate (the speed profile).
5. **Tails: extended along the final heading, never extrapolated in time.** A track whose
   path ends before ``u = L`` continues in a straight line along the heading of its last
   ``2`` grid spacings of path, and ``t`` continues at the track's final speed (the speed
   over those last two spacings, at least half the track's median moving speed). Extended
   points are marked ``valid = False``. The model (and the clustering) use the extended
   values; the online classifier never extends (its final decision uses the observed prefix).
6. **Tracks first seen inside the gate** are aligned by arc position: the first point of the
   track is projected onto the paths of the tracks that did cross the gate (with a heading
   check), the path of the track is compared with each of them from there on, and the
   start arc ``u0`` is the median over the ``ALIGN_NEIGHBOURS`` best matches. The head
   ``u < u0`` is filled with the mean of those matches (``valid = False``); the time since
   the gate is the matches' time at ``u0`` plus the track's own time. A track whose best
   match is worse than two grid spacings RMS is kept but marked low-confidence; one that
   moves less than ``ALIGN_SPACINGS`` grid spacings in all (a parked vehicle) is dropped.
   A track that passes by a circular gate without entering it is aligned the same way when
   its path matches (RMS within two spacings), and dropped otherwise. All are counted
   (``traj.extra["arc_counts"]``) and the dropped ones listed (``arc_dropped``).

Online (:class:`.online.ArcClassifier`, :func:`classify_tracks`)
----------------------------------------------------------------
Each observation updates a per-track Kalman filter (the model's median hyperparameters);
the filtered position is followed with the same dead band; when the path enters the gate,
and then every time the arc passes the next grid point, the interpolated position there is
appended to the incremental Cholesky prefix distances
(:class:`tracelab.method.align.online.PrefixMahalanobis`). A stationary vehicle adds no arc length, so
no grid point and no change of decision. A track first seen inside the gate is aligned to
the cluster mean paths once it has moved ``ALIGN_SPACINGS`` grid spacings; its distances run
over the window of grid points from its start arc on (the leading block of the trailing
covariance block, factorised once per start index); as long as its path matches some
cluster mean paths much better than others (RMS within one grid spacing of the best), only
those are candidates, re-matched every grid spacing; each candidate is compared from its own
start arc and the most likely one named (docs/method.md §26). A track passing by a circular gate is
aligned the same way once it moves away from the centre (undecided if it matches no
movement). The model describes smoothed paths, the classifier sees online ones: the
covariance of their difference, measured on training tracks (:func:`.offline.online_error`, stored in
the model), is added to every cluster and threshold covariance. Before the first grid point
the decision is -1 (undecided); at the end of a track nothing is extrapolated.
"""

from __future__ import annotations

import numpy as np

from tracelab.data.detections import Tracks
from tracelab.data.gate import Gate, load_lines
from tracelab.data.params import Params
from tracelab.data.trajectories import Trajectories
from tracelab.method.align.arc.entry import entry_stats
from tracelab.method.align.arc.gate import GATE_MARGIN, auto_radius, closest_approach, resolve_gate, scene_centre
from tracelab.method.align.arc.offline import (
    arc_settings,
    freeze,
    freeze_sample,
    frozen,
    is_frozen,
    online_error,
    reconstruct,
)
from tracelab.method.align.arc.online import ArcClassifier, online_filter
from tracelab.method.align.arc.path import EPS_FRACTION
from tracelab.method.align.base import Alignment
from tracelab.method.align.kalman import filter_tracks
from tracelab.method.align.online import Replay
from tracelab.method.model import PRIOR_TRACKS, ArcState, TrafficModel

__all__ = [
    "ArcAlignment", "Gate", "resolve_gate", "scene_centre", "closest_approach", "auto_radius", "load_lines",
    "reconstruct", "freeze", "online_error", "arc_settings", "ArcClassifier", "classify_tracks", "EPS_FRACTION",
    "GATE_MARGIN",
]


class ArcAlignment(Alignment):
    """``along="arc"`` (module docstring)."""

    along = "arc"
    model_needs_tracks = False  # the online error is measured during reconstruction

    def horizon(self, p) -> None:
        return None

    def grid(self, p: Params) -> None:
        return None

    def freeze(self, tracks: Tracks, p: Params) -> Params:
        return freeze(tracks, p)

    def frozen(self, tracks: Tracks, p: Params) -> tuple[Params, np.ndarray | None]:
        return frozen(tracks, p)

    def freeze_sample(self, n: int, p: Params | None = None) -> np.ndarray:
        return np.zeros(0, dtype=np.int64) if p is not None and is_frozen(p) else freeze_sample(n)

    def reconstruct(self, tracks: Tracks, p: Params, hyper=None, model_extras: bool = True,
                    templates: np.ndarray | None = None) -> Trajectories:
        return reconstruct(tracks, p, hyper=hyper, with_online_error=model_extras, templates=templates)

    def online_error(self, traj: Trajectories, tracks: Tracks | None, p0: np.ndarray, seed: int = 0) -> None:
        return None

    def reconstruct_counts(self, traj: Trajectories) -> dict:
        if "model_arc" not in traj.extra:
            return {}
        g = traj.extra["model_arc"].get("gate", {})
        if g.get("kind") == "circle":
            counts = {"gate": f"circle r={g['radius']:.4g} at ({g['centre'][0]:.4g}, {g['centre'][1]:.4g})"}
        else:
            counts = {"gate": str(g.get("kind"))}
        counts.update({k: int(v) for k, v in traj.extra.get("arc_counts", {}).items() if v})
        return counts

    def dropped(self, traj: Trajectories) -> list:
        return list(traj.extra.get("arc_dropped", []))

    def attach_inputs(self, traj: Trajectories) -> dict:
        """Each track's entry point on the gate (grid point 0) and whether it was seen
        entering (not first seen inside the gate, grid point 0 observed)."""
        seen = traj.valid[:, 0] & ~np.asarray(traj.extra.get("arc_inside", np.zeros(len(traj), bool)), dtype=bool)
        ix, iy = traj.dims.index("x"), traj.dims.index("y")
        return {"entry": traj.values[:, [ix, iy], 0], "seen": seen}

    def attach(self, model: TrafficModel, traj: Trajectories, labels: np.ndarray, inputs: dict | None = None) -> None:
        if "model_arc" not in traj.extra:
            return
        model.arc = ArcState.from_dict(traj.extra["model_arc"])
        # where each movement enters the gate, from its members seen entering (docs/method.md §22)
        inputs = self.attach_inputs(traj) if inputs is None else inputs
        mean, cov, n = entry_stats(inputs["entry"], inputs["seen"], labels, model.k, PRIOR_TRACKS)
        model.arc.entry = {"mean": mean, "cov": cov, "n": n}

    def classifier(self, model: TrafficModel, rule: str = "exclusion", capacity: int = 1) -> ArcClassifier:
        return ArcClassifier(model, rule=rule, capacity=capacity)

    def online_grid_values(self, model: TrafficModel, tracks: Tracks, rule: str = "exclusion",
                           horizon: float | None = None) -> None:
        return None

    def online_path(self, model: TrafficModel, tracks: Tracks) -> np.ndarray:
        """The classifier's filtered positions (its path follower's input), per observation."""
        return filter_tracks(online_filter(model, max(1, len(tracks))), tracks)

    def replay_horizon(self, model: TrafficModel) -> None:
        return None

    def final_times(self, model: TrafficModel, tracks: Tracks) -> np.ndarray:
        return tracks.durations if len(tracks) else np.zeros(0)


def classify_tracks(model: TrafficModel, tracks: Tracks, rule: str = "exclusion") -> Replay:
    """Replay every track (times since its start) through an :class:`ArcClassifier`, frame
    by frame, all tracks at once; one row per observation plus a final row per track
    (``final`` True, at the track's last time, the observed prefix only)."""
    return ArcAlignment().classify_tracks(model, tracks, rule=rule)

"""The alignment interface: how tracks are put on the model grid, offline and online.

An alignment (``along``) decides everything that depends on the grid's coordinate: the
preprocessing horizon, the grid, the fitted state chosen once for many batches
(:meth:`Alignment.freeze`), the offline reconstruction, the online-error covariance the model
adds to its clusters, the fitted state stored with the model, and the online classifier.
The two implementations are :class:`tracelab.method.align.time.TimeAlignment` (the paper) and
:class:`tracelab.method.align.arc.ArcAlignment` (arc length from a gate, docs/method.md §20);
:func:`tracelab.method.align.get` is the one place that picks one.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping

import numpy as np

from tracelab.data.detections import Tracks
from tracelab.data.grid import GRID_COLUMNS, UNITS, Grid
from tracelab.data.params import Params
from tracelab.data.trajectories import Trajectories
from tracelab.method.align.online import Replay, replay
from tracelab.method.model import TrafficModel

__all__ = ["Alignment", "param"]


def param(p, name: str):
    """A method parameter from a :class:`Params` or a plain dict of them (None when absent)."""
    if isinstance(p, Mapping):
        return p.get(name)
    return getattr(p, name)


class Alignment(ABC):
    """One alignment of tracks to the model grid (module docstring)."""

    along: str = ""

    @property
    def unit(self) -> str:
        """Unit of the grid coordinate ("s" or "m")."""
        return UNITS[self.along]

    @property
    def grid_column(self) -> str:
        """Name of the grid coordinate's column in the session tables ("t" or "s")."""
        return GRID_COLUMNS[self.along]

    #: whether :meth:`online_error` needs the training tracks (the pipeline loads them for it)
    model_needs_tracks: bool = False

    @abstractmethod
    def horizon(self, p) -> float | None:
        """Preprocessing horizon of a :class:`Params` (or dict): tracks cut after it (None: whole tracks)."""

    @abstractmethod
    def grid(self, p: Params) -> Grid | None:
        """The model grid when it follows from the parameters alone (None: chosen from the data)."""

    @abstractmethod
    def freeze(self, tracks: Tracks, p: Params) -> Params:
        """``p`` with what is chosen from the data fixed, so that batches of ``tracks``
        reconstructed separately share one grid (identity when nothing is chosen)."""

    def frozen(self, tracks: Tracks, p: Params) -> tuple[Params, np.ndarray | None]:
        """:meth:`freeze` and what every batch's :meth:`reconstruct` is given besides
        (``templates``: arc, the sampled training tracks that cross the gate, which the tracks
        first seen inside it are aligned to, so that a track's reconstruction does not depend
        on its batch). Default: ``(freeze(tracks, p), None)``."""
        return self.freeze(tracks, p), None

    def freeze_sample(self, n: int, p: Params | None = None) -> np.ndarray:
        """Indices of the ``n`` tracks that :meth:`freeze` reads (the same choice it makes
        itself), so that a distributed run gathers only those: ``freeze(tracks.subset(idx))``
        equals ``freeze(tracks)``; none when ``p`` already fixes everything. Default: none
        (nothing is chosen from the data)."""
        return np.zeros(0, dtype=np.int64)

    @abstractmethod
    def reconstruct(self, tracks: Tracks, p: Params, hyper=None, model_extras: bool = True,
                    templates: np.ndarray | None = None) -> Trajectories:
        """Batched reconstruction of every track onto the model grid (Problem 1);
        ``model_extras`` False may skip what only the first batch's trajectories keep;
        ``templates``: the second item of :meth:`frozen` (None: from ``tracks`` themselves)."""

    @abstractmethod
    def online_error(self, traj: Trajectories, tracks: Tracks | None, p0: np.ndarray, seed: int = 0) -> np.ndarray | None:
        """The covariance (2, N, N) of the online minus the offline reconstruction that the
        model adds to every cluster (None: the model's default regulariser)."""

    def reconstruct_counts(self, traj: Trajectories) -> dict:
        """What the reconstruction reports beyond the track count (arc: the gate and the
        alignment counts), in the order the session manifest lists them."""
        return {}

    def dropped(self, traj: Trajectories) -> list:
        """Tracks the reconstruction left out: ``[(source, track_id, reason)]``."""
        return []

    def attach_inputs(self, traj: Trajectories) -> dict:
        """Per-track arrays of ``traj`` that :meth:`attach` needs besides its fitted state (a
        distributed run gathers them from every partition); none by default."""
        return {}

    @abstractmethod
    def attach(self, model: TrafficModel, traj: Trajectories, labels: np.ndarray, inputs: dict | None = None) -> None:
        """Store the fitted alignment state of ``traj`` (cluster ``labels``) on ``model``;
        ``inputs``: :meth:`attach_inputs` of the trajectories (None: of ``traj``)."""

    @abstractmethod
    def classifier(self, model: TrafficModel, rule: str = "exclusion", capacity: int = 1):
        """The online classifier of the model: ``step(idx, t, x, y)``, ``finish(idx)``,
        ``current(idx)``, ``filled(idx)`` -> (distances, thresholds, decisions)."""

    @abstractmethod
    def online_grid_values(self, model: TrafficModel, tracks: Tracks, rule: str = "exclusion",
                           horizon: float | None = None) -> np.ndarray | None:
        """The online reconstruction (B, 2, N) the classifier compares with the clusters
        (None when this alignment does not recompute it)."""

    def online_path(self, model: TrafficModel, tracks: Tracks) -> np.ndarray | None:
        """Where the classifier places each observation of ``tracks`` (rows, 2), for an
        alignment that does not recompute grid values (:meth:`online_grid_values`); None
        when it does."""
        return None

    @abstractmethod
    def replay_horizon(self, model: TrafficModel) -> float | None:
        """Observations after this time are left out of a replay (None: none)."""

    @abstractmethod
    def final_times(self, model: TrafficModel, tracks: Tracks) -> np.ndarray:
        """Time of each track's final row in a replay."""

    def classify_tracks(self, model: TrafficModel, tracks: Tracks, rule: str = "exclusion",
                        horizon: float | None = None) -> Replay:
        """Replay every track of ``tracks`` (times since its start) through the online
        classifier, frame by frame, all tracks at once; one row per observation plus a
        final row per track (``final`` True). ``horizon``: observations after it are left
        out (default :meth:`replay_horizon`)."""
        clf = self.classifier(model, rule=rule, capacity=max(1, len(tracks)))
        horizon = self.replay_horizon(model) if horizon is None else horizon
        return replay(clf, tracks, horizon, self.final_times(model, tracks))

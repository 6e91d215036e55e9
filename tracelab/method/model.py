"""The intersection traffic model (Problem 2): per cluster and dimension, the mean and
the regularised covariance of the reconstructed trajectories over the model grid.

Given reconstructed posterior means ``values`` of shape (B, D, N) on a :class:`Grid`
(D feature dimensions such as ``("x", "y")``, or ``("x", "y", "t")`` along arc length)
and cluster labels, :func:`fit_model` computes for each cluster k and dimension d

    M_k,d  = mean over the J_k member trajectories                      (N,)
    K_k,d  = 1/(J_k - 1) sum_j (v_j - M)(v_j - M)^T   + regularisation   (N, N)

(docs/method.md §4, §13: the average, not the sum; J_k - 1, not N - 1) and its lower Cholesky
factor, precomputed once for the online classifier (docs/method.md §5).

Regularisation (documented choice). An empirical 60x60 covariance from a few hundred smooth
curves is near-singular, and nearly zero at the grid start where every track is aligned.
We add an *observation term*: a classified track is itself a noisy reconstruction, so its
distance to a cluster must count that noise. It is ``extra_cov`` when given (the covariance
of the online reconstruction error, see :meth:`tracelab.method.align.base.Alignment.online_error`), else the median
posterior variance of the training reconstructions at each grid point (``noise_var``). A
jitter of ``jitter`` (default 1e-6) times the mean diagonal keeps every factorisation well
conditioned. The choice is recorded in the model file.

Threshold distributions (docs/method.md §6, §15, generalised). Clusters are grouped by where they
start (clusters whose mean start points are within ``group_radius`` of each other, default a
quarter of the median mean-path length, share an approach). In every group with more than one
cluster, the *default* cluster is the one whose mean path turns least (the straight movement),
and for each other cluster j of the group a threshold distribution is the equal-weight W2
barycenter of the default and j, per dimension (docs/method.md §3, §12). The barycenter is taken between the
movements' own covariances, and the observation term above is added to it afterwards, as to
every cluster: it describes the classified track, not the movements (taking the barycenter
of the regularised covariances instead made straight vehicles settle 0.2 s later).

The fitted state of the arc-length alignment (gate, grid spacing, dead band, online error
covariance, counts; docs/method.md §20) is a typed :class:`ArcState` of the model
(``TrafficModel.arc``), None for time-grid models.

Saved as a versioned ``.npz`` of plain arrays plus a JSON metadata string (no pickle;
:meth:`TrafficModel.to_npz_bytes`); the arc state is stored in the metadata as
``params["arc"]``, as it always was.
"""

from __future__ import annotations

import io
import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tracelab.data.gate import Gate
from tracelab.data.grid import Grid
from tracelab.errors import ModelError, UsageError
from tracelab.method.modelfile import read_model_file
from tracelab.method.modelstats import blocked_moments
from tracelab.method.wasserstein import barycenter2

MODEL_VERSION = 1
MODEL_SCHEMA = "tracelab.model"

__all__ = ["TrafficModel", "ArcState", "fit_model", "model_from_moments", "shrink_to_pooled", "shrink_weights",
           "load_model", "MODEL_VERSION", "PRIOR_TRACKS", "CO_DEFAULT_TURN"]

#: the weight, in tracks, of the pooled prior a movement's spread is shrunk towards
#: (docs/method.md §22): a movement resting on clearly more tracks keeps its own spread
PRIOR_TRACKS = 5.0
#: clusters of an approach group turning at most this much more than its straightest one
#: [rad] (a quarter of a right-angle turn) are all its defaults (co-defaults, docs/method.md §23)
CO_DEFAULT_TURN = np.pi / 8

_ARC_FIELDS = ("gate", "eps", "spacing", "length", "n", "speed", "gate_spec", "counts", "online_error", "entry")


@dataclass
class ArcState:
    """The fitted arc-length alignment of a model: the ``gate`` (s = 0), the dead band ``eps``
    of the path follower, the grid ``spacing``, ``length`` and ``n`` points, the median
    training ``speed`` (the online velocity prior; None: 1), the gate as given (``gate_spec``), the
    alignment ``counts`` of the training tracks, and ``online_error`` (2, N, N): the
    covariance of the online minus the offline path, added to every cluster online (None
    while it is being measured). ``other``: keys of a model file this version does not know,
    kept so that a file reads and writes back unchanged."""

    gate: Gate
    eps: float
    spacing: float
    length: float
    n: int
    speed: float | None = None
    gate_spec: str | None = None
    counts: dict | None = None
    online_error: np.ndarray | None = None
    entry: dict | None = None
    other: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """The JSON form stored in the model file (``meta["params"]["arc"]``)."""
        d = {"gate": self.gate.to_dict(), "eps": self.eps, "spacing": self.spacing, "length": self.length, "n": self.n}
        opt = {"speed": self.speed, "gate_spec": self.gate_spec, "counts": self.counts,
               "online_error": None if self.online_error is None else np.asarray(self.online_error).tolist(),
               "entry": None if self.entry is None else {k: np.asarray(v).tolist() for k, v in self.entry.items()}}
        d.update({k: v for k, v in opt.items() if v is not None})
        d.update(self.other)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "ArcState":
        try:
            E = d.get("online_error")
            counts = d.get("counts")
            en = d.get("entry")
            if en is not None:
                en = {"mean": np.asarray(en["mean"], dtype=np.float64).reshape(-1, 2),
                      "cov": np.asarray(en["cov"], dtype=np.float64).reshape(-1, 2, 2),
                      "n": np.asarray(en["n"], dtype=np.int64).reshape(-1)}
            return cls(Gate.from_dict(d["gate"]), d["eps"], d["spacing"], d["length"], d["n"], d.get("speed"),
                       d.get("gate_spec"), None if counts is None else dict(counts),
                       None if E is None else np.asarray(E, dtype=np.float64), en,
                       {k: v for k, v in d.items() if k not in _ARC_FIELDS})
        except (KeyError, TypeError, ValueError, AttributeError):
            raise ModelError("the model's arc-length state is incomplete; re-create it with tracelab run --along arc") from None


@dataclass
class TrafficModel:
    """Per-cluster Gaussian models over the grid. Shapes: K clusters, D dims, N grid points,
    T threshold distributions."""

    grid: Grid
    dims: tuple[str, ...]
    mean: np.ndarray  # (K, D, N)
    cov: np.ndarray  # (K, D, N, N), regularised
    chol: np.ndarray  # (K, D, N, N), lower Cholesky factors of cov
    counts: np.ndarray  # (K,) training tracks per cluster
    groups: np.ndarray  # (K,) approach group of each cluster
    defaults: np.ndarray  # (K,) bool, the default (straightest) cluster of its group
    thr_pairs: np.ndarray  # (T, 2) (default cluster, other cluster)
    thr_mean: np.ndarray  # (T, D, N)
    thr_cov: np.ndarray  # (T, D, N, N)
    thr_chol: np.ndarray  # (T, D, N, N)
    hyper_theta: np.ndarray  # (2,) online reconstruction hyperparameters for x, y
    hyper_sigma2: np.ndarray  # (2,)
    names: list[str] = field(default_factory=list)
    classify_dims: tuple[str, ...] = ("x", "y")
    params: dict = field(default_factory=dict)
    online_p0: np.ndarray = field(default_factory=lambda: np.full((2, 2), np.nan))  # (2 axes, [pos, vel]) prior variances
    arc: ArcState | None = None  # the fitted arc-length alignment (along="arc")

    @property
    def k(self) -> int:
        return int(self.mean.shape[0])

    @property
    def along(self) -> str:
        return self.grid.along

    def dim_index(self, names=None) -> np.ndarray:
        names = self.classify_dims if names is None else names
        return np.array([self.dims.index(n) for n in names])

    def own_spread_weights(self) -> np.ndarray:
        """(K,) weight of each cluster's own covariance against the pooled prior it was
        shrunk towards (:func:`shrink_to_pooled`; all 1 for a model built without)."""
        prior = float((self.params or {}).get("prior_tracks") or 0.0)
        return shrink_weights(np.maximum(np.asarray(self.counts) - 1, 0), prior, self.grid.n)

    def sd(self) -> np.ndarray:
        """Standard deviation per cluster, dim and grid point (K, D, N)."""
        return np.sqrt(np.einsum("kdnn->kdn", self.cov))

    # ------------------------------------------------------------------ persistence
    def meta_params(self) -> dict:
        """``params`` as stored in the file: the method parameters plus the arc state."""
        return {**self.params, "arc": self.arc.to_dict()} if self.arc is not None else dict(self.params)

    def to_npz_bytes(self) -> bytes:
        """The model file's content (a ``.npz`` of plain arrays and the JSON ``meta``)."""
        meta = {
            "schema": MODEL_SCHEMA,
            "version": MODEL_VERSION,
            "along": self.grid.along,
            "dims": list(self.dims),
            "classify_dims": list(self.classify_dims),
            "names": list(self.names),
            "params": self.meta_params(),
        }
        arrays = dict(
            grid=self.grid.values, mean=self.mean, cov=self.cov, chol=self.chol, counts=self.counts,
            groups=self.groups, defaults=self.defaults, thr_pairs=self.thr_pairs, thr_mean=self.thr_mean,
            thr_cov=self.thr_cov, thr_chol=self.thr_chol, hyper_theta=self.hyper_theta,
            hyper_sigma2=self.hyper_sigma2, online_p0=self.online_p0, meta=np.array(json.dumps(meta, sort_keys=True)),
        )
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        return buf.getvalue()

    def save(self, path) -> Path:
        """Convenience: write :meth:`to_npz_bytes` to ``path`` (via a temporary file)."""
        path = Path(path)
        # a temporary of a random name in the target's directory, created exclusively (never
        # through a planted link), then renamed over the target
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.tmp-", dir=path.parent)
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(self.to_npz_bytes())
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return path

    @classmethod
    def load(cls, path) -> "TrafficModel":
        return load_model(path)


def load_model(path, data: bytes | None = None) -> TrafficModel:
    """The model of file ``path`` (or of its content ``data``, read and verified by the
    caller), validated by :func:`tracelab.method.modelfile.read_model_file`: a damaged or
    inconsistent file raises :class:`ModelError` naming it and what is wrong."""
    path = Path(path)
    a, meta = read_model_file(path, MODEL_SCHEMA, MODEL_VERSION, data)
    params = dict(meta["params"])
    arc = params.pop("arc", None)
    return TrafficModel(
        grid=Grid(meta["along"], a["grid"]), dims=tuple(meta["dims"]), mean=a["mean"], cov=a["cov"], chol=a["chol"],
        counts=a["counts"], groups=a["groups"], defaults=a["defaults"].astype(bool), thr_pairs=a["thr_pairs"],
        thr_mean=a["thr_mean"], thr_cov=a["thr_cov"], thr_chol=a["thr_chol"], hyper_theta=a["hyper_theta"],
        hyper_sigma2=a["hyper_sigma2"], names=list(meta["names"]), classify_dims=tuple(meta["classify_dims"]),
        params=params, online_p0=a["online_p0"], arc=None if arc is None else _arc_state(arc, path),
    )


def _arc_state(d: dict, path: Path) -> ArcState:
    try:
        return ArcState.from_dict(d)
    except ModelError as e:
        raise ModelError(f"{path}: {e}") from None


def _turning(mean_xy: np.ndarray) -> np.ndarray:
    """Absolute heading change between the first and last tenth of each mean path (K,)."""
    n = mean_xy.shape[-1]
    q = max(1, n // 10)
    h0 = mean_xy[:, :, q] - mean_xy[:, :, 0]
    h1 = mean_xy[:, :, -1] - mean_xy[:, :, -1 - q]
    a0 = np.arctan2(h0[:, 1], h0[:, 0])
    a1 = np.arctan2(h1[:, 1], h1[:, 0])
    return np.abs(np.angle(np.exp(1j * (a1 - a0))))


def _groups_by_start(start: np.ndarray, radius: float) -> np.ndarray:
    """Connected components of clusters whose start points lie within ``radius``."""
    k = start.shape[0]
    d = np.linalg.norm(start[:, None] - start[None], axis=-1)
    adj = d <= radius
    group = -np.ones(k, dtype=np.int64)
    g = 0
    for i in range(k):
        if group[i] >= 0:
            continue
        stack = [i]
        group[i] = g
        while stack:
            j = stack.pop()
            for n in np.flatnonzero(adj[j] & (group < 0)):
                group[n] = g
                stack.append(n)
        g += 1
    return group


def shrink_to_pooled(cov: np.ndarray, counts: np.ndarray, prior_tracks: float, spatial: list[int]) -> np.ndarray:
    """Movement covariances (K, D, N, N) from ``counts`` members each, shrunk towards the
    pooled covariance of all movements: ``S_c' = ((n_c - 1) S_c + nu_c S_0) / (n_c - 1 + nu_c)``
    (the mean of an inverse-Wishart posterior with prior scale S_0; docs/method.md §22) with
    the prior's weight ``nu_c = prior_tracks * max(0, 1 - (n_c - 1) / N)`` in tracks: the
    sample covariance of n members has rank n - 1, so the prior completes what the members
    cannot span on N grid points and fades out as they reach full rank (a movement of N + 1
    or more tracks keeps its own covariance). S_0 pools the within-movement
    scatter of every movement; over the ``spatial`` dims (x, y) it is isotropic (the mean of
    the x and y scatter, one shape for both: movements head every way, so a movement's
    across-path spread lies in x for one and in y for another). A movement resting on a
    few tracks is then no narrower than the data of the scene supports; one resting on
    hundreds keeps its own spread."""
    cov = np.asarray(cov, dtype=np.float64)
    if prior_tracks <= 0:
        return cov
    dof = np.maximum(np.asarray(counts, dtype=np.float64) - 1.0, 0.0)
    pooled = np.einsum("k,kdnm->dnm", dof, cov) / max(dof.sum(), 1.0)
    if len(spatial) > 1:
        pooled[spatial] = pooled[spatial].mean(axis=0)
    w = shrink_weights(dof, prior_tracks, cov.shape[-1])[:, None, None, None]
    return w * cov + (1.0 - w) * pooled[None]


def shrink_weights(dof: np.ndarray, prior_tracks: float, n_points: int) -> np.ndarray:
    """Weight of each movement's own covariance (:func:`shrink_to_pooled`) from its degrees
    of freedom ``dof`` = members - 1 on ``n_points`` grid points."""
    dof = np.asarray(dof, dtype=np.float64)
    nu = float(prior_tracks) * np.maximum(0.0, 1.0 - dof / max(int(n_points), 1))
    return np.where(dof + nu > 0, dof / np.maximum(dof + nu, 1e-300), 1.0)


def _chol(S: np.ndarray, what: str) -> np.ndarray:
    try:
        return np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        raise ModelError(f"covariance of {what} is not positive definite even after regularisation") from None


def fit_model(
    values: np.ndarray,
    labels: np.ndarray,
    grid: Grid,
    dims: tuple[str, ...] = ("x", "y"),
    *,
    noise_var: np.ndarray | None = None,
    jitter: float = 1e-6,
    hyper_theta=None,
    hyper_sigma2=None,
    group_radius: float | None = None,
    default_cluster: int | None = None,
    classify_dims: tuple[str, ...] = ("x", "y"),
    names: list[str] | None = None,
    min_members: int = 2,
    extra_cov: np.ndarray | None = None,
    online_p0: np.ndarray | None = None,
    prior_tracks: float = 0.0,
) -> TrafficModel:
    """Build the traffic model from reconstructed trajectories.

    ``values`` (B, D, N): reconstructed posterior means on ``grid``; ``labels`` (B,) cluster
    ids 0..K-1; ``noise_var`` (B, D, N) posterior variances (their median per dim and grid
    point is the regulariser, see module docstring; None: jitter only). ``hyper_*``: the
    online reconstruction hyperparameters for x and y (median of the training fits).
    ``default_cluster`` forces a single group with that default (the paper's set-up).
    ``extra_cov`` (D, N, N): a covariance added to every cluster's (the online
    reconstruction error, see :meth:`tracelab.method.align.base.Alignment.online_error`); ``online_p0``: the
    online reconstruction prior stored with the model. ``prior_tracks`` > 0: every movement's
    covariance is shrunk towards the pooled one with that weight in tracks (:func:`shrink_to_pooled`).
    """
    values = np.asarray(values, dtype=np.float64)
    labels = np.asarray(labels)
    if values.ndim != 3 or values.shape[2] != grid.n or values.shape[1] != len(dims):
        raise UsageError(f"values must be (tracks, {len(dims)}, {grid.n}), got {values.shape}")
    if labels.shape != (values.shape[0],):
        raise UsageError("one label per trajectory is needed")
    k = int(labels.max()) + 1 if labels.size else 0
    counts = np.bincount(labels, minlength=k)
    if k == 0 or np.any(counts < min_members):
        bad = np.flatnonzero(counts < min_members).tolist()
        raise ModelError(f"clusters {bad} have fewer than {min_members} tracks: use fewer clusters or more data")
    # mean (K, D, N) and covariance (K, D, N, N) per cluster, block by block of the training
    # order (modelstats.BLOCK), as a distributed run merges them
    mom = blocked_moments(values, labels, k)
    mean, cov = mom.mean, mom.cov()
    noise_median = None if noise_var is None else np.median(np.asarray(noise_var, dtype=np.float64), axis=0)
    return model_from_moments(
        mean, cov, counts, grid, dims, noise_median=noise_median, jitter=jitter, hyper_theta=hyper_theta,
        hyper_sigma2=hyper_sigma2, group_radius=group_radius, default_cluster=default_cluster,
        classify_dims=classify_dims, names=names, extra_cov=extra_cov, online_p0=online_p0, prior_tracks=prior_tracks,
    )


def model_from_moments(
    mean: np.ndarray,
    cov: np.ndarray,
    counts: np.ndarray,
    grid: Grid,
    dims: tuple[str, ...] = ("x", "y"),
    *,
    noise_median: np.ndarray | None = None,
    jitter: float = 1e-6,
    hyper_theta=None,
    hyper_sigma2=None,
    group_radius: float | None = None,
    default_cluster: int | None = None,
    classify_dims: tuple[str, ...] = ("x", "y"),
    names: list[str] | None = None,
    extra_cov: np.ndarray | None = None,
    online_p0: np.ndarray | None = None,
    prior_tracks: float = 0.0,
) -> TrafficModel:
    """The traffic model from each cluster's ``mean`` (K, D, N), unbiased covariance ``cov``
    (K, D, N, N) and member ``counts`` (K,): the regularisation, groups, defaults and
    threshold distributions of :func:`fit_model` (which computes the moments from the
    trajectories and calls this; a distributed run merges them from partitions,
    :mod:`tracelab.method.modelstats`). ``noise_median`` (D, N): the median posterior
    variance of the training fits (:func:`fit_model`'s ``noise_var`` reduced); ``prior_tracks``:
    see :func:`fit_model`."""
    k, D, N = mean.shape
    if prior_tracks > 0:
        cov = shrink_to_pooled(cov, counts, prior_tracks, [dims.index(d) for d in ("x", "y") if d in dims])
    # the spread of the movement itself (made positive definite by the jitter), and the
    # observation term: what a classified track's reconstruction adds to it
    eye = np.eye(N)
    cov = cov + (jitter * np.einsum("kdnn->kd", cov) / N)[..., None, None] * eye
    obs = np.zeros((D, N, N))
    if noise_median is not None:
        obs = obs + np.einsum("dn,nm->dnm", np.asarray(noise_median, dtype=np.float64), eye)
    if extra_cov is not None:
        obs = obs + np.asarray(extra_cov, dtype=np.float64)
    movement_cov = cov
    cov = movement_cov + obs[None]
    cov = cov + (jitter * np.einsum("kdnn->kd", cov) / N)[..., None, None] * eye
    chol = _chol(cov, "a cluster")

    # approach groups and default clusters
    ix, iy = dims.index("x"), dims.index("y")
    mean_xy = mean[:, [ix, iy], :]
    start = mean_xy[:, :, 0]
    path_len = np.sum(np.linalg.norm(np.diff(mean_xy, axis=-1), axis=1), axis=-1)
    if default_cluster is not None:
        if not 0 <= default_cluster < k:
            raise UsageError(f"default cluster {default_cluster} is not one of 0..{k - 1}")
        groups = np.zeros(k, dtype=np.int64)
    else:
        radius = 0.25 * float(np.median(path_len)) if group_radius is None else float(group_radius)
        groups = _groups_by_start(start, radius)
    turn = _turning(mean_xy)
    defaults = np.zeros(k, dtype=bool)
    pairs = []
    for g in np.unique(groups):
        members = np.flatnonzero(groups == g)
        if members.size < 2:
            continue
        if default_cluster is not None:
            ds = [int(default_cluster)]
        else:
            # the straightest movement, and every other as straight (the same movement in
            # another lane): co-defaults (docs/method.md §23)
            tmin = float(np.min(turn[members]))
            ds = [int(j) for j in members if turn[j] <= tmin + CO_DEFAULT_TURN]
        defaults[ds] = True
        pairs.extend((d, int(j)) for d in ds for j in members if j not in ds)
    T = len(pairs)
    thr_mean = np.empty((T, D, N))
    thr_cov = np.empty((T, D, N, N))
    for i, (a, b) in enumerate(pairs):
        # the barycenter of the two movements, then the same observation term as the clusters
        m, S = barycenter2(mean[a], movement_cov[a], mean[b], movement_cov[b])
        thr_mean[i], thr_cov[i] = m, S + obs
    thr_cov = thr_cov + (jitter * np.einsum("tdnn->td", thr_cov) / N)[..., None, None] * eye if T else thr_cov
    thr_chol = _chol(thr_cov, "a threshold distribution") if T else thr_cov.copy()
    return TrafficModel(
        grid=grid, dims=tuple(dims), mean=mean, cov=cov, chol=chol, counts=counts, groups=groups,
        defaults=defaults, thr_pairs=np.asarray(pairs, dtype=np.int64).reshape(T, 2), thr_mean=thr_mean,
        thr_cov=thr_cov, thr_chol=thr_chol,
        hyper_theta=np.asarray(hyper_theta if hyper_theta is not None else [np.nan, np.nan], dtype=np.float64),
        hyper_sigma2=np.asarray(hyper_sigma2 if hyper_sigma2 is not None else [np.nan, np.nan], dtype=np.float64),
        names=list(names) if names is not None else [f"c{c}" for c in range(k)],
        classify_dims=tuple(classify_dims),
        online_p0=np.asarray(online_p0 if online_p0 is not None else np.full((2, 2), np.nan), dtype=np.float64),
        params={"jitter": jitter,
                "regulariser": ("online reconstruction error covariance" if extra_cov is not None else
                                "median posterior variance" if noise_median is not None else "jitter only"),
                "group_radius": None if group_radius is None else float(group_radius),
                "prior_tracks": float(prior_tracks),
                "default_cluster": default_cluster},
    )

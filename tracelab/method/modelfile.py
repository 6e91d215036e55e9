"""Reading and validating a model file (``model.npz``) before anything uses it.

:func:`read_model_file` opens the ``.npz`` (never with pickle) and checks everything a
reader relies on, so that a damaged or crafted file is refused with one line (a
:class:`~tracelab.errors.ModelError`: the CLI prints it and exits 2) naming the file and what is
wrong, instead of a traceback later or silently wrong decisions:

* the metadata: present, JSON, an object with the schema and version this tracelab reads, the
  keys ``along`` (a known grid), ``dims`` and ``classify_dims`` (non-empty, distinct names,
  x and y among them, classified dims among the dims), ``names`` (one non-empty string per
  cluster) and ``params`` (an object);
* every array present, numeric, of the shape the others imply (K clusters, D dims, N grid
  points, T threshold distributions): ``mean`` (K, D, N), ``cov``/``chol`` (K, D, N, N),
  ``counts``/``groups``/``defaults`` (K,), ``thr_pairs`` (T, 2) naming clusters 0..K-1,
  ``thr_mean`` (T, D, N), ``thr_cov``/``thr_chol`` (T, D, N, N), ``hyper_theta`` and
  ``hyper_sigma2`` (2,), ``online_p0`` (2, 2), ``grid`` (N,) increasing;
* values: finite (``hyper_*`` and ``online_p0`` may be NaN, meaning "not measured", never
  infinite); Cholesky factors lower triangular with a positive diagonal and equal to the
  factor of their covariance (``L L^T = cov`` to 1e-6 relative), cluster counts positive;
* along arc, an arc-length state in ``params["arc"]`` (checked by :class:`~tracelab.method.model.ArcState`).
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np

from tracelab.errors import ModelError

__all__ = ["read_model_file", "ARRAYS", "META_KEYS"]

ARRAYS = ("grid", "mean", "cov", "chol", "counts", "groups", "defaults", "thr_pairs", "thr_mean", "thr_cov", "thr_chol",
          "hyper_theta", "hyper_sigma2", "online_p0")
META_KEYS = ("along", "dims", "classify_dims", "names", "params")
_ALONG = ("time", "arc")
_HINT = "re-create it with tracelab run"


class _Bad(Exception):
    """What is wrong (the message), raised inside the checks."""


def read_model_file(path, schema: str, version: int, data: bytes | None = None) -> tuple[dict, dict]:
    """``(arrays, meta)`` of the model file ``path`` (or of its content ``data``), validated
    (module docstring); :class:`ModelError` ``"PATH: what is wrong; re-create it ..."``
    otherwise."""
    path = Path(path)
    if data is None and not path.is_file():
        raise ModelError(f"model file not found: {path}")
    try:
        with np.load(io.BytesIO(data) if data is not None else path, allow_pickle=False) as z:
            a = {k: z[k] for k in z.files}
    except Exception as e:  # zip/format errors, object arrays (pickle refused)
        raise ModelError(f"{path} is not a tracelab model file ({type(e).__name__}); {_HINT}") from None
    try:
        meta = _meta(a, schema, version)
        _arrays(a, meta)
    except _Bad as e:
        raise ModelError(f"{path}: {e}; {_HINT}") from None
    return a, meta


def _meta(a: dict, schema: str, version: int) -> dict:
    if "meta" not in a:
        raise _Bad("not a tracelab model file (no metadata)")
    m = a["meta"]
    if m.dtype.kind != "U" or m.ndim != 0:
        raise _Bad(f"the metadata is not a string (dtype {m.dtype}, shape {m.shape})")
    try:
        meta = json.loads(str(m))
    except ValueError as e:
        raise _Bad(f"the metadata is not JSON ({e.msg} at character {e.pos})") from None
    if not isinstance(meta, dict):
        raise _Bad(f"the metadata is a JSON {type(meta).__name__}, not an object")
    if meta.get("schema") != schema:
        raise _Bad(f"not a tracelab model file (schema {meta.get('schema')!r})")
    if meta.get("version") != version:
        raise _Bad(f"model version {meta.get('version')!r}, this tracelab reads {version}")
    missing = [k for k in META_KEYS if k not in meta]
    if missing:
        raise _Bad(f"the metadata has no {', '.join(map(repr, missing))}")
    if meta["along"] not in _ALONG:
        raise _Bad(f"along is {meta['along']!r}, not one of {', '.join(_ALONG)}")
    for key in ("dims", "classify_dims"):
        v = meta[key]
        if not isinstance(v, list) or not v or not all(isinstance(x, str) and x for x in v) or len(set(v)) != len(v):
            raise _Bad(f"{key} is {v!r}, not a list of distinct non-empty names")
    if not {"x", "y"} <= set(meta["dims"]):
        raise _Bad(f"dims {meta['dims']!r} lack x and y")
    if not set(meta["classify_dims"]) <= set(meta["dims"]):
        raise _Bad(f"classify_dims {meta['classify_dims']!r} are not among the dims {meta['dims']!r}")
    names = meta["names"]
    if not isinstance(names, list) or not all(isinstance(x, str) and x.strip() for x in names):
        raise _Bad(f"names is {names!r}, not a list of non-empty strings")
    if not isinstance(meta["params"], dict):
        raise _Bad(f"params is a JSON {type(meta['params']).__name__}, not an object")
    if meta["along"] == "arc" and not isinstance(meta["params"].get("arc"), dict):
        raise _Bad("an arc-length model without its arc-length state (params.arc)")
    return meta


def _shape(a: dict, name: str, shape: tuple, kinds: str = "fiub") -> np.ndarray:
    v = a[name]
    if v.dtype.kind not in kinds:
        raise _Bad(f"array {name!r} has dtype {v.dtype}, not numeric")
    if v.shape != shape:
        raise _Bad(f"array {name!r} has shape {v.shape}, expected {shape}")
    return v


def _finite(a: dict, name: str, nan_ok: bool = False) -> None:
    v = a[name].astype(np.float64, copy=False)
    bad = np.isinf(v) if nan_ok else ~np.isfinite(v)
    if bad.any():
        raise _Bad(f"array {name!r} has {int(bad.sum())} non-finite values" + (" (infinite)" if nan_ok else ""))


def _arrays(a: dict, meta: dict) -> None:
    missing = [k for k in ARRAYS if k not in a]
    if missing:
        raise _Bad(f"no array {', '.join(map(repr, missing))}")
    mean = a["mean"]
    if mean.ndim != 3:
        raise _Bad(f"array 'mean' has shape {mean.shape}, expected (clusters, dims, grid points)")
    K, D, N = mean.shape
    if K < 1 or N < 2:
        raise _Bad(f"array 'mean' has shape {mean.shape}: no cluster or fewer than 2 grid points")
    if D != len(meta["dims"]):
        raise _Bad(f"array 'mean' has {D} dims, the metadata names {len(meta['dims'])} ({meta['dims']})")
    if len(meta["names"]) != K:
        raise _Bad(f"{len(meta['names'])} cluster names for {K} clusters")
    grid = _shape(a, "grid", (N,), "fiu")
    _finite(a, "grid")
    if N > 1 and not np.all(np.diff(grid.astype(np.float64)) > 0):
        raise _Bad("the grid is not increasing")
    tp = a["thr_pairs"]
    if tp.ndim != 2 or tp.shape[1:] != (2,) or tp.dtype.kind not in "iu":
        raise _Bad(f"array 'thr_pairs' has shape {tp.shape} and dtype {tp.dtype}, expected (T, 2) integers")
    T = tp.shape[0]
    if T and (tp.min() < 0 or tp.max() >= K):
        raise _Bad(f"array 'thr_pairs' names clusters outside 0..{K - 1}")
    for name, shape in (("mean", (K, D, N)), ("cov", (K, D, N, N)), ("chol", (K, D, N, N)), ("thr_mean", (T, D, N)),
                        ("thr_cov", (T, D, N, N)), ("thr_chol", (T, D, N, N))):
        _shape(a, name, shape, "fiu")
        _finite(a, name)
    for name, shape in (("counts", (K,)), ("groups", (K,))):
        _shape(a, name, shape, "iu")
    _shape(a, "defaults", (K,), "biu")
    if np.any(a["counts"] < 1):
        raise _Bad("a cluster has no training tracks (counts < 1)")
    for name, shape in (("hyper_theta", (2,)), ("hyper_sigma2", (2,)), ("online_p0", (2, 2))):
        _shape(a, name, shape, "fiu")
        _finite(a, name, nan_ok=True)
    for L, S, what in (("chol", "cov", "cluster"), ("thr_chol", "thr_cov", "threshold distribution")):
        _cholesky(a[L].astype(np.float64, copy=False), a[S].astype(np.float64, copy=False), L, S)


def _cholesky(L: np.ndarray, S: np.ndarray, lname: str, sname: str) -> None:
    if L.size == 0:
        return
    if np.any(np.triu(L, 1) != 0):
        raise _Bad(f"array {lname!r} is not lower triangular")
    if not np.all(np.diagonal(L, axis1=-2, axis2=-1) > 0):
        raise _Bad(f"array {lname!r} has a diagonal entry <= 0 (not a Cholesky factor)")
    scale = np.max(np.abs(S), axis=(-2, -1), keepdims=True)
    err = np.abs(L @ np.swapaxes(L, -1, -2) - S)
    if np.any(err > 1e-6 * np.maximum(scale, 1e-300)):
        raise _Bad(f"array {lname!r} is not the Cholesky factor of {sname!r}")

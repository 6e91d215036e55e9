"""A malformed model file is refused on load with one line naming the file and what is wrong,
exit 2, never a traceback and never silently used (issue 14): ``tracelab classify --model``,
``tracelab view MODEL.npz`` and :func:`tracelab.method.model.load_model` alike."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest

from tracelab.data.grid import Grid
from tracelab.errors import ModelError
from tracelab.method.model import fit_model, load_model


@pytest.fixture(scope="module")
def arrays():
    rng = np.random.default_rng(0)
    grid = Grid.time(1.0, 10.0)
    n = grid.n
    base = np.stack([np.linspace(0, 10, n), np.linspace(0, 1, n)])
    vals = np.concatenate([base + rng.normal(0, 0.1, (20, 2, n)), base[::-1] + rng.normal(0, 0.1, (20, 2, n))])
    m = fit_model(vals, np.repeat([0, 1], 20), grid)
    with np.load(io.BytesIO(m.to_npz_bytes()), allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _meta(a, **change):
    meta = json.loads(str(a["meta"]))
    for k, v in change.items():
        if v is None:
            meta.pop(k)
        else:
            meta[k] = v
    return np.array(json.dumps(meta))


def _cases(a):
    K, D, N = a["mean"].shape
    chol_T = a["chol"].copy()
    chol_T[0, 0] = chol_T[0, 0].T  # upper instead of lower
    chol_other = a["chol"].copy()
    chol_other[1, 1] *= 1.5  # a factor, but not of its covariance
    nan_mean = a["mean"].copy()
    nan_mean[0, 0, 3] = np.nan
    inf_cov = a["cov"].copy()
    inf_cov[1, 0, 2, 2] = np.inf
    return {
        "meta not JSON": ({"meta": np.array("{not json")}, "the metadata is not JSON"),
        "meta not an object": ({"meta": np.array("[1, 2]")}, "not an object"),
        "missing key": ({"meta": _meta(a, names=None)}, "the metadata has no 'names'"),
        "empty names": ({"meta": _meta(a, names=["c0", ""])}, "not a list of non-empty strings"),
        "no names": ({"meta": _meta(a, names=[])}, "0 cluster names for 2 clusters"),
        "wrong schema": ({"meta": _meta(a, schema="other.thing")}, "schema 'other.thing'"),
        "wrong version": ({"meta": _meta(a, version=99)}, "model version 99"),
        "unknown along": ({"meta": _meta(a, along="sideways")}, "along is 'sideways'"),
        "missing array": ({"chol": None}, "no array 'chol'"),
        "cholesky of the wrong shape": ({"chol": a["chol"][:, :, :-1, :-1]},
                                        rf"array 'chol' has shape \({K}, {D}, {N - 1}, {N - 1}\), expected"),
        "cov of the wrong shape": ({"cov": a["cov"][:1]}, "array 'cov' has shape"),
        "mean not 3-D": ({"mean": a["mean"][0]}, "array 'mean' has shape"),
        "cholesky not lower triangular": ({"chol": chol_T}, "not lower triangular"),
        "cholesky of another covariance": ({"chol": chol_other}, "is not the Cholesky factor of 'cov'"),
        "NaN mean": ({"mean": nan_mean}, "array 'mean' has 1 non-finite values"),
        "infinite cov": ({"cov": inf_cov}, "array 'cov' has 1 non-finite values"),
        "string array": ({"counts": np.array(["a", "b"])}, "array 'counts' has dtype <U1, not numeric"),
        "pairs out of range": ({"thr_pairs": np.array([[0, 7]])}, "array 'thr_pairs'"),
    }


CASES = ["meta not JSON", "meta not an object", "missing key", "empty names", "no names", "wrong schema",
         "wrong version", "unknown along", "missing array", "cholesky of the wrong shape", "cov of the wrong shape",
         "mean not 3-D", "cholesky not lower triangular", "cholesky of another covariance", "NaN mean", "infinite cov",
         "string array", "pairs out of range"]


def _write(path, a, change):
    b = dict(a)
    for k, v in change.items():
        if v is None:
            b.pop(k)
        else:
            b[k] = v
    with open(path, "wb") as f:
        np.savez(f, **b)


def test_the_unaltered_file_loads(arrays, tmp_path):
    _write(tmp_path / "m.npz", arrays, {})
    assert load_model(tmp_path / "m.npz").k == 2


@pytest.mark.parametrize("case", CASES)
def test_malformed_model_is_one_line_exit_2(arrays, tmp_path, capsys, case):
    from tracelab.cli.app import main

    change, why = _cases(arrays)[case]
    path = tmp_path / "model.npz"
    _write(path, arrays, change)
    with pytest.raises(ModelError, match=why) as e:
        load_model(path)
    assert str(e.value).startswith(f"{path}: ") and "\n" not in str(e.value)
    for args in (["classify", tmp_path / "log.csv", "--model", path, "--out", tmp_path / "o"], ["view", path]):
        rc = main([str(x) for x in args])
        err = capsys.readouterr().err
        assert rc == 2 and "Traceback" not in err, (args, err)
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"error: {path}: "), (args, err)
    assert not (tmp_path / "model.rrd").exists() and not (tmp_path / "o").exists()

"""Behaviour unchanged (issue 10, "Must hold"): the reference runs reproduce the digests in
tests/golden/, made from the artifacts of the code *before* the package was reshaped
(/work/golden, base commit 7f79243; regenerate only deliberately with scripts/golden.py).

Compared: every Parquet table of the two sessions of ``tracelab run
sample_logs/intersection.mcap --along arc|time`` (columns, types, row count, schema metadata,
values), ``model.npz`` (every array and the meta), report.json, ingest.json, preprocess.json
(timings and environment keys aside), ``tracelab evaluate --approaches 1 --seed 0 --json``
(minus ``timings_s``/``simulation_s``), and the two replays of ``tracelab classify
sample_logs/small.mcap --model SESSION --out DIR``.

Ints, strings, bools, shapes, NaN positions must be identical. Floats must agree within a
relative 1e-9 (absolute 1e-12 near zero), not bit for bit: later speed work may reorder float
operations (blocked sums, vectorised passes), which changes the last bits but not the results.
See tests/goldens.py for how a column is compared from its digest.
"""

from __future__ import annotations

import copy

import pytest

from tests import goldens
from tests.conftest import ROOT


@pytest.fixture(scope="module")
def produced(tmp_path_factory):
    return goldens.produce(ROOT, tmp_path_factory.mktemp("golden"))


@pytest.fixture(scope="module")
def reference():
    return goldens.load()


@pytest.mark.slow
@pytest.mark.parametrize("name", [r[0] for r in goldens.RUNS])
def test_output_matches_the_reference(name, produced, reference):
    diffs = goldens.compare_dirs(reference[name], produced[name])
    assert not diffs, f"{name}: {len(diffs)} difference(s) from tests/golden/{name}.json:\n  " + "\n  ".join(diffs[:60])


def _first_float_column(ref):
    for art, d in ref.items():
        if d["kind"] == "parquet":
            for col, a in d["data"].items():
                if a["dtype"][1] == "f" and a["abs_sum"] > 0:
                    return art, col
    raise AssertionError("no float column")


def test_comparison_tolerates_1e_10_and_catches_1e_7(reference):
    """The comparison itself: a relative change of 1e-10 everywhere passes, 1e-7 fails and the
    message names the column; a changed int/string fails exactly."""
    ref = reference["sess_time"]
    art, col = _first_float_column(ref)

    def scaled(f):
        new = copy.deepcopy(ref)
        a = new[art]["data"][col]
        a["sha256"] = "changed"
        for key in ("proj", "sum"):
            a[key] = [v * f for v in a[key]] if isinstance(a[key], list) else a[key] * f
        a["samples"] = {i: (None if v is None else v * f) for i, v in a["samples"].items()}
        return new

    assert goldens.compare_dirs(ref, scaled(1 + 1e-10)) == []
    diffs = goldens.compare_dirs(ref, scaled(1 + 1e-7))
    assert len(diffs) == 1 and diffs[0].startswith(f"{art}:{col}: floats differ"), diffs

    new = copy.deepcopy(ref)
    new["clusters.parquet"]["data"]["cluster"]["sha256"] = "changed"
    assert [d.split(":")[:2] for d in goldens.compare_dirs(ref, new)] == [["clusters.parquet", "cluster"]]
    new = copy.deepcopy(ref)
    new["report.json"]["value"]["k"] = 4
    assert goldens.compare_dirs(ref, new) == ["report.json/k: 4 != 3"]

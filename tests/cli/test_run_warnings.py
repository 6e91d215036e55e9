"""``tracelab run`` shows the importers' warnings (issue 14, deliverable 6): one line per kind
with its count, once per run, also when the ingest stage is cached; ``ingest.json`` keeps them."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd

from tracelab.pipeline.steps import ingest_warnings
from tracelab.synth.simulate import simulate


def _main(args, capsys):
    from tracelab.cli.app import main

    rc = main([str(a) for a in args])
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_run_prints_importer_warnings_with_counts_once(tmp_path, capsys):
    sim = simulate(n_tracks=60, seed=3)
    d = sim.detections
    df = pd.DataFrame({"t": d.t, "track_id": d.track_id.astype(str), "x": d.x, "y": d.y})
    df.loc[[5, 50, 500], "x"] = np.nan  # three non-finite positions, dropped with nonfinite=drop
    df = pd.concat([df, df.iloc[[10, 11]]]).sort_values(["track_id", "t"], kind="stable")  # two repeated rows
    log = tmp_path / "log.csv"
    df.to_csv(log, index=False)
    args = ["run", log, "--session", tmp_path / "S", "--k", "3", "--along", "time", "--ingest-option", "nonfinite=drop"]
    for _ in range(2):  # ran, then cached: the same warnings each time
        rc, out, err = _main(args, capsys)
        assert rc == 0, err
        lines = [ln for ln in err.splitlines() if "ingest:" in ln]
        assert sum("3 detections dropped (nonfinite_position)" in ln for ln in lines) == 1, err
        assert sum("2 rows repeated exactly (kept)" in ln for ln in lines) == 1, err
        assert len(lines) == len(set(lines))
    summ = json.loads((tmp_path / "S" / "ingest.json").read_text())["inputs"][0]["summary"]
    assert summ["rows_dropped"] == {"nonfinite_position": 3} and summ["duplicate_rows"] == 2


def test_warnings_are_aggregated_over_inputs():
    ing = {"inputs": [
        {"summary": {"skipped": {"crc": 2}, "rows_dropped": {}, "warnings": ["w1", "w2"], "non_monotonic_times": 0}},
        {"summary": {"skipped": {"crc": 3, "decode": 1}, "warnings": ["w1"], "non_monotonic_times": 4}},
        {"summary": {}},
    ]}
    assert ingest_warnings(ing) == [
        "5 messages skipped (crc) in 2 of 3 inputs", "1 messages skipped (decode) in 1 of 3 inputs",
        "4 times going backwards within a track in 1 of 3 inputs", "w1 (2 inputs)", "w2"]
    assert ingest_warnings({"inputs": []}) == []

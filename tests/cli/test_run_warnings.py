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


def test_the_summary_says_how_many_training_tracks_were_not_modelled(tmp_path, capsys):
    """A vehicle that never crosses the arc gate is not reconstructed: the summary's "used"
    row counts what was modelled and classified, and a "not modelled" row says what the
    reconstruction left out (the stage counts and the warnings were the only place)."""
    from tracelab.data.detections import Detections
    from tracelab.ingest.tableio import write_detections

    det = simulate(n_tracks=80, seed=5).detections
    far = []
    for j in range(3):
        one = det.track_id == det.track_id[j * 40]
        far.append(Detections.from_arrays(det.t[one], np.full(int(one.sum()), f"far-{j}"), det.x[one] + 5000.0, det.y[one]))
    log = tmp_path / "log.parquet"
    write_detections(log, Detections.concat([det, *far]))
    rc, out, err = _main(["run", log, "--session", tmp_path / "S", "--k", "3", "--along", "arc", "--holdout", "0",
                          "--no-predictions"], capsys)
    assert rc == 0, err  # three vehicles on a distant road used to size the gate: no track crossed it
    rows = {ln.split("│")[1].strip(): ln.split("│")[2].strip() for ln in out.splitlines() if ln.count("│") >= 3}
    rec = json.loads((tmp_path / "S" / "manifest.json").read_text())["stages"]["reconstruct"]["counts"]
    gone = {t["track_id"] for t in rec["dropped_tracks"]}
    assert {"far-0", "far-1", "far-2"} <= gone and len(gone) <= 5
    n = 83 - len(gone)
    assert rows["used"].startswith(f"{n}: {n} training tracks modelled, 0 test tracks classified"), out
    assert rows["not modelled"].startswith(f"{len(gone)} of 83 training tracks not"), out

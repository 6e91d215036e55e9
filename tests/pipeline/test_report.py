"""The one score function (tracelab.pipeline.report.score)."""

from __future__ import annotations

import numpy as np
import pytest

from tracelab.method.classify import Replay
from tracelab.pipeline.report import dropped_warnings, score


def _replay(rows):
    """A Replay from (track, t, decision, final) rows."""
    a = np.array(rows, dtype=np.float64)
    n = a.shape[0]
    return Replay(a[:, 0].astype(np.int64), a[:, 1], np.arange(n, dtype=np.int64), np.zeros((n, 2)), np.zeros((n, 0)),
                  a[:, 2].astype(np.int64), a[:, 3].astype(bool))


def test_score_counts_labelled_tracks_only():
    # training: clusters 0 -> "L" (2 of 3), 1 -> "R"; one unlabelled track ignored
    sc = score(np.array([0, 1, 1]), np.array(["L", "L", ""], dtype=object),
               np.array([0.5, np.inf, 2.0]),
               cluster_labels=np.array([0, 0, 0, 1, 1]), cluster_truth=np.array(["L", "L", "R", "R", ""], dtype=object))
    assert sc["cluster_to_movement"] == {0: "L", 1: "R"}
    assert sc["clustering"]["purity"] == pytest.approx(3 / 4)  # the unlabelled training track does not count
    assert sc["accuracy"] == pytest.approx(0.5)  # track 2 (unlabelled) does not count
    assert sc["truth"].tolist() == ["L", "L"] and sc["times"].tolist() == [0.5, np.inf]
    assert sc["by_movement"]["L"]["n"] == 2 and sc["by_movement"]["L"]["never"] == 1


def test_score_from_a_replay_and_without_labels():
    # track 0 settles on cluster 0 ("L") at t=0.2; track 1 ends wrong
    rp = _replay([(0, 0.1, 1, 0), (0, 0.2, 0, 0), (0, 0.3, 0, 1), (1, 0.1, 0, 0), (1, 0.2, 0, 1)])
    sc = score(rp.final_decisions(2), np.array(["L", "R"], dtype=object), replay=rp, cmap={0: "L", 1: "R"})
    assert sc["clustering"] is None and sc["accuracy"] == pytest.approx(0.5)
    assert sc["times"].tolist() == [0.2, np.inf]
    none = score(np.array([0]), np.array([""], dtype=object), np.array([1.0]), cmap={0: "L"})
    assert none["accuracy"] is None and none["by_movement"] is None


def test_dropped_tracks_are_warned_one_line_per_reason():
    dropped = [("a.mcap", str(i), "never_crosses_gate") for i in range(7)] + [("b.mcap", "x", "too_little_motion_inside_gate"),
                                                                              ("a.mcap", "y", "too_little_motion_inside_gate")]
    lines = dropped_warnings(dropped)
    assert len(lines) == 2
    assert lines[0].startswith("7 tracks of 'a.mcap' not reconstructed: never_crosses_gate ('0', '1', '2', '3', '4', ...)")
    assert "--gate-radius" in lines[0] and lines[0].endswith("all listed in the manifest")
    assert lines[1].startswith("2 tracks not reconstructed: too_little_motion_inside_gate ('x' of 'b.mcap', 'y' of 'a.mcap')")
    assert dropped_warnings([("s", "1", "some_new_reason")]) == [
        "1 track of 's' not reconstructed: some_new_reason ('1'); all listed in the manifest"]
    assert dropped_warnings([]) == []

import numpy as np
import pytest

from tracelab.data.detections import Detections, homogenise, prepare, to_tracks, validate
from tracelab.errors import InputError


def _det(rows, source="log.mcap"):
    t, i, x, y = zip(*rows)
    return Detections.from_arrays(t, i, x, y, source)


def test_nan_rejected_naming_the_track():
    d = _det([(0, "a", 0, 0), (1, "a", 1, 0), (2, "b", np.nan, 0), (3, "b", 1, 1)])
    with pytest.raises(InputError, match="track 'b' of 'log.mcap'.*non-finite x"):
        validate(d)
    clean, rep = validate(d, nonfinite="drop", min_points=1)
    assert rep.counts["rows_nonfinite"] == 1 and len(clean) == 3


def test_sorted_merged_and_short_tracks_dropped_and_counted():
    d = _det([(2, "a", 2, 0), (0, "a", 0, 0), (1, "a", 1, 0), (1, "a", 3, 2), (0, "b", 0, 0), (1, "b", 0, 0)])
    clean, rep = validate(d)
    assert rep.counts["rows_duplicate_merged"] == 1
    assert rep.counts["rows_reordered"] > 0
    assert rep.counts["dropped_too_few_points"] == 1
    assert rep.dropped == [("log.mcap", "b", "too_few_points")]
    np.testing.assert_array_equal(clean.t, [0, 1, 2])
    np.testing.assert_allclose(clean.x, [0, 2, 2])  # duplicate at t=1 merged to the mean
    np.testing.assert_allclose(clean.y, [0, 1, 0])


def test_same_id_in_different_sources_are_different_tracks():
    a = _det([(0, "1", 0, 0), (1, "1", 1, 0), (2, "1", 2, 0)], source="a.bag")
    b = _det([(0, "1", 5, 5), (1, "1", 6, 5), (2, "1", 7, 5)], source="b.bag")
    tr = to_tracks(validate(Detections.concat([a, b]))[0])
    assert len(tr) == 2
    assert sorted(tr.source) == ["a.bag", "b.bag"]


def test_integer_ids_become_strings():
    d = Detections.from_arrays([0, 1], np.array([3, 4]), [0, 0], [0, 0])
    assert list(d.track_id) == ["3", "4"]
    d = Detections.from_arrays([0, 1], np.array([3.0, 4.0]), [0, 0], [0, 0])
    assert list(d.track_id) == ["3", "4"]


def test_homogenise_counts_every_reason():
    rows = []
    for tid, dur in [("short", 0.4), ("ok", 3.0), ("long", 5.0), ("ext", 2.0), ("huge", 100.0)]:
        for t in np.arange(0, dur + 1e-9, 0.05):
            rows.append((10.0 + t, tid, t, 0.0))
    tr = to_tracks(validate(_det(rows))[0])
    out, rep = homogenise(tr, horizon=3.0, min_duration=1.0, max_duration=50.0)
    assert rep.counts == {"dropped_too_short": 1, "dropped_too_long": 1, "truncated": 1, "extrapolated": 1}
    assert sorted(out.track_id) == ["ext", "long", "ok"]
    assert np.all(out.t[out.offsets[:-1]] == 0.0)  # start moved to 0
    assert out.t.max() <= 3.0 + 1e-9
    np.testing.assert_allclose(out.t0, 10.0)  # the shift back to the log clock is kept
    back = out.to_detections(absolute_time=True)
    assert back.t.min() == pytest.approx(10.0)


def test_padded_layout():
    rows = [(0, "a", 0, 1), (1, "a", 1, 1), (2, "a", 2, 1), (0, "b", 5, 5), (1, "b", 6, 5), (2, "b", 7, 5), (3, "b", 8, 5)]
    tr, rep = prepare(_det(rows), horizon=None, min_duration=0.0)
    t, x, y, mask = tr.padded()
    assert t.shape == (2, 4)
    np.testing.assert_array_equal(mask, [[1, 1, 1, 0], [1, 1, 1, 1]])
    assert t[0, 3] == t[0, 2]  # padding repeats the last time
    assert x[0, 3] == 0.0
    sub = tr.subset([1])
    assert len(sub) == 1 and sub.track_id[0] == "b" and sub.lengths[0] == 4


def test_length_mismatch_is_an_input_error():
    with pytest.raises(InputError):
        Detections.from_arrays([0, 1, 2], ["a"] * 3, [0, 1], [0, 1, 2])


def test_track_keys_are_the_ranks_of_the_joined_key_strings():
    """track_keys (hashing the distinct pairs) gives numpy's ranks of source + "\\x1f" +
    track_id, edge cases included: trailing NULs (numpy strips them), the separator inside
    a field, an int beside its string, empty strings."""
    rng = np.random.default_rng(5)
    tid = np.array(["a", "a\x00", "b\x1fc", "b", 1, "1", "", "x"] * 3 + [f"v{i}" for i in rng.integers(0, 50, 300)],
                   dtype=object)
    src = np.array(["s", "s", "s", "s\x1fb", "s", "s", "", "s\x00"] * 3 + [f"l{i}" for i in rng.integers(0, 3, 300)],
                   dtype=object)
    det = Detections(np.zeros(tid.size), tid, np.zeros(tid.size), np.zeros(tid.size), src)
    key = np.char.add(np.char.add(src.astype(str), "\x1f"), tid.astype(str))
    np.testing.assert_array_equal(det.track_keys(), np.unique(key, return_inverse=True)[1])
    assert Detections(np.zeros(0), tid[:0], np.zeros(0), np.zeros(0), src[:0]).track_keys().shape == (0,)

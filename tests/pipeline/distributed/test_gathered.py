"""The client's compact bookkeeping of a distributed run (tracelab.pipeline.distributed.gathered):
the track order and the labels' digest equal what building the string keys gives."""

import numpy as np
import pytest

from tracelab.pipeline.distributed.gathered import key_order, labels_digest
from tracelab.pipeline.params import digest

SOURCES = np.array(["a", "ab", "a b", "a!", "", "Z", "é", "log0001.mcap:/tracks", "log0001.mcap:/tracks2"], dtype=object)


def _string_key_order(source, track_id):
    key = np.char.add(np.char.add(source.astype(str), "\x1f"), track_id.astype(str))
    o = np.argsort(key, kind="stable")
    return o, key[o][1:] == key[o][:-1]


def _draw(rng, sources):
    n = int(rng.integers(1, 300))
    src = sources[rng.integers(0, len(sources), n)]
    tid = np.array(["".join(rng.choice(list("ab01 ~é"), size=rng.integers(0, 4))) for _ in range(n)], dtype=object)
    return src, tid


@pytest.mark.parametrize("sources", [SOURCES, np.array(["a\x1fb", "a", "a\x1f"], dtype=object)], ids=["plain", "separator"])
def test_key_order_is_the_string_keys_order(sources):
    rng = np.random.default_rng(3)
    for _ in range(100):
        src, tid = _draw(rng, sources)
        want, want_same = _string_key_order(src, tid)
        got, same = key_order(src, tid, dups=True)
        assert np.array_equal(got, want)
        assert np.array_equal(same, want_same)
        assert np.array_equal(key_order(src, tid), want)
    assert key_order(np.zeros(0, dtype=object), np.zeros(0, dtype=object)).size == 0


def test_labels_digest_is_the_digest_of_the_joined_text():
    rng = np.random.default_rng(4)
    for chunk in (1, 7, 1 << 16):
        src, tid = _draw(rng, SOURCES)
        mov = np.array(["W_straight", "S_left"], dtype=object)[rng.integers(0, 2, src.size)]
        text = "\x1e".join(f"{a}\x1f{b}\x1f{m}" for a, b, m in zip(src.tolist(), tid.tolist(), mov.tolist()))
        assert labels_digest(src, tid, mov, chunk=chunk) == digest(text)
    empty = np.zeros(0, dtype=object)
    assert labels_digest(empty, empty, empty) == digest("")

"""The collector's distinct ids by hashing the rows and sorting only the distinct values: what
``np.unique`` of the rows' numpy strings gives (values, first rows, inverse)."""

import numpy as np

from tracelab.ingest.summary import unique_strings


def test_as_numpy_unique_of_the_strings():
    rng = np.random.default_rng(0)
    pool = np.array(["", "a", "a\x00", "a\x00\x00", "b", "é", "10", "1", "01", "zz" * 20, "\x00"], dtype=object)
    for n in (0, 1, 2, 7, 500, 5000):
        for k in (1, 3, len(pool)):
            a = pool[rng.integers(0, k, n)] if n else np.empty(0, dtype=object)
            a = np.array([str(v) for v in a], dtype=object) if n else a  # distinct objects, equal values
            got = unique_strings(a)
            want = np.unique(a.astype(str), return_index=True, return_inverse=True)
            for g, w in zip(got, want):
                assert g.dtype == w.dtype and g.shape == w.shape and g.tobytes() == w.tobytes(), (n, k)

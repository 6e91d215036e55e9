"""The gate choice on the decimated paths padded to the longest track (not to DECIMATE points):
the same gate, closest approaches and grid length, to the bit, as on paths padded to DECIMATE."""

import numpy as np

from tracelab import stages
from tracelab.data.gate import Gate
from tracelab.method.align.arc import offline
from tracelab.method.align.arc.gate import padded_sums, resolve_gate
from tracelab.method.align.arc.sampling import DECIMATE, decimated, fine_step, smooth
from tracelab.synth.simulate import simulate


def test_padded_sums_as_the_padded_rows_give():
    rng = np.random.default_rng(0)
    for w, width in ((1, 1), (5, 7), (9, 130), (120, 129), (135, 1023), (300, 1023), (1000, 1023), (7, 4000)):
        a = rng.random((600, w)) * 10.0 ** rng.integers(-3, 4, (600, 1))
        full = np.zeros((600, width))
        full[:, :w] = a
        assert padded_sums(a, width).tobytes() == full.sum(axis=1).tobytes()


def _full(a, m):
    out = np.zeros((a.shape[0], m) + a.shape[2:], dtype=a.dtype)
    out[:, : a.shape[1]] = a
    return out


def test_gate_and_grid_length_as_with_paths_padded_to_decimate():
    sim = simulate(300, seed=5, approaches=4, realistic=True)
    tracks, _ = stages.preprocess(sim.detections, stages.Params(along="arc"))
    chunks = smooth(tracks, None, dt=fine_step(tracks))
    pos, vel, ok = decimated(chunks, len(tracks))
    assert pos.shape[1] < DECIMATE and ok[:, -1].any()  # padded to the longest track only
    fp, fv, fo = _full(pos, DECIMATE), _full(vel, DECIMATE), _full(ok, DECIMATE)
    gate, d = resolve_gate("auto", pos, vel, ok, None, width=DECIMATE)
    g_full, d_full = resolve_gate("auto", fp, fv, fo, None)
    assert gate.to_dict() == g_full.to_dict() and d.tobytes() == d_full.tobytes()
    cfg = offline.arc_settings(stages.Params(along="arc"))
    for g in (gate, Gate("first"), Gate("circle", gate.centre, 0.5 * gate.radius)):
        L = offline.grid_length(cfg, g, pos, ok, width=DECIMATE)
        assert np.float64(L).tobytes() == np.float64(offline.grid_length(cfg, g, fp, fo)).tobytes()
    # and what smooth_and_gate chooses from them
    _, g2, d2, L2 = offline.smooth_and_gate(tracks, cfg, dt=fine_step(tracks))
    assert g2.to_dict() == g_full.to_dict() and d2.tobytes() == d_full.tobytes()
    assert L2 == offline.grid_length(cfg, g_full, fp, fo)

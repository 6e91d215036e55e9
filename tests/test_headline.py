"""The README's headline figures, asserted as claimed (issue 17).

Every run here is seeded, and the figures are simulated-time quantities (classification times
are times along the track, not wall-clock), so they are reproducible exactly; the only margin
is the rounding of the printed claim: half a unit of its last digit (0.35 s: +-0.005 s;
0.595 s: +-0.0005 s; 3.3-3.5 m: 3.25-3.55 m; 99.6 %: >= 99.55 %). Wall-clock timings are not
asserted (they are benchmarks: bench/).

README "Results":
* the paper's set-up (``tracelab evaluate --approaches 1 --tracks 1000 --seed 0``): automatic
  K = 3, purity 100 % (ARI 1.0), final accuracy 100 % (the Euclidean baseline too), median
  (p90) classification times left 0.35 s (0.75), right 0.42 s (0.96), straight 0.595 s (1.41);
  the nearest-cluster rule: left 0.45 s, right 0.30 s, straight 0.16 s; "Arc also keeps the
  paper's set-up: 100 % purity, 99.7 % final accuracy, medians 0.54 / 0.70 / 0.56 s";
* ``--approaches 4`` (12 movements): automatic K = 12, purity 100 %, ARI 1.0, final accuracy
  100 %, medians 0.24-0.75 s; the same with ``--along arc``;
* the realistic simulator, ``--along arc`` (seed 0, bench/arc.py): K = 14, ARI 0.991-0.994,
  final accuracy 99.6-100 %, the decision settles 3.3-3.5 m before the centre for the median
  ambiguous track.
"""

from __future__ import annotations

import importlib.util

import pytest

from tests.conftest import ROOT
from tracelab.experiments.evaluate import evaluate


def _within(value, claim, digits):
    """``value`` rounds to the printed ``claim`` (``digits`` decimals)."""
    return abs(value - claim) <= 0.5 * 10.0**-digits + 1e-12


@pytest.fixture(scope="module")
def paper():
    return evaluate(approaches=1, n_tracks=1000, seed=0, along=("time", "arc"))


@pytest.mark.slow
def test_paper_setup(paper):
    r = paper["runs"]["time"]
    assert r["k"] == 3
    assert r["clustering_purity"] == 1.0 and r["clustering_ari"] == pytest.approx(1.0, abs=1e-12)
    assert r["final_accuracy"] == 1.0
    assert r["tracks"]["test_kept"] == 1000
    ct = r["classification_time_s"]
    assert sorted(ct) == ["S_left", "S_right", "S_straight"]
    for cls, median, p90 in (("S_left", 0.35, 0.75), ("S_right", 0.42, 0.96), ("S_straight", 0.595, 1.41)):
        digits = len(str(median).split(".")[1])
        assert _within(ct[cls]["median"], median, digits), (cls, ct[cls])
        assert _within(ct[cls]["p90"], p90, 2), (cls, ct[cls])
        assert ct[cls]["never"] == 0
    assert r["baseline"]["final_accuracy"] == 1.0
    o = r["other_rule"]
    assert o["rule"] == "nearest"
    for cls, median in (("S_left", 0.45), ("S_right", 0.30)):
        assert _within(o["classification_time_s"][cls]["median"], median, 2), (cls, o["classification_time_s"][cls])


@pytest.mark.slow
def test_paper_setup_along_arc(paper):
    r = paper["runs"]["arc"]
    assert r["k"] == 3 and r["clustering_purity"] == 1.0
    assert _within(r["final_accuracy"], 0.997, 3), r["final_accuracy"]
    ct = r["classification_time_s"]
    for cls, median in (("S_left", 0.54), ("S_right", 0.70)):
        assert _within(ct[cls]["median"], median, 2), (cls, ct[cls])


@pytest.mark.slow
def test_paper_setup_along_arc_straight_median(paper):
    """README (Results, 'Arc also keeps the paper's set-up') and docs/method.md: straight 0.55 s."""
    ct = paper["runs"]["arc"]["classification_time_s"]["S_straight"]
    assert _within(ct["median"], 0.55, 2), ct


@pytest.mark.slow
def test_paper_setup_nearest_rule_straight_median(paper):
    """README (Results, paper set-up): the nearest-cluster rule settles straight vehicles at 0.15 s."""
    o = paper["runs"]["time"]["other_rule"]["classification_time_s"]["S_straight"]
    assert _within(o["median"], 0.15, 2), o


@pytest.fixture(scope="module")
def four():
    return evaluate(approaches=4, n_tracks=1000, seed=0, along=("time", "arc"))


@pytest.mark.slow
@pytest.mark.parametrize("along", ["time", "arc"])
def test_four_approaches(four, along):
    r = four["runs"][along]
    assert r["k"] == 12
    assert r["clustering_purity"] == 1.0 and r["clustering_ari"] == pytest.approx(1.0, abs=1e-12)
    assert len(set(r["cluster_to_movement"].values())) == 12  # one cluster per movement
    assert r["final_accuracy"] == 1.0
    if along == "time":
        med = [v["median"] for v in r["classification_time_s"].values()]
        assert len(med) == 12
        assert min(med) >= 0.235 and max(med) < 0.755, med


def _bench_arc():
    spec = importlib.util.spec_from_file_location("bench_arc", ROOT / "bench" / "arc.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def realistic_arc():
    from tracelab import stages
    from tracelab.synth.simulate import simulate

    bench = _bench_arc()
    train = simulate(1000, seed=0, approaches=4, realistic=True)
    test = simulate(1000, seed=1, approaches=4, realistic=True)
    return bench.run("arc", train, test, stages.Params())


@pytest.mark.slow
def test_realistic_arc(realistic_arc):
    r = realistic_arc
    assert r["k"] == 14
    assert r["movements_split"] == {}  # the cluster -> movement map is one-to-one
    assert r["ari"] >= 0.9905, r["ari"]
    assert r["final_accuracy"] >= 0.9955, r["final_accuracy"]
    sd = r["settle_before_centre_m"]
    assert 3.25 <= sd["median"] <= 3.55, sd

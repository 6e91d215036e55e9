"""Reproduce the paper's results on simulated data (``tracelab evaluate``).

Trains on one simulated set and tests on a separate one (a different seed), then reports
Table I (timings) beside the paper's numbers, clustering purity / ARI, final accuracy and
per-class classification times (docs/method.md §8), the same figures for a plain baseline
(nearest cluster mean by Euclidean distance over the prefix), and optional Fig. 7-style
histograms. Several parameterisations (``along="time"`` and ``"arc"``) can be run side by
side on the same data.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

from tracelab.experiments import predscore
from tracelab.method import stages
from tracelab.method.classify import OnlineClassifier, classify_tracks
from tracelab.method.gp.fit import warm_up as warm_up_kernels
from tracelab.method.model import TrafficModel
from tracelab.pipeline import chain
from tracelab.pipeline.report import score as score_tracks
from tracelab.synth.simulate import simulate

PAPER_TABLE_I = {
    "reconstruction": 835.0,
    "clustering": 2.0,
    "modeling": 5.0,
    "online_reconstruction_step": 0.04,
    "online_classification_step": 0.0003,
}
TABLE_I_ROWS = [
    ("reconstruction", "Dataset reconstruction"),
    ("clustering", "Dataset clustering"),
    ("modeling", "Intersection traffic modelling"),
    ("online_reconstruction_step", "Trajectory reconstruction (online step)"),
    ("online_classification_step", "Trajectory classification (online step)"),
]


def baseline_model(model: TrafficModel) -> TrafficModel:
    """The plain baseline: nearest cluster mean by Euclidean distance over the prefix
    (identity covariance, no thresholds)."""
    K, D, N = model.mean.shape
    eye = np.broadcast_to(np.eye(N), (K, D, N, N)).copy()
    return dataclasses.replace(
        model, cov=eye, chol=eye, thr_pairs=np.zeros((0, 2), dtype=np.int64), thr_mean=np.zeros((0, D, N)),
        thr_cov=np.zeros((0, D, N, N)), thr_chol=np.zeros((0, D, N, N)), defaults=np.zeros(K, dtype=bool),
    )


def online_step_times(model: TrafficModel, tracks, n_tracks: int = 50, rule: str = "exclusion") -> dict:
    """Median per-step cost of online reconstruction and classification for ONE track at a
    time (the paper's Table I rows), measured over ``n_tracks`` test tracks."""
    recon, cls = [], []
    for i in range(min(n_tracks, len(tracks))):
        clf = OnlineClassifier(model, rule=rule, capacity=1)
        t, x, y = tracks.track(i)
        keep = t <= model.grid.values[-1] + 1e-9
        for tt, xx, yy in zip(t[keep], x[keep], y[keep]):
            r0, c0 = clf.timing["reconstruction"], clf.timing["classification"]
            clf.step(np.array([0]), np.array([tt]), np.array([xx]), np.array([yy]))
            recon.append(clf.timing["reconstruction"] - r0)
            cls.append(clf.timing["classification"] - c0)
    return {
        "online_reconstruction_step": float(np.median(recon)) if recon else float("nan"),
        "online_classification_step": float(np.median(cls)) if cls else float("nan"),
    }


def _warm_up() -> None:
    """Load the GP kernels (numba's cache, or compile them) before anything is timed: Table I
    compares the computations, not a process's start-up (MATLAB's start-up is not in the
    paper's figures either). The cold-start cost of a whole run is measured by
    ``bench/run.py``."""
    warm_up_kernels(background=False)


def _finite(x):
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def score(model, train_res, test_res, train_labels: dict, test_labels: dict, replay=None) -> dict:
    """Clustering and classification scores against ground-truth movement labels
    (:func:`tracelab.pipeline.report.score`)."""
    # arc-length reconstruction may drop tracks (never reaching the gate): the clustered
    # tracks are those of the trajectories
    truth_train = np.array([train_labels.get(str(i), "") for i in train_res.trajectories.track_id], dtype=object)
    truth_test = np.array([test_labels.get(str(i), "") for i in test_res.tracks.track_id], dtype=object)
    replay = test_res.replay if replay is None else replay
    sc = score_tracks(replay.final_decisions(len(test_res.tracks)), truth_test, replay=replay,
                      cluster_labels=train_res.clusters.labels, cluster_truth=truth_train)
    return {
        "clustering": sc["clustering"],
        "final_accuracy": float("nan") if sc["accuracy"] is None else sc["accuracy"],
        "classification_time_s": sc["by_movement"] or {},
        "_times": sc["times"],
        "_truth": sc["truth"].astype(str),
    }


def evaluate(
    approaches: int = 1,
    n_tracks: int = 1000,
    seed: int = 0,
    realistic: bool = False,
    along=("time",),
    params: stages.Params | None = None,
    plots_dir=None,
    prediction: bool = True,
) -> dict:
    """The paper's experiment (module docstring) for each parameterisation of ``along``;
    ``prediction``: also score the trajectory predictor and its baselines on the test set
    (:mod:`tracelab.experiments.predscore`, under ``runs[<along>]["prediction"]``)."""
    base = params or stages.Params()
    t0 = time.perf_counter()
    train_sim = simulate(n_tracks=n_tracks, seed=seed, approaches=approaches, realistic=realistic)
    test_sim = simulate(n_tracks=n_tracks, seed=seed + 1, approaches=approaches, realistic=realistic)
    sim_time = time.perf_counter() - t0
    report = {
        "setup": {"approaches": approaches, "tracks": n_tracks, "seed": seed, "test_seed": seed + 1,
                  "realistic": realistic, "simulation_s": sim_time},
        "paper_table_i_s": PAPER_TABLE_I,
        "runs": {},
    }
    _warm_up()
    for a in along:
        p = base.replace(along=a)
        tr = chain.train(train_sim.detections, p)
        te = chain.test(tr.model, test_sim.detections, p)
        sc = score(tr.model, tr, te, train_sim.labels, test_sim.labels)
        run = {
            "params": p.to_dict(),
            "tracks": {"train_in": int(train_sim.detections.n_tracks()), "train_kept": len(tr.tracks),
                       "test_in": int(test_sim.detections.n_tracks()), "test_kept": len(te.tracks),
                       "train_report": tr.report.counts, "test_report": te.report.counts},
            "timings_s": {
                "reconstruction": tr.timings_s["reconstruction"],
                "clustering": tr.timings_s["clustering"],
                "modeling": tr.timings_s["modeling"],
                "classification_batch": te.timings_s["classification"],
            },
            "clustering_purity": sc["clustering"]["purity"],
            "clustering_ari": sc["clustering"]["ari"],
            "k": sc["clustering"]["k"],
            "cluster_to_movement": sc["clustering"]["cluster_to_movement"],
            "final_accuracy": sc["final_accuracy"],
            "classification_time_s": sc["classification_time_s"],
        }
        if a == "time":
            run["timings_s"].update(online_step_times(tr.model, te.tracks, rule=p.rule))
            bl = classify_tracks(baseline_model(tr.model), te.tracks, rule="nearest")
            bsc = score(tr.model, tr, te, train_sim.labels, test_sim.labels, replay=bl)
            run["baseline"] = {"final_accuracy": bsc["final_accuracy"], "classification_time_s": bsc["classification_time_s"]}
        # the other decision rule on the same model, for comparison
        other = "nearest" if p.rule == "exclusion" else "exclusion"
        orp = stages.classify(tr.model, te.tracks, p.replace(rule=other))
        osc = score(tr.model, tr, te, train_sim.labels, test_sim.labels, replay=orp)
        run["other_rule"] = {"rule": other, "final_accuracy": osc["final_accuracy"],
                             "classification_time_s": osc["classification_time_s"]}
        if prediction:
            run["prediction"] = _prediction(tr, te, train_sim.labels, test_sim.labels)
        if plots_dir is not None:
            run["plots"] = _plots(plots_dir, a, sc)
        report["runs"][a] = run
    first = report["runs"][along[0]]
    # the documented top-level keys (the first parameterisation's figures)
    report.update({
        "timings_s": first["timings_s"],
        "clustering_purity": first["clustering_purity"],
        "final_accuracy": first["final_accuracy"],
        "classification_time_s": first["classification_time_s"],
    })
    return _finite(report)


def _prediction(tr, te, train_labels: dict, test_labels: dict) -> dict:
    """The prediction scores of the trained model on the test tracks (INTERACTION protocol)."""
    def truth(ids):
        return np.array([train_labels.get(str(i)) or test_labels.get(str(i)) or "" for i in ids], dtype=object)

    tt = np.array([test_labels.get(str(i), "") for i in te.tracks.track_id], dtype=object)
    return predscore.score_split(tr.model, tr.tracks, truth(tr.tracks.track_id), te.tracks, tt, tr.trajectories,
                                 tr.clusters.labels, truth(tr.trajectories.track_id))


def _plots(plots_dir, along: str, sc: dict) -> list[str]:
    import matplotlib  # lazy: matplotlib (optional figures) only with --plots

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # lazy: see above

    out = []
    d = Path(plots_dir)
    d.mkdir(parents=True, exist_ok=True)
    times, truth = sc["_times"], sc["_truth"]
    classes = sorted(np.unique(truth))
    fig, axes = plt.subplots(1, len(classes), figsize=(3.2 * len(classes), 2.8), squeeze=False)
    for ax, cls in zip(axes[0], classes):
        v = times[(truth == cls) & np.isfinite(times)]
        ax.hist(v, bins=np.linspace(0, max(3.0, float(v.max()) if v.size else 3.0), 31), color="tab:blue")
        ax.set_title(f"{cls} (n={int(np.sum(truth == cls))})", fontsize=9)
        ax.set_xlabel("classification time [s]")
    axes[0][0].set_ylabel("tracks")
    fig.tight_layout()
    path = d / f"classification_times_{along}.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    out.append(str(path))
    return out

"""Trajectory prediction: per-step cost, and accuracy against the baselines.

    python bench/predict.py [--tracks 1000] [--batch 1000] [--model PATH] [--cost] [--sim] [--vtp PATH] [--json OUT]

``--cost`` (default when nothing else is asked): a realistic four-approach arc model
(trained on ``--tracks`` simulated tracks, or ``--model``); per step, for one track (median
over the steps of 30 test tracks fed one at a time) and for a batch of ``--batch`` tracks
stepping together (median over the steps where most of the batch reports), the time of
the classification (the classifier's own step) and of the prediction on top of it (6
horizons, up to 6 modes). Targets: batch of 1000 <= 5 ms, one track <= 0.3 ms. Measured
as CPU time of the thread (``--clock cpu``, the default: the machine is shared) or wall
time (``--clock wall``); the baseline of the same run is the numpy reference path
(``TRACELAB_GP_BACKEND=numpy``: the same predictor without its compiled kernels), and the
kernels used are named (``aot``: the extension built at install, ``jit``: numba's JIT).

``--sim``: the scoring protocol of :mod:`tracelab.experiments.prediction` on a second
simulated recording (``--test`` tracks), ``history`` window and full.
``--vtp PATH``: the VTP crossroad (frame rate 30, labels from scripts/vtp_labels.py),
5-fold cross-validation by track.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))  # bench/vtpfolds.py

import vtpfolds

from tracelab import stages
from tracelab.experiments import prediction as ep
from tracelab.method.cluster import majority_map
from tracelab.method.model import load_model
from tracelab.method.predict import Predictor, kernels
from tracelab.method.predict.calibrate import standing_parameters
from tracelab.method.predict.heldout import fit_choice
from tracelab.pipeline.uncertainty import brief as cal_brief
from tracelab.pipeline.uncertainty import calibrate as crossfit_calibration
from tracelab.synth.simulate import simulate

CLOCK = {"cpu": time.thread_time, "wall": time.perf_counter}


def steps(model, tracks, n, min_share=0.5, clock="cpu", **kw):
    idx_all = np.arange(n) % len(tracks)
    tr = tracks.subset(idx_all)
    P = Predictor(model, capacity=n, **kw)
    P.clock = CLOCK[clock]
    t, x, y, mask = tr.padded()
    cls, pred = [], []
    for i in range(t.shape[1]):
        idx = np.flatnonzero(mask[:, i])
        if idx.size == 0:
            continue
        c0, p0 = P.timing["classification"], P.timing["prediction"]
        P.step(idx, t[idx, i], x[idx, i], y[idx, i])
        if idx.size >= min_share * n:
            cls.append(P.timing["classification"] - c0)
            pred.append(P.timing["prediction"] - p0)
    return np.array(cls), np.array(pred)


def cost(model, tracks, batch: int, baseline: bool = True, **kw) -> dict:
    """The per-step costs with the compiled kernels, and (``baseline``) with the numpy
    reference path in the same run; each figure beside its target."""
    kind = kernels.KIND
    if kw.get("method") in ("path", "auto"):  # the path tables built once (about 10 s), shared by every predictor of the run
        P = Predictor(model, capacity=1, method="path", **{k: v for k, v in kw.items() if k not in ("clock", "auto", "regimes", "method")})
        kw = {**kw, "members": P.path, "path_opts": None}
    out = {"kernels": kind, **_cost(model, tracks, batch, **kw)}
    if baseline and kind is not None:
        kernels.select("numpy")
        try:
            out["numpy_reference"] = _cost(model, tracks, batch, **kw)
        finally:
            kernels.select(None)
    for key, target in (("one_track_ms", 0.3), (f"batch_{batch}_ms", 5.0)):
        got = out[key]["prediction"]
        ref = out.get("numpy_reference", {}).get(key, {}).get("prediction")
        print(f"  {'ok  ' if got <= target else 'MISS'} prediction per step, {key[:-3].replace('_', ' '):<14} {got:7.3f} ms "
              f"target <= {target:g} ms (classification {out[key]['classification']:.3f} ms)"
              + (f"; numpy reference {ref:.3f} ms ({ref / got:.1f}x)" if ref else "") + f" [{kw.get('clock', 'cpu')}, kernels {kind}]")
    return out


def _cost(model, tracks, batch: int, **kw) -> dict:
    c1, p1 = [], []
    for i in range(min(30, len(tracks))):
        c, p = steps(model, tracks.subset([i]), 1, **kw)
        c1.append(c)
        p1.append(p)
    c1, p1 = np.concatenate(c1), np.concatenate(p1)
    cb, pb = steps(model, tracks, batch, **kw)
    return {"one_track_ms": {"classification": 1e3 * float(np.median(c1)), "prediction": 1e3 * float(np.median(p1))},
            f"batch_{batch}_ms": {"classification": 1e3 * float(np.median(cb)), "prediction": 1e3 * float(np.median(pb)),
                                  "prediction_p90": 1e3 * float(np.percentile(pb, 90))}}


def classes_of(labels_train: dict, labels_test: dict):
    mov = sorted({v for v in list(labels_train.values()) + list(labels_test.values()) if v})
    return mov, {m: i for i, m in enumerate(mov)}


def crossfit_options(tr, kw: dict, standing_split: bool = True) -> tuple[dict, dict]:
    """The predictor options ``kw`` with the calibration a session of the training result
    ``tr`` would store (``tracelab.pipeline.uncertainty.calibrate``: cross-fitted on held-out
    training tracks followed from their first detection), and that calibration's summary."""
    speed = float((tr.model.arc.to_dict() if tr.model.arc is not None else {}).get("speed", 1.0))
    sp = standing_parameters(tr.tracks, speed)
    base = {**kw, "wait_rate": sp["wait_rate"], "accel": sp["accel"]}
    if kw.get("method") == "auto":  # each method calibrated as it is alone, the choice from the same held-out windows
        return auto_options(tr, base, standing_split)
    cal = crossfit_calibration(tr.model, tr.tracks, tr.trajectories, tr.clusters.labels, stages.Params(along="arc"), base,
                               np.asarray(ep.HORIZONS, dtype=np.float64), split_standing=standing_split)
    out = {**base, "temperature": cal["temperature"], "prior_power": cal["prior_power"], "cov_scale": np.asarray(cal["cov_scale"])}
    if standing_split and cal.get("standing_temperature") is not None:
        out["standing_temperature"] = cal["standing_temperature"]
    return out, cal_brief(cal)


def auto_options(tr, base: dict, standing_split: bool = True) -> tuple[dict, dict]:
    """The auto method's options (:mod:`tracelab.method.predict.auto`): the grid and the path
    predictor each cross-fitted as :func:`crossfit_options` does alone, and the choice per
    place fitted on the same held-out windows (:func:`heldout.fit_choice`)."""
    tau = np.asarray(ep.HORIZONS, dtype=np.float64)
    common = {k: v for k, v in base.items() if k not in ("method", "auto")}
    subs, runs, briefs = {}, {}, {}
    for name, drop in (("grid", ("members", "path_opts")), ("path", ("regimes",))):
        kw_m = {**{k: v for k, v in common.items() if k not in drop}, "method": name}
        runs[name] = []
        cal = crossfit_calibration(tr.model, tr.tracks, tr.trajectories, tr.clusters.labels, stages.Params(along="arc"), kw_m,
                                   tau, split_standing=standing_split, runs_out=runs[name])
        subs[name] = {"temperature": cal["temperature"], "prior_power": cal["prior_power"], "cov_scale": np.asarray(cal["cov_scale"])}
        if standing_split and cal.get("standing_temperature") is not None:
            subs[name]["standing_temperature"] = cal["standing_temperature"]
        briefs[name] = cal_brief(cal)
    ch = fit_choice(runs)
    r2 = lambda v: [None if q is None else round(q, 2) for q in v]  # noqa: E731
    print(f"  auto choice {dict(zip(ch['places'], ch['choice']))} (held-out windows {ch['windows']}; FDE grid "
          f"{r2(ch['fde']['grid'])} path {r2(ch['fde']['path'])}; path - grid {r2(ch['diff'])} se {r2(ch['se'])})")
    out = {**common, "method": "auto", "auto": {**dict(base.get("auto") or {}), **subs, "choice": ch["choice"]}}
    return out, {**briefs, "choice": ch}


def score_split(tr, test_tracks, lab_train: dict, lab_test: dict, history: str, regimes: bool = True, crossfit: bool = False,
                keep: bool = False, baselines: bool = True, **kw) -> dict:
    """Score on ``test_tracks`` with the model of the training result ``tr`` (its
    trajectories and clusters give the predictor's regime components unless ``regimes``
    is False). ``crossfit``: calibrated as a session is (:func:`crossfit_options`), not by
    the scoring's own fit."""
    if kw.get("method") in ("path", "auto"):  # the path predictor's members: the training trajectories
        kw = {**kw, "members": (tr.trajectories.values, tr.clusters.labels, tr.trajectories.track_id)}
    if kw.get("method") != "path" and regimes:
        kw = {**kw, "regimes": (tr.trajectories.values, tr.clusters.labels)}
    cal = None
    if crossfit:
        kw, cal = crossfit_options(tr, kw, standing_split=kw.pop("standing_split", True))
    mov, ci = classes_of(lab_train, lab_test)
    ids = tr.trajectories.track_id
    lab = np.array([lab_train.get(str(i)) or "" for i in ids], dtype=object)
    known = lab != ""
    c2m = majority_map(tr.clusters.labels[known], lab[known].astype(str))
    cc = np.array([ci.get(c2m.get(c, ""), -1) for c in range(tr.model.k)])
    trc = np.array([ci.get(lab_train.get(str(i)) or "", -1) for i in tr.tracks.track_id])
    tec = np.array([ci.get(lab_test.get(str(i)) or "", -1) for i in test_tracks.track_id])
    r = ep.score(tr.model, tr.tracks, trc, test_tracks, tec, cc, len(mov), history=history, predictor=kw, keep=keep,
                 baselines=baselines)
    if keep:
        r["raw"]["cluster_class"] = cc
    if cal is not None:
        r["crossfit"] = cal
    return r


def brief(r: dict) -> dict:
    out = {"windows": r["windows"], "no_model": r["no_model"], "beyond_model": r["beyond_model"]}
    for grp in ("moving", "standing"):
        out[grp] = {name: {h: {k: (round(v, 3) if isinstance(v, float) else v) for k, v in s.items()}
                           for h, s in m[grp].items()} for name, m in r["methods"].items()}
    out["movement"] = {name: m["moving"] for name, m in r["movement"].items()}
    if "crossfit" in r:
        out["crossfit"] = r["crossfit"]
    return out


def vtp(path: str, folds: int, history: str, regimes: bool = True, **kw) -> dict:
    det, labels, masks = vtpfolds.folds(path, folds)
    p = stages.Params(along="arc")
    parts = []
    for m in masks:
        tr = vtpfolds.train_fewer_clusters(det.take(~m), p)
        test, _ = stages.preprocess(det.take(m), p)
        parts.append(score_split(tr, test, labels, labels, history, regimes=regimes, **kw))
    # pool the folds: window-weighted means
    out = {}
    for name in parts[0]["methods"]:
        out[name] = {}
        for h in parts[0]["methods"][name]["moving"]:
            rows = [q["methods"][name]["moving"][h] for q in parts]
            n = sum(r["n"] for r in rows)
            out[name][h] = {k: (sum(r[k] * r["n"] for r in rows if r[k] is not None) / max(n, 1)) for k in ("fde", "min_fde", "ade", "nll", "inside95")}
            out[name][h]["n"] = n
    res = {"folds": folds, "moving": out}
    mv = [q["movement"]["predictor"]["moving"] for q in parts]  # per fold; and the folds' window-weighted means
    n = sum(m["n"] for m in mv)
    res["movement"] = {"folds": mv, **{k: sum(m[k] * m["n"] for m in mv if m.get(k) is not None) / max(n, 1)
                                        for k in ("ece", "brier", "nll", "accuracy")}, "n": n}
    if "crossfit" in parts[0]:
        res["crossfit"] = [q["crossfit"] for q in parts]
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tracks", type=int, default=1000)
    ap.add_argument("--test", type=int, default=300)
    ap.add_argument("--batch", type=int, default=1000)
    ap.add_argument("--model", default=None)
    ap.add_argument("--cost", action="store_true")
    ap.add_argument("--sim", action="store_true")
    ap.add_argument("--history", default="window,full")
    ap.add_argument("--vtp", default=None)
    ap.add_argument("--temperature", type=float, default=1.0)
    ap.add_argument("--calibrate", action="store_true", help="fit the temperature on training windows (ignores --temperature)")
    ap.add_argument("--no-regimes", action="store_true", help="one component per cluster (no stopped / not stopped split)")
    ap.add_argument("--joint", type=float, default=None, metavar="SHRINK", help="joint x/y/t covariance with this shrinkage")
    ap.add_argument("--method", default="grid", choices=("grid", "path", "auto"), help="the Predictor's method (path: tracelab.method.predict.path)")
    ap.add_argument("--split", default="0.25,0.75", help="path method: the progress groups' quantile cuts ('' : one group per movement)")
    ap.add_argument("--clock", default="cpu", choices=tuple(CLOCK), help="--cost: CPU time of the thread (default) or wall time")
    ap.add_argument("--no-baseline", action="store_true", help="--cost: skip the numpy reference path")
    ap.add_argument("--path-opts", default=None, metavar="JSON",
                    help='path method: more PathTables options, e.g. \'{"motion": {"warp": 1.5}}\' (tracelab.method.predict.kinematic)')
    ap.add_argument("--predictor-opts", default=None, metavar="JSON",
                    help='more Predictor options, e.g. \'{"merge": 0.1}\' or \'{"like_t": true}\' (docs/method.md §29)')
    ap.add_argument("--calibrate-top", action="store_true", help="path method: also a top-label map of the movement probabilities")
    ap.add_argument("--crossfit", action="store_true",
                    help="calibrated as a session is (cross-fitted on held-out training tracks; use with --history full), not by the scoring's fit")
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    kw = {} if a.calibrate else {"temperature": a.temperature}
    if a.method in ("path", "auto"):
        kw.update(method=a.method, path_opts={"split": tuple(float(v) for v in a.split.split(",") if v), **json.loads(a.path_opts or "{}")})
    if a.calibrate_top:
        kw["calibrate_top"] = True
    kw.update(json.loads(a.predictor_opts or "{}"))
    if a.crossfit:
        kw["crossfit"] = True
    reg = not a.no_regimes and a.joint is None
    res = {}
    if a.cost or a.sim or not a.vtp:
        train = simulate(a.tracks, seed=0, approaches=4, realistic=True)
        test = simulate(a.test, seed=1, approaches=4, realistic=True)
        p = stages.Params(along="arc")
        t0 = time.perf_counter()
        tr = stages.train(train.detections, p)
        print(f"trained on {a.tracks} tracks in {time.perf_counter() - t0:.1f} s: K={tr.model.k}")
        model = load_model(a.model) if a.model else tr.model
        test_tracks, _ = stages.preprocess(test.detections, p)
        if a.cost or not a.sim:
            kc = {**{k: v for k, v in kw.items() if k not in ("calibrate_top", "crossfit")}, "clock": a.clock, "baseline": not a.no_baseline}
            if a.method in ("path", "auto") and not a.model:  # the path method's members: the training trajectories, as the scoring's
                kc["members"] = (tr.trajectories.values, tr.clusters.labels)
            print("cost (one component per cluster):")
            res["cost"] = cost(model, test_tracks, a.batch, **kc)
            print("cost (one component per cluster)", json.dumps(res["cost"]))
            if reg and not a.model and a.method != "path":  # (the path method has one component per cluster)
                print("cost (regime components, as tracelab run):")
                res["cost_regimes"] = cost(model, test_tracks, a.batch, regimes=(tr.trajectories.values, tr.clusters.labels), **kc)
                print("cost (regime components)", json.dumps(res["cost_regimes"]))
        if a.sim:
            for h in a.history.split(","):
                kj = dict(kw)
                if a.joint is not None:
                    from tracelab.method.predict.gaussian import joint_covariance

                    kj["joint"] = joint_covariance(tr.trajectories.values, tr.clusters.labels, tr.model.cov, shrink=a.joint)
                r = score_split(tr, test_tracks, train.labels, test.labels, h, regimes=reg, **kj)
                res[f"sim_{h}"] = brief(r)
                print(f"[sim, history {h}]", json.dumps(res[f"sim_{h}"]))
    if a.vtp:
        for h in a.history.split(","):
            res[f"vtp_{h}"] = vtp(a.vtp, 5, h, regimes=reg, **kw)
            print(f"[vtp, history {h}]", json.dumps(res[f"vtp_{h}"]))
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1, default=str) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

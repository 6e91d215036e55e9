"""Prediction by place: the grid, path and auto methods and constant velocity on the same
windows, split by where the vehicle is (docs/method.md §31).

    python bench/predplaces.py [--sim] [--vtp PATH] [--methods grid,path,auto] [--json OUT] [--npz OUT]

The set-up of ``bench/predict.py --history full --calibrate --crossfit`` (each method
calibrated as a session is; the auto method's choice fitted on the same held-out training
windows): the realistic simulator (1000 training tracks seed 0, 300 test seed 1) and the VTP
crossroad (5-fold by track, folds pooled). Moving windows; at 3 s the most probable mode's
FDE, minFDE over <= 6 modes, and the share of true positions inside the 95 % region (1, 2,
3 s), per place of :func:`tracelab.experiments.preddiag.places` (from the observed second)
and over all, each method on the windows every method and the truth have a position at 3 s.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))  # bench/vtpfolds.py

import vtpfolds

from tracelab import stages
from tracelab.experiments.preddiag import PLACES, places
from tracelab.method.predict.mixture import mixture_scores
from tracelab.synth.simulate import simulate

_spec = importlib.util.spec_from_file_location("bench_predict", Path(__file__).resolve().parent / "predict.py")
bp = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bp)

SCORED = (1.0, 2.0, 3.0)


def per_window(r: dict) -> dict:
    """Per moving window: FDE / minFDE / inside95 at the scored horizons of the predictor and
    of constant velocity (from the same replay), the place, the method used (auto)."""
    raw = r["raw"]
    win, rp, tau = raw["windows"], raw["replay"], raw["horizons"]
    j = [int(np.argmin(np.abs(tau - h))) for h in SCORED]
    sc = mixture_scores(rp["weight"], rp["mean"], rp["cov"], win.truth)
    cv = mixture_scores(np.ones((win.track.size, 1)), rp["cv_mean"][:, None], rp["cv_cov"][:, None], win.truth)
    return {"fde": sc["fde"][:, j], "min_fde": sc["min_fde"][:, j], "in95": sc["inside95"][:, j],
            "cv_fde": cv["fde"][:, j], "cv_in95": cv["inside95"][:, j], "moving": ~win.standing, "past": win.past,
            "truth_class": np.asarray(raw["truth_class"]), "top_movement": rp["movement"][np.arange(win.track.size), np.argmax(rp["weight"], axis=1)],
            "cluster_class": raw["cluster_class"], "no_model": rp["status"][:, 0, 0] == 3,
            "p_top": np.nanmax(np.where(np.isfinite(rp["posterior"]), rp["posterior"], -1.0), axis=1), "w_top": np.max(rp["weight"], axis=1)}


def run_split(tr, test, lab_tr, lab_te, methods, opts) -> dict:
    out = {}
    for name in methods:  # "auto-nofill": the auto method without the fill
        kw = {**opts, "method": name.split("-")[0]} if name != "grid" else dict(opts)
        if name == "auto-nofill":
            kw["auto"] = {"fill": False}
        t0 = time.process_time()
        r = bp.score_split(tr, test, lab_tr, lab_te, "full", regimes=True, crossfit=True, keep=True, baselines=False, **kw)
        w = per_window(r)
        w["cpu_s"] = time.process_time() - t0
        w["movement"] = r["movement"]["predictor"]["moving"]
        if name.startswith("auto"):
            w["choice"] = r["crossfit"]["choice"]
        out[name] = w
    g = tr.model.arc.gate
    for name in methods:
        out[name]["place"] = places(out[name]["past"], g.centre, float(g.radius))
    return out


def table(parts: list, methods) -> dict:
    """Pooled over splits, per place and over all: each method on its own windows (moving,
    a position and the truth at 3 s) with constant velocity on the same windows; ``common``:
    over all, on the windows every method has."""
    cat = lambda k, m: np.concatenate([p[m][k] for p in parts])  # noqa: E731
    m0 = methods[0]
    place, moving = cat("place", m0), cat("moving", m0)
    base = moving & np.isfinite(cat("cv_fde", m0)[:, -1])
    own = {m: base & np.isfinite(cat("fde", m)[:, -1]) for m in methods}
    common = np.logical_and.reduce([own[m] for m in methods])
    res = {}
    for i, pn in enumerate(list(PLACES) + ["all", "common"]):
        row = {}
        for m in methods:
            sel = common if pn == "common" else own[m] & (place == i) if i < len(PLACES) else own[m]
            f, cvf = cat("fde", m)[sel, -1], cat("cv_fde", m0)[sel, -1]
            row[m] = {"n": int(sel.sum()), "fde": float(np.mean(f)) if sel.any() else None,
                      "cv": float(np.mean(cvf)) if sel.any() else None,
                      "ratio": float(np.mean(f) / np.mean(cvf)) if sel.any() else None,
                      "min_fde": float(np.nanmean(cat("min_fde", m)[sel, -1])) if sel.any() else None,
                      "in95": [float(np.nanmean(v)) for v in cat("in95", m)[sel].T] if sel.any() else None}
        res[pn] = row
    return res


def show(name: str, res: dict, methods) -> None:
    print(f"[{name}] moving windows, 3 s: n, FDE (CV on the same windows, ratio), minFDE6, inside95 1/2/3 s")
    for pn, row in res.items():
        cells = [f"{pn:<12}"]
        for m in methods:
            r = row[m]
            if r["fde"] is None:
                cells.append(f"{m} n=0")
                continue
            cells.append(f"{m} n={r['n']} {r['fde']:.2f} (cv {r['cv']:.2f}, {100 * r['ratio']:.0f} %) {r['min_fde']:.2f} "
                         f"{'/'.join(f'{v:.3f}' for v in r['in95'])}")
        print("  " + " | ".join(cells))


def load(npz: str, methods) -> list:
    """The per-window arrays of a run saved with ``--npz`` (a list of splits)."""
    z = np.load(npz, allow_pickle=True)
    parts = {}
    for key in z.files:
        m, rest = key.split("_", 1)
        k, i = rest.rsplit("_", 1)
        parts.setdefault(int(i), {}).setdefault(m, {})[k] = z[key]
    return [parts[i] for i in sorted(parts)]


def sim(methods, opts):
    train = simulate(1000, seed=0, approaches=4, realistic=True)
    test = simulate(300, seed=1, approaches=4, realistic=True)
    p = stages.Params(along="arc")
    tr = stages.train(train.detections, p)
    tt, _ = stages.preprocess(test.detections, p)
    return [run_split(tr, tt, train.labels, test.labels, methods, opts)]


def vtp(path, methods, opts, folds=5):
    det, labels, masks = vtpfolds.folds(path, folds)
    p = stages.Params(along="arc")
    parts = []
    for f, m in enumerate(masks):
        tr = vtpfolds.train_fewer_clusters(det.take(~m), p)
        test, _ = stages.preprocess(det.take(m), p)
        parts.append(run_split(tr, test, labels, labels, methods, opts))
        print(f"  fold {f}: " + ", ".join(f"{k} {v['cpu_s']:.0f} s CPU" + (f" choice {v['choice']['choice']}" if "choice" in v else "")
                                          for k, v in parts[-1].items()), flush=True)
    return parts


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sim", action="store_true")
    ap.add_argument("--vtp", default=None)
    ap.add_argument("--methods", default="grid,path,auto,auto-nofill")
    ap.add_argument("--json", default=None)
    ap.add_argument("--npz", default=None, help="per-window arrays (prefix)")
    a = ap.parse_args(argv)
    methods = a.methods.split(",")
    opts = {"path_opts": {"split": (0.25, 0.75)}}
    out = {}
    for name, fn in (("sim", (lambda: sim(methods, opts)) if a.sim else None),
                     ("vtp", (lambda: vtp(a.vtp, methods, opts)) if a.vtp else None)):
        if fn is None:
            continue
        parts = fn()
        res = table(parts, methods)
        show(name, res, methods)
        ece = {}
        for m in methods:  # the movement probabilities' ECE (moving windows), window-weighted over the splits
            mv = [p[m]["movement"] for p in parts if p[m]["movement"].get("ece") is not None]
            n = sum(q["n"] for q in mv)
            ece[m] = {k: sum(q[k] * q["n"] for q in mv) / max(n, 1) for k in ("ece", "brier", "accuracy")}
            print(f"  {m} movement ECE {ece[m]['ece']:.3f} Brier {ece[m]['brier']:.3f} accuracy {ece[m]['accuracy']:.3f} (n {n})")
        out[name] = {"places": res, "movement": ece, "choice": [p["auto"]["choice"] for p in parts if "auto" in p],
                     "cpu_s": {m: sum(p[m]["cpu_s"] for p in parts) for m in methods}}
        if a.npz:
            arrs = {f"{m}_{k}_{i}": v for i, p in enumerate(parts) for m in methods for k, v in p[m].items()
                    if isinstance(v, np.ndarray)}
            np.savez_compressed(f"{a.npz}_{name}.npz", **arrs)
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1, default=str) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Benchmark: GP reconstruction of vehicle tracks, tracelab vs scikit-learn.

    python bench/reconstruct.py --tracks 1000

1. Generates vehicle tracks with ``tracelab.synth.simulate.simulate`` (the project's simulator;
   if it is not importable a small generator in this file is used, and the output says
   which) and preprocesses them with ``tracelab.data.detections.prepare`` (start at 0, 3 s
   horizon).
2. scikit-learn: ``GaussianProcessRegressor`` with a custom kernel implementing exactly
   tracelab's model (Wiener velocity + the diffuse start terms sigma_p^2 + sigma_v^2 s s'
   of the default prior + white noise, all driven by the two hyperparameters theta and
   sigma2; the prior mean line is subtracted from the targets), hyperparameters fitted by
   sklearn's L-BFGS-B with restarts, then prediction on the grid.  Timed on a random
   subset of tracks (both dimensions) and scaled linearly to all tracks.
3. tracelab: ``tracelab.method.gp.fit.reconstruct`` (fit + smooth) of all tracks, both
   dimensions, on ``np.linspace(0, 3, 60)``.

Prints the log-likelihood agreement on the subset, then every figure beside its target
(issue 15: fit + smooth of 1000 tracks x 2 dims <= 10 ms, >= 1000x scikit-learn) and the
baselines measured in the same run (scikit-learn, tracelab's numpy backend, the numba
kernels on one thread).  The last line is ``speedup_vs_sklearn: X``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sklearn.gaussian_process import GaussianProcessRegressor  # noqa: E402
from sklearn.gaussian_process.kernels import Hyperparameter, Kernel  # noqa: E402
from threadpoolctl import threadpool_limits  # noqa: E402

from tracelab.data.detections import Detections, prepare  # noqa: E402
from tracelab.method.gp import kernels  # noqa: E402
from tracelab.method.gp import statespace as ss  # noqa: E402
from tracelab.method.gp.fit import SIGMA_FLOOR, reconstruct  # noqa: E402


class WienerVelocityDiffuse(Kernel):
    """tracelab's model as an sklearn kernel on relative times s = t - t1 (column 0).

    k(s, s') = theta K_wv(s, s') + sp2 + sv2 s s'  (+ sigma2 on the diagonal of k(X, X)),
    sp2 = KAPPA (theta D^3/3 + sigma2), sv2 = KAPPA (theta D + sigma2 / D^2).
    """

    def __init__(self, magnitude=1.0, sigma2=0.05, D=1.0, magnitude_bounds=(1e-10, 1e6), sigma2_bounds=(1e-12, 1e4)):
        # ``magnitude`` is tracelab's theta (sklearn reserves ``Kernel.theta``)
        self.magnitude = magnitude
        self.sigma2 = sigma2
        self.D = D
        self.magnitude_bounds = magnitude_bounds
        self.sigma2_bounds = sigma2_bounds

    @property
    def hyperparameter_magnitude(self):
        return Hyperparameter("magnitude", "numeric", self.magnitude_bounds)

    @property
    def hyperparameter_sigma2(self):
        return Hyperparameter("sigma2", "numeric", self.sigma2_bounds)

    def _parts(self, X, Y):
        u, v = X[:, :1], Y[:, :1].T
        up, vp = np.maximum(u, 0.0), np.maximum(v, 0.0)
        mn = np.minimum(up, vp)
        kwv = mn**3 / 3.0 + np.abs(up - vp) * mn**2 / 2.0
        return kwv, u * v

    def __call__(self, X, Y=None, eval_gradient=False):
        X = np.atleast_2d(X)
        same = Y is None
        Y = X if same else np.atleast_2d(Y)
        th, s2, D, k = self.magnitude, self.sigma2, self.D, ss.KAPPA
        kwv, uv = self._parts(X, Y)
        K = th * kwv + k * (th * D**3 / 3 + s2) + k * (th * D + s2 / D**2) * uv
        if same:
            K[np.diag_indices_from(K)] += s2
        if not eval_gradient:
            return K
        if not same:
            raise ValueError("gradient only for k(X, X)")
        g_th = th * (kwv + k * D**3 / 3 + k * D * uv)
        g_s2 = s2 * (k + k * uv / D**2 + np.eye(X.shape[0]))
        return K, np.dstack([g_th, g_s2])

    def diag(self, X):
        s = np.asarray(X)[:, 0]
        sp = np.maximum(s, 0.0)
        th, s2, D, k = self.magnitude, self.sigma2, self.D, ss.KAPPA
        return th * sp**3 / 3 + k * (th * D**3 / 3 + s2) + k * (th * D + s2 / D**2) * s * s

    def is_stationary(self):
        return False


def own_generator(n, seed):
    """Fallback vehicle-like tracks: quarter turns / straight passes at 5-12 m/s."""
    rng = np.random.default_rng(seed)
    T, I, X, Y = [], [], [], []
    for i in range(n):
        m = int(rng.integers(46, 88))
        tt = np.sort(rng.uniform(0, 3.2, m))
        v0, acc = rng.uniform(5, 12), rng.uniform(-1.5, 1.5)
        sarc = v0 * tt + 0.5 * acc * tt**2
        R, kind = rng.uniform(8, 25), rng.integers(3)
        if kind == 0:
            x, y = sarc, np.zeros(m)
        else:
            ang = np.minimum(sarc / R, np.pi / 2)
            sg = 1 if kind == 1 else -1
            x, y = R * np.sin(ang), sg * (R * (1 - np.cos(ang)) + np.maximum(sarc - R * np.pi / 2, 0))
        sd = rng.uniform(0.1, 0.5)
        T.append(tt + rng.uniform(0, 100))
        I.append(np.full(m, str(i)))
        X.append(x + rng.normal(0, sd, m))
        Y.append(y + rng.normal(0, sd, m))
    return Detections.from_arrays(np.concatenate(T), np.concatenate(I), np.concatenate(X), np.concatenate(Y))


def sklearn_fit(t, z, restarts, rng):
    """Fit one series with sklearn; returns (log likelihood, posterior mean on grid)."""
    s = t - t[0]
    D = s[-1] if s[-1] > 0 else 1.0
    slope, icpt = np.polyfit(s, z, 1)
    y = z - (icpt + slope * s)
    spread = np.std(z)
    floor = (SIGMA_FLOOR * (spread if spread > 0 else 1e-9 * max(1.0, abs(z[0])))) ** 2
    kern = WienerVelocityDiffuse(1.0, max(0.05, 10 * floor), D, sigma2_bounds=(floor, 1e4))
    gp = GaussianProcessRegressor(kern, alpha=0.0, optimizer="fmin_l_bfgs_b", n_restarts_optimizer=restarts,
                                  normalize_y=False, random_state=int(rng.integers(2**31)))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        gp.fit(s[:, None], y)
    return gp.log_marginal_likelihood_value_, gp, (icpt, slope)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tracks", type=int, default=1000)
    ap.add_argument("--subset", type=int, default=100, help="tracks timed with sklearn (>= 100)")
    ap.add_argument("--restarts", type=int, default=0, help="sklearn n_restarts_optimizer")
    ap.add_argument("--repeat", type=int, default=5, help="tracelab timing repeats (per backend, per round)")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)

    try:
        from tracelab.synth.simulate import simulate

        det = simulate(n_tracks=a.tracks, seed=a.seed).detections
        gen = "tracelab.synth.simulate.simulate"
    except ImportError:
        det = own_generator(a.tracks, a.seed)
        gen = "bench/reconstruct.py own_generator (tracelab.synth.simulate not importable)"
    tracks, rep = prepare(det)
    B = len(tracks)
    grid = np.linspace(0.0, 3.0, 60)
    print(f"generator: {gen}")
    print(f"tracks after preprocessing: {B} (points per track {tracks.lengths.min()}-{tracks.lengths.max()}, "
          f"median {int(np.median(tracks.lengths))}); report {rep.counts}")

    # tracelab: all tracks, both dimensions; both backends (numba kernels, numpy fallback)
    backends = ["numpy"] + (["numba"] if ss.NUMBA_AVAILABLE else [])
    default = ss.BACKEND
    runs, cpu, thr = {}, {}, {}  # wall, CPU (process_time: all threads), the calling thread's CPU, seconds per call

    def run_tracelab(backend, threads=None, key=None):
        ss.BACKEND = backend
        saved = os.environ.get("TRACELAB_THREADS")
        if threads is not None:
            os.environ["TRACELAB_THREADS"] = str(threads)
        try:
            out, ts, cs, hs = None, [], [], []
            for _ in range(a.repeat):
                t0, c0, h0 = time.perf_counter(), time.process_time(), time.thread_time()
                out = reconstruct(tracks, grid)
                ts.append(time.perf_counter() - t0)
                cs.append(time.process_time() - c0)
                hs.append(time.thread_time() - h0)
        finally:
            ss.BACKEND = default
            if threads is not None:
                if saved is None:
                    os.environ.pop("TRACELAB_THREADS", None)
                else:
                    os.environ["TRACELAB_THREADS"] = saved
        runs.setdefault(key or backend, []).extend(ts)
        cpu.setdefault(key or backend, []).extend(cs)
        thr.setdefault(key or backend, []).extend(hs)
        return out

    t0 = time.perf_counter()
    reconstruct(tracks, grid)
    cold = time.perf_counter() - t0
    kinds = {}  # the compiled kernels: ahead of time and JIT (both on the kernel threads, and on one)
    if default == "numba":
        kinds = {k: kernels.select(k) for k in ("aot", "jit")}
        kinds = {k: v for k, v in kinds.items() if v is not None}
        kernels.select(None)
    compiled_kind = getattr(kernels.compiled(), "kind", "jit") if default == "numba" else "numpy"

    def run_kinds():
        for k in kinds:
            kernels.select(k)
            run_tracelab("numba", key=f"numba {k}")
            run_tracelab("numba", threads=1, key=f"numba {k}, 1 thread")
        kernels.select(None)

    for be in backends:
        rec = run_tracelab(be)
    run_kinds()

    # sklearn on a random subset, scaled linearly
    rng = np.random.default_rng(a.seed + 1)
    sub = np.sort(rng.choice(B, size=min(max(a.subset, 1), B), replace=False))
    ll_sk, ll_tl, dmean = [], [], []
    # one BLAS thread: fastest for these small matrices (threads only add contention)
    with threadpool_limits(1):
        t0, c0 = time.perf_counter(), time.process_time()
        for i in sub:
            t, x, y = tracks.track(i)
            for d, z in enumerate((x, y)):
                ll, gp, (icpt, slope) = sklearn_fit(t, z, a.restarts, rng)
                mu = gp.predict((grid - t[0])[:, None]) + icpt + slope * (grid - t[0])
                ll_sk.append(ll)
                ll_tl.append(rec.loglik[i, d])
                dmean.append(np.max(np.abs(mu - rec.mean[i, d])))
        sk_sub = time.perf_counter() - t0
        sk_cpu = (time.process_time() - c0) * B / len(sub)
    sk_all = sk_sub * B / len(sub)
    rec = run_tracelab(default)  # again after sklearn: the machine may be shared
    run_kinds()
    print(f"tracelab first call in this process ({default} backend, {compiled_kind} kernels; includes loading them): "
          f"{cold * 1e3:.1f} ms")
    for be in runs:
        ts, cs = np.array(runs[be]), np.array(cpu[be])
        print(f"tracelab fit+smooth, {B} tracks x 2 dims ({2 * B} series), {be} backend: median {np.median(ts) * 1e3:.1f} ms, "
              f"min {ts.min() * 1e3:.1f} ms over {ts.size} runs; CPU median {np.median(cs) * 1e3:.1f} ms, "
              f"min {cs.min() * 1e3:.1f} ms")
    tl = float(np.median(runs[default]))
    ll_sk, ll_tl = np.array(ll_sk), np.array(ll_tl)
    diff = ll_tl - ll_sk
    print(f"sklearn GaussianProcessRegressor (n_restarts_optimizer={a.restarts}) on a random subset of "
          f"{len(sub)} tracks x 2 dims (1 BLAS thread): {sk_sub:.2f} s; scaled linearly to {B} tracks: {sk_all:.2f} s")
    print(f"log-likelihood agreement on the subset ({diff.size} series): tracelab >= sklearn - 1e-3 on "
          f"{np.mean(diff >= -1e-3) * 100:.1f}%, median(tracelab - sklearn) = {np.median(diff):.2e}, "
          f"min = {diff.min():.2e}, max = {diff.max():.2e}")
    print(f"posterior mean on the grid, max |tracelab - sklearn| (each at its own fit): median "
          f"{np.median(dmean):.2e}, 99th percentile {np.percentile(dmean, 99):.2e}")
    sk_x = sk_all / tl
    print(f"\nagainst the targets (machine: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}, "
          f"{kernels.n_threads()} kernel threads; every baseline measured in this run):")
    print("  (tracelab: wall median / best of the runs / CPU best / the calling thread's CPU best, which on an idle\n"
          "   machine is the wall time of the threaded runs: the threads split the kernels evenly)")
    print(f"  {'figure':<44} {'measured':>31} {'target':>10}  baseline (same run)")
    row = "  {:<44} {:>31} {:>10}  {}"
    base = f"numpy backend {np.median(runs['numpy']) * 1e3:.1f} ms"

    def fig(key):
        ts, cs, hs = np.array(runs[key]), np.array(cpu[key]), np.array(thr[key])
        return (f"{np.median(ts) * 1e3:.1f} / {ts.min() * 1e3:.1f} / {cs.min() * 1e3:.1f} / {hs.min() * 1e3:.1f} ms",
                float(ts.min()))

    txt, best = fig(default)
    print(row.format(f"fit + smooth, {B} tracks x 2 dims ({default}, {compiled_kind})", txt, "<= 10 ms", base)
          + ("" if best <= 0.010 else "  MISS (best of the runs)"))
    for key in ("numba aot", "numba aot, 1 thread", "numba jit", "numba jit, 1 thread"):
        if key in runs:
            txt, best = fig(key)
            print(row.format(f"  the same, {key[6:]} kernels", txt, "<= 10 ms", base)
                  + ("" if best <= 0.010 else "  MISS (best of the runs)"))
    ok2 = sk_x >= 1000
    print(row.format("speed-up over scikit-learn (wall medians)", f"{sk_x:.0f}x", ">= 1000x",
                     f"scikit-learn {sk_all:.2f} s (scaled)")
          + ("" if ok2 else "  MISS"))
    sk_c = sk_cpu / float(np.min(cpu[default]))
    print(row.format("speed-up over scikit-learn (CPU: sklearn / best)", f"{sk_c:.0f}x", ">= 1000x",
                     f"scikit-learn {sk_cpu:.2f} s CPU (scaled)") + ("" if sk_c >= 1000 else "  MISS"))
    print(f"speedup = sklearn scaled time / tracelab median ({default} backend)"
          + (f"; numpy backend alone: {sk_all / np.median(runs['numpy']):.1f}x" if default != "numpy" else ""))
    print(f"speedup_vs_sklearn: {sk_x:.1f}")


if __name__ == "__main__":
    main()

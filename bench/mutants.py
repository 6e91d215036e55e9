"""Mutation check of the test suite: put small deliberate bugs into a copy of the repository,
run the fast tests on the copy, and print which test caught which bug (issue 17).

    python bench/mutants.py                 # every mutant (slow: ~1 min each on 2 cores)
    python bench/mutants.py --only M01,S01  # a subset
    python bench/mutants.py --list          # the mutants, without running
    python bench/mutants.py --full          # for each mutant, every fast test that fails

A mutant is one textual replacement in one file (it must match exactly once, so a refactoring
that moves the code makes it fail loudly as "not applied" instead of silently testing
nothing). For each mutant the tests named in its ``tests`` list run first (``-m "not slow"``,
stopping after a few failures); if none fails, the whole fast suite runs. The unmutated copy
is checked first: tests that already fail there are deselected (tests/test_layers.py is a
static check of the tree and is not run). Exit status 1 if any mutant survives or cannot be
applied. Not run in CI.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Mutant:
    id: str
    path: str
    old: str
    new: str
    why: str
    tests: tuple[str, ...]


M = Mutant
MUTANTS = [
    # ---------------------------------------------------------------- the GP core
    M("M01", "tracelab/method/gp/statespace.py", "a2 = a + dt * (b + bt) + theta * dt**3 / 3.0",
      "a2 = a + dt * (b + bt) + theta * dt**3 / 2.0", "Kalman prediction: process noise theta dt^3/2",
      ("tests/method/gp/test_statespace.py", "tests/method/test_classify.py")),
    M("M02", "tracelab/method/gp/kernels.py", "g12 = c11 * i12 + fb * i22", "g12 = c11 * i12 - fb * i22",
      "RTS smoother gain: sign of one entry", ("tests/method/gp/test_statespace.py",)),
    M("M03", "tracelab/method/gp/kernels.py", "ld[j] += np.log(prod[j])", "ld[j] += 0.5 * np.log(prod[j])",
      "log-determinant of the profile likelihood halved", ("tests/method/gp/test_statespace.py", "tests/method/gp/test_fit.py")),
    M("M04", "tracelab/method/align/online.py", "wj = r / self.diag_t[j]", "wj = r * self.diag_t[j]",
      "prefix Mahalanobis: multiply by the Cholesky diagonal", ("tests/method/test_classify.py",)),
    M("M05", "tracelab/method/wasserstein.py", "S = M @ S1 @ np.swapaxes(M, -1, -2)", "S = M @ S2 @ np.swapaxes(M, -1, -2)",
      "W2 barycenter of two Gaussians built on the wrong covariance", ("tests/method/test_wasserstein.py",)),
    M("M06", "tracelab/method/cluster.py", "return np.concatenate([v[:, :, 0], v[:, :, -1]], axis=1)",
      "return np.concatenate([v[:, :, 0], v[:, :, 1]], axis=1)", "k-means features: second grid point instead of the last",
      ("tests/method/test_cluster_rules.py", "tests/method/test_stages.py")),
    M("M07", "tracelab/method/align/arc/path.py", "d = np.hypot(pos[:, g, 0] - anchor[:, 0], pos[:, g, 1] - anchor[:, 1])",
      "d = np.abs(pos[:, g, 0] - anchor[:, 0]) + np.abs(pos[:, g, 1] - anchor[:, 1])",
      "arc length: Manhattan instead of Euclidean steps", ("tests/method/align/test_arc.py",)),
    M("M08", "tracelab/method/model.py", 'cov[c] = np.einsum("jdn,jdm->dnm", r, r) / (counts[c] - 1)',
      'cov[c] = np.einsum("jdn,jdm->dnm", r, r) / counts[c]', "empirical covariance divided by J instead of J - 1",
      ("tests/method/test_classify.py", "tests/method/test_stages.py", "tests/method/test_model.py")),
    # ---------------------------------------------------------------- the reported metrics
    M("R01", "tracelab/method/cluster.py", "return hits / max(1, truth.shape[0])", "return 1.0",
      "purity always 1.0", ("tests/method/test_metrics.py", "tests/method/test_cluster_rules.py")),
    M("R02", "tracelab/method/metrics.py", "nxt = np.where(last_wrong >= 0, last_wrong + 1, first_row)",
      "nxt = np.where(last_wrong >= 0, last_wrong, first_row)", "classification time one step early (last_wrong)",
      ("tests/method/test_metrics.py",)),
    M("R03", "tracelab/method/metrics.py", "out[settled] = t[nxt[settled]]", "out[settled] = 0.5 * t[nxt[settled]]",
      "every classification time halved", ("tests/method/test_metrics.py",)),
    M("R04", "tracelab/method/cluster.py", "k = min(kk for kk, v in scores.items() if v >= top - silhouette_tol)",
      "k = max(scores, key=scores.get)", "automatic K without its parsimony rule", ("tests/method/test_cluster_rules.py",)),
    M("R05", "tracelab/method/metrics.py", "from sklearn.metrics import adjusted_rand_score",
      "from sklearn.metrics import rand_score as adjusted_rand_score", "Rand index instead of the adjusted Rand index",
      ("tests/method/test_metrics.py",)),
    M("R06", "tracelab/method/cluster.py", "out[int(c)] = str(vals[np.argmax(cnt)])", "out[int(c)] = str(vals[np.argmin(cnt)])",
      "cluster -> movement map: the least common movement", ("tests/method/test_cluster_rules.py", "tests/method/test_metrics.py")),
    M("R07", "tracelab/method/metrics.py", '"p90": float(np.percentile(v, 90)) if v.size else float("nan"),',
      '"p90": float(np.percentile(fin, 90)) if fin.size else float("nan"),', "p90 over the settled tracks only",
      ("tests/method/test_metrics.py",)),
    M("R08", "tracelab/method/metrics.py", '"median": float(np.median(v)) if v.size else float("nan"),',
      '"median": float(np.mean(v)) if v.size else float("nan"),', "mean reported as the median",
      ("tests/method/test_metrics.py",)),
    M("R09", "tracelab/method/metrics.py",
      "return float(np.mean(map_decisions(final, cluster_to_movement) == np.asarray(truth).astype(str)))",
      "return float(np.mean((map_decisions(final, cluster_to_movement) == np.asarray(truth).astype(str)) | (final < 0)))",
      "final accuracy counts undecided tracks as right", ("tests/method/test_metrics.py",)),
    M("R10", "tracelab/method/metrics.py", "order = np.lexsort((replay.final, replay.t, replay.track))",
      "order = np.lexsort((replay.t, replay.track))", "classification time: final row not sorted after a same-time row",
      ("tests/method/test_metrics.py",)),
    M("C01", "tracelab/pipeline/audit.py", "in95 = (r2 <= R95 * R95) & ok", "in95 = (r2 <= R95) & ok",
      "calibration: radius compared with a squared distance", ("tests/pipeline/test_calibration.py",)),
    M("C02", "tracelab/pipeline/audit.py", "    n = int(ok.sum())\n    in95", "    n = int(ok.size)\n    in95",
      "calibration: invalid grid points counted", ("tests/pipeline/test_calibration.py",)),
    M("C03", "tracelab/pipeline/audit.py", "zy = (traj.values[idx, ty, :] - model.mean[assign, iy, :]) / sd[assign, iy, :]",
      "zy = (traj.values[idx, ty, :] - model.mean[assign, iy, :]) / sd[assign, ix, :]",
      "calibration: the x standard deviation used for y", ("tests/pipeline/test_calibration.py",)),
    # ---------------------------------------------------------------- the decision rule
    M("D01", "tracelab/method/align/online.py", "viol = dist[:, pairs[:, 0]] > thr  # (m, T)",
      "viol = dist[:, pairs[:, 0]] < thr  # (m, T)", "exclusion rule: comparison reversed",
      ("tests/method/test_classify.py", "tests/method/test_stages.py")),
    M("D02", "tracelab/method/align/online.py", "keep_default = has_default & ~excluded[rows, np.maximum(d, 0)]",
      "keep_default = has_default", "exclusion rule: the default cluster is never excluded",
      ("tests/method/test_classify.py", "tests/method/test_stages.py")),
    M("D03", "tracelab/method/align/online.py", "    nearest = np.argmin(dist, axis=1)\n    if rule",
      "    nearest = np.argmax(dist, axis=1)\n    if rule", "nearest-cluster rule takes the farthest",
      ("tests/method/test_classify.py",)),
    # ---------------------------------------------------------------- the session
    M("S01", "tracelab/session/files.py", "    if expect is not None and hash_bytes(data) != expect:\n        return None",
      "    if False and expect is not None and hash_bytes(data) != expect:\n        return None",
      "session: content hash check removed", ("tests/session/test_hashcheck.py", "tests/session/test_directory.py")),
    M("S02", "tracelab/session/directory.py", 'if not rec or rec.get("key") != key:', "if not rec:",
      "session: a stage is valid whatever its key", ("tests/session/test_directory.py",)),
    M("S03", "tracelab/pipeline/params.py", '"params": stage_params(stage, params)}', '"params": {}}',
      "cache key ignores the parameters", ("tests/pipeline/test_run.py", "tests/cli/test_run.py")),
    M("S04", "tracelab/session/directory.py", "fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)",
      "fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)", "session lock shared: two runs may write one session",
      ("tests/session/test_directory.py",)),
    M("S05", "tracelab/session/directory.py", 'if c and c.get("stat") == st:', "if c:",
      "input hash cache never re-reads a changed input", ("tests/session/test_directory.py",)),
    # ---------------------------------------------------------------- ingest
    M("I01", "tracelab/ingest/summary.py", "    return stamp * 1e-9", "    return stamp * 1e-6", "mcap: header stamps read as microseconds",
      ("tests/ingest/test_formats.py", "tests/ingest/test_messages.py")),
    M("I02", "tracelab/ingest/table.py", '_UNIT = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}',
      '_UNIT = {"s": 1.0, "ms": 1e-2, "us": 1e-6, "ns": 1e-9}', "tables: milliseconds scaled by 1e-2",
      ("tests/ingest/test_table.py", "tests/ingest/test_tableio.py")),
    M("I03", "tracelab/ingest/messages.py", "return int(sec) * 1_000_000_000 + int(nsec or 0)",
      "return int(sec) * 1_000_000 + int(nsec or 0)", "ROS stamps: seconds scaled to ms instead of ns",
      ("tests/ingest/test_messages.py", "tests/ingest/test_formats.py")),
    M("I04", "tracelab/ingest/homography.py", "y = (H[1, 0] * u + H[1, 1] * v + H[1, 2]) / w",
      "y = (H[1, 0] * u + H[1, 1] * v + H[1, 2])", "homography: y without the perspective divide",
      ("tests/ingest/test_homography.py", "tests/ingest/test_video.py")),
    M("I05", "tracelab/ingest/associate.py", "ok = cost <= radius[:, None]", "ok = cost <= 0.1 * radius[:, None]",
      "association: gate ten times too small", ("tests/ingest/test_associate.py",)),
]


def _files(root: Path) -> list[str]:
    out = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard"], cwd=root, capture_output=True,
                         text=True, check=True).stdout.split("\n")
    return [f for f in out if f and (root / f).is_file()]


def _copy(root: Path, dest: Path) -> None:
    for f in _files(root):
        d = dest / f
        d.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(root / f, d)


def _pytest(copy: Path, targets, maxfail: int | None, deselect=(), timeout=1200) -> tuple[list[str], float, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(copy)
    env.setdefault("OMP_NUM_THREADS", "1")
    env.setdefault("MPLBACKEND", "Agg")
    env.pop("TRACELAB_DEBUG_HOOK", None)
    cmd = [sys.executable, "-m", "pytest", "-q", "-m", "not slow", "-p", "no:cacheprovider", "-rfE",
           "--ignore=tests/test_layers.py", "-W", "ignore::pytest.PytestUnraisableExceptionWarning"]
    if maxfail:
        cmd += [f"--maxfail={maxfail}"]
    for d in deselect:
        cmd += ["--deselect", d]
    cmd += list(targets)
    t0 = time.perf_counter()
    try:
        p = subprocess.run(cmd, cwd=copy, env=env, capture_output=True, text=True, timeout=timeout)
        text = p.stdout + p.stderr
    except subprocess.TimeoutExpired as e:
        text = (e.stdout or b"").decode(errors="replace") if isinstance(e.stdout, bytes) else (e.stdout or "")
        text += "\nTIMEOUT"
    failed = re.findall(r"^(?:FAILED|ERROR) (\S+)", text, flags=re.M)
    if "TIMEOUT" in text:
        failed.append("(timeout)")
    if not failed and re.search(r"\b(error|errors)\b in ", text.splitlines()[-1] if text.splitlines() else ""):
        failed.append("(collection error)")
    return failed, time.perf_counter() - t0, text


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default=None, help="comma-separated mutant ids")
    ap.add_argument("--list", action="store_true")
    ap.add_argument("--full", action="store_true", help="run the whole fast suite for every mutant, no early stop")
    ap.add_argument("--keep", action="store_true", help="keep the temporary copy")
    a = ap.parse_args(argv)
    todo = [m for m in MUTANTS if a.only is None or m.id in a.only.split(",")]
    if a.list:
        for m in todo:
            print(f"{m.id}  {m.path:40s} {m.why}")
        return 0
    tmp = Path(tempfile.mkdtemp(prefix="tracelab-mutants-"))
    copy = tmp / "repo"
    _copy(ROOT, copy)
    print(f"copy of {ROOT} in {copy}")
    # the unmutated copy: which of the named tests pass there
    named = sorted({t for m in todo for t in m.tests if (copy / t).exists()})
    base_fail, dt, text = _pytest(copy, named, None)
    print(f"baseline: {len(named)} test files, {len(base_fail)} failing ({dt:.0f} s)" + (f": {base_fail}" if base_fail else ""))
    if "tracelab" not in text and not named:
        print("warning: no named tests found")
    rows, bad = [], 0
    for m in todo:
        f = copy / m.path
        src = f.read_text()
        n = src.count(m.old)
        if n != 1:
            rows.append((m, "NOT APPLIED", f"the text to replace occurs {n} times in {m.path}", 0.0))
            bad += 1
            continue
        st = f.stat()
        f.write_text(src.replace(m.old, m.new))
        # a different mtime than the original, so no cached bytecode of either is reused
        os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns + 7_000_000_000))
        try:
            targets = [t for t in m.tests if (copy / t).exists()]
            failed, dt = [], 0.0
            if targets:
                failed, dt, _ = _pytest(copy, targets, None if a.full else 3, base_fail)
            if not failed or a.full:
                rest = ["tests"] if not targets else ["tests"] + [f"--deselect={t}" for t in targets]
                more, dt2, _ = _pytest(copy, rest, None if a.full else 3, base_fail)
                failed += [t for t in more if t not in failed]
                dt += dt2
        finally:
            f.write_text(src)
            os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns))
        if failed:
            rows.append((m, "caught", ", ".join(failed[:4]) + (f" (+{len(failed) - 4})" if len(failed) > 4 else ""), dt))
        else:
            rows.append((m, "SURVIVED", "no fast test failed", dt))
            bad += 1
        r = rows[-1]
        print(f"{m.id}  {r[1]:11s} {dt:5.0f} s  {m.why}\n      by: {r[2]}", flush=True)
    print("\n| id | bug | result | caught by |\n|---|---|---|---|")
    for m, res, by, _ in rows:
        print(f"| {m.id} | {m.why} (`{m.path}`) | {res} | {by} |")
    print(f"\n{len(rows) - bad} of {len(rows)} mutants caught")
    if not a.keep:
        shutil.rmtree(tmp, ignore_errors=True)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())

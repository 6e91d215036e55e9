"""Compact digests of tracelab's outputs, and their comparison (used by tests/test_golden.py and
scripts/golden.py).

A digest keeps, per Parquet column and per ``model.npz`` array: the type, shape, null count
and SHA-256 of the values (exact equality at a glance), and for float data a NaN-mask digest,
min/max/sum, four order-sensitive projections ``sum(w_k * x)`` with fixed positive weights and
16 sampled values. JSON artifacts (reports, ``model.npz``'s meta, the Parquet schema metadata)
are kept whole, minus timing and environment keys, with the repository and output paths
replaced by ``<repo>`` / ``<out>``.

Comparison: ints, strings, bools, shapes, types, NaN positions: exact. Floats: equal within a
relative tolerance ``RTOL`` (plus a tiny absolute ``ATOL`` for values that are zero): exact
digests pass at once; otherwise every projection must agree within the bound implied by
elementwise closeness, ``|sum w (x - x')| <= RTOL * sum w |x| + ATOL * sum w``, and every sample
within ``RTOL``/``ATOL``. A mismatch names the artifact, the column and the size of the
difference.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

RTOL = 1e-9
ATOL = 1e-12
N_PROJ = 4
N_SAMPLES = 16

#: keys dropped from JSON before comparing: wall-clock timings and the environment
DROP_KEYS = {
    "timings_s",
    "simulation_s",
    "seconds",
    "created",
    "updated",
    "finished",
    "last_run",
    "dependencies",
    "versions",
    "hostname",
    "pid",
}


# ------------------------------------------------------------------------------ digests


def _sha(b: bytes) -> str:
    return hashlib.sha256(b).hexdigest()


def _weights(n: int, k: int) -> np.ndarray:
    return np.random.default_rng(1000 + k).uniform(0.5, 1.5, n)


def array_digest(a) -> dict:
    a = np.asarray(a)
    out = {"dtype": a.dtype.str, "shape": list(a.shape)}
    flat = a.reshape(-1)
    if a.dtype.kind == "f":
        x = flat.astype(np.float64)
        nan = ~np.isfinite(x)
        v = np.where(nan, 0.0, x)
        out["sha256"] = _sha(np.ascontiguousarray(x).tobytes())
        out["nonfinite_sha256"] = _sha(np.packbits(nan).tobytes() + x[nan].tobytes())
        out["nonfinite"] = int(nan.sum())
        finite = x[~nan]
        out["min"] = float(finite.min()) if finite.size else None
        out["max"] = float(finite.max()) if finite.size else None
        out["sum"] = float(v.sum())
        out["abs_sum"] = float(np.abs(v).sum())
        out["proj"] = [float(_weights(v.size, k) @ v) for k in range(N_PROJ)]
        out["proj_abs"] = [float(_weights(v.size, k) @ np.abs(v)) for k in range(N_PROJ)]
        out["proj_w"] = [float(_weights(v.size, k).sum()) for k in range(N_PROJ)]
        idx = np.unique(np.linspace(0, max(v.size - 1, 0), min(N_SAMPLES, v.size)).astype(int)) if v.size else []
        out["samples"] = {str(int(i)): (None if nan[i] else float(x[i])) for i in idx}
    elif a.dtype.kind in "biu":
        x = flat.astype(np.int64)
        out["sha256"] = _sha(x.tobytes())
        out["sum"] = int(x.sum()) if x.size else 0
        out["min"] = int(x.min()) if x.size else None
        out["max"] = int(x.max()) if x.size else None
    else:  # strings, objects
        vals = ["\x01None" if v is None else str(v) for v in flat.tolist()]
        out["sha256"] = _sha("\x00".join(vals).encode())
        out["distinct"] = len(set(vals))
        out["first"] = vals[:3]
    return out


def _normalise(o, subs):
    """Drop timing/environment keys, replace paths, parse JSON held in strings."""
    if isinstance(o, dict):
        return {k: _normalise(v, subs) for k, v in o.items() if k not in DROP_KEYS}
    if isinstance(o, list):
        return [_normalise(v, subs) for v in o]
    if isinstance(o, str):
        s = o
        if s[:1] in "{[":
            try:
                return {"__json__": _normalise(json.loads(s), subs)}
            except ValueError:
                pass
        for old, new in subs:
            s = s.replace(old, new)
        return s
    return o


def parquet_digest(path: Path, subs) -> dict:
    t = pq.read_table(path)
    meta = {k.decode(): v.decode() for k, v in (t.schema.metadata or {}).items()}
    meta = {k: _normalise(json.loads(v), subs) if k == "tracelab.meta" else _normalise(v, subs) for k, v in meta.items()}
    cols = {}
    for name in t.column_names:
        col = t[name]
        d = array_digest(col.to_numpy(zero_copy_only=False))
        d["arrow_type"] = str(col.type)
        d["nulls"] = col.null_count
        cols[name] = d
    return {"kind": "parquet", "rows": t.num_rows, "columns": list(t.column_names), "metadata": meta, "data": cols}


def npz_digest(path: Path, subs) -> dict:
    z = np.load(path, allow_pickle=False)
    arrays = {k: array_digest(z[k]) for k in sorted(z.files) if k != "meta"}
    meta = _normalise(json.loads(str(z["meta"])), subs) if "meta" in z.files else None
    return {"kind": "npz", "keys": sorted(z.files), "meta": meta, "data": arrays}


def json_digest(path: Path, subs) -> dict:
    return {"kind": "json", "value": _normalise(json.loads(Path(path).read_text()), subs)}


#: session files not compared: the cache bookkeeping (keys, hashes, timings) and the lock
SKIP_FILES = {"manifest.json", "config.json", ".lock"}


def dir_digest(d: Path, repo: Path) -> dict:
    """Digest of every artifact of a session or replay directory."""
    d, repo = Path(d), Path(repo)
    subs = [(str(repo.resolve()) + "/", "<repo>/"), (str(repo) + "/", "<repo>/"), (str(d.resolve()), "<out>"), (str(d), "<out>")]
    out = {}
    for f in sorted(d.iterdir()):
        if f.name in SKIP_FILES or f.name.startswith(".") or f.is_dir():
            continue
        if f.suffix == ".parquet":
            out[f.name] = parquet_digest(f, subs)
        elif f.suffix == ".npz":
            out[f.name] = npz_digest(f, subs)
        elif f.suffix == ".json":
            out[f.name] = json_digest(f, subs)
    return out


def json_value_digest(obj, repo: Path) -> dict:
    subs = [(str(Path(repo).resolve()) + "/", "<repo>/"), (str(repo) + "/", "<repo>/")]
    return {"kind": "json", "value": _normalise(obj, subs)}


# ------------------------------------------------------------------------------ comparison


def _close(a: float, b: float) -> bool:
    return abs(a - b) <= RTOL * max(abs(a), abs(b)) + ATOL


def compare_json(ref, new, where: str, out: list):
    if isinstance(ref, dict) and isinstance(new, dict):
        for k in sorted(set(ref) | set(new), key=str):
            if k not in new:
                out.append(f"{where}/{k}: missing")
            elif k not in ref:
                out.append(f"{where}/{k}: unexpected new key")
            else:
                compare_json(ref[k], new[k], f"{where}/{k}", out)
    elif isinstance(ref, list) and isinstance(new, list):
        if len(ref) != len(new):
            out.append(f"{where}: length {len(new)} != {len(ref)}")
        else:
            for i, (a, b) in enumerate(zip(ref, new)):
                compare_json(a, b, f"{where}[{i}]", out)
    elif isinstance(ref, float) or isinstance(new, float):
        if isinstance(ref, bool) or isinstance(new, bool) or not isinstance(ref, (int, float)) or not isinstance(new, (int, float)):
            out.append(f"{where}: {new!r} != {ref!r}")
        elif math.isnan(ref) or math.isnan(new):
            if not (math.isnan(ref) and math.isnan(new)):
                out.append(f"{where}: {new!r} != {ref!r}")
        elif not _close(ref, new):
            out.append(f"{where}: {new!r} != {ref!r} (rel diff {abs(new - ref) / max(abs(ref), 1e-300):.3g})")
    elif type(ref) is not type(new) or ref != new:
        out.append(f"{where}: {new!r} != {ref!r}")


def compare_array(ref: dict, new: dict, where: str, out: list):
    for k in ("dtype", "shape", "arrow_type", "nulls"):
        if ref.get(k) != new.get(k):
            out.append(f"{where}: {k} {new.get(k)} != {ref.get(k)}")
            return
    if ref["sha256"] == new["sha256"]:
        return
    if not ref["dtype"][1:2] == "f":
        extra = {k: (new.get(k), ref.get(k)) for k in ("sum", "min", "max", "distinct", "first") if new.get(k) != ref.get(k)}
        out.append(f"{where}: values differ (exact type) {extra}")
        return
    if ref["nonfinite_sha256"] != new["nonfinite_sha256"]:
        out.append(f"{where}: NaN/inf positions differ ({new['nonfinite']} vs {ref['nonfinite']} non-finite)")
        return
    worst = 0.0
    for k in range(N_PROJ):
        bound = RTOL * ref["proj_abs"][k] + ATOL * ref["proj_w"][k]
        d = abs(new["proj"][k] - ref["proj"][k])
        worst = max(worst, d / max(bound, 1e-300))
    bad_samples = []
    for i, a in ref["samples"].items():
        b = new["samples"].get(i)
        if (a is None) != (b is None) or (a is not None and not _close(a, b)):
            bad_samples.append(f"[{i}] {b!r} vs {a!r}")
    if worst > 1.0 or bad_samples:
        scale = max(abs(ref["min"] or 0.0), abs(ref["max"] or 0.0), 1e-300)
        d = max(abs(new["proj"][k] - ref["proj"][k]) / ref["proj_w"][k] for k in range(N_PROJ))
        out.append(
            f"{where}: floats differ beyond rtol {RTOL:g}: projections off by {worst:.3g}x the bound "
            f"(mean |diff| >= {d:.3g}, column scale {scale:.3g}; sum {new['sum']!r} vs {ref['sum']!r}; "
            f"min {new['min']!r} vs {ref['min']!r}; max {new['max']!r} vs {ref['max']!r})"
            + (f"; samples {', '.join(bad_samples[:4])}" if bad_samples else "")
        )


def compare_artifact(ref: dict, new: dict, name: str) -> list[str]:
    out: list[str] = []
    if ref["kind"] != new["kind"]:
        return [f"{name}: kind {new['kind']} != {ref['kind']}"]
    if ref["kind"] == "json":
        compare_json(ref["value"], new["value"], name, out)
        return out
    if ref["kind"] == "parquet":
        if ref["columns"] != new["columns"]:
            return [f"{name}: columns {new['columns']} != {ref['columns']}"]
        if ref["rows"] != new["rows"]:
            return [f"{name}: {new['rows']} rows != {ref['rows']}"]
        compare_json(ref["metadata"], new["metadata"], f"{name}:schema-metadata", out)
    else:
        if ref["keys"] != new["keys"]:
            return [f"{name}: keys {new['keys']} != {ref['keys']}"]
        compare_json(ref["meta"], new["meta"], f"{name}:meta", out)
    for col in ref["data"]:
        compare_array(ref["data"][col], new["data"][col], f"{name}:{col}", out)
    return out


def compare_dirs(ref: dict, new: dict) -> list[str]:
    out = []
    for name in sorted(set(ref) | set(new)):
        if name not in new:
            out.append(f"{name}: missing")
        elif name not in ref:
            out.append(f"{name}: new artifact not in the reference")
        else:
            out += compare_artifact(ref[name], new[name], name)
    return out


# ------------------------------------------------------------------------------ the runs

#: (name, argv after ``python -m tracelab``, output) of the reference runs; ``{out}`` is the
#: working directory, ``{repo}`` the repository root (the reference was made with absolute
#: paths, which the artifacts record); commands run from the repository root
RUNS = [
    ("sess_arc", ["run", "{repo}/sample_logs/intersection.mcap", "--along", "arc", "--session", "{out}/sess_arc"], "dir"),
    ("sess_time", ["run", "{repo}/sample_logs/intersection.mcap", "--along", "time", "--session", "{out}/sess_time"], "dir"),
    ("eval", ["evaluate", "--approaches", "1", "--seed", "0", "--json"], "stdout"),
    ("replay_arc", ["classify", "{repo}/sample_logs/small.mcap", "--model", "{out}/sess_arc", "--out", "{out}/replay_arc"], "dir"),
    ("replay_time", ["classify", "{repo}/sample_logs/small.mcap", "--model", "{out}/sess_time", "--out", "{out}/replay_time"], "dir"),
]

GOLDEN_DIR = Path(__file__).resolve().parent / "golden"


def produce(repo: Path, out: Path, names=None, env=None) -> dict:
    """Run the reference commands with the tracelab importable from ``env`` (default: this
    process's environment) and return ``{name: digest}``."""
    import os
    import subprocess
    import sys

    env = dict(os.environ if env is None else env)
    env.setdefault("MPLBACKEND", "Agg")
    res = {}
    for name, argv, kind in RUNS:
        if names is not None and name not in names:
            continue
        args = [a.format(out=out, repo=repo) for a in argv]
        p = subprocess.run(
            [sys.executable, "-m", "tracelab", *args], cwd=repo, env=env, capture_output=True, text=True
        )
        if p.returncode != 0:
            raise RuntimeError(f"tracelab {' '.join(args)} failed ({p.returncode}):\n{p.stderr[-3000:]}")
        if kind == "dir":
            res[name] = dir_digest(out / name, repo)
        else:
            res[name] = {"eval.json": json_value_digest(json.loads(p.stdout), repo)}
    return res


def from_reference_dir(ref: Path, repo: Path) -> dict:
    """Digests of artifacts made earlier (``/work/golden`` layout: sess_arc/, eval.json, ...)."""
    res = {}
    for name, _, kind in RUNS:
        if kind == "dir":
            res[name] = dir_digest(ref / name, repo)
        else:
            res[name] = {"eval.json": json_value_digest(json.loads((ref / "eval.json").read_text()), repo)}
    return res


def write(digests: dict, where: Path = GOLDEN_DIR):
    where.mkdir(parents=True, exist_ok=True)
    for name, d in digests.items():
        (where / f"{name}.json").write_text(json.dumps(d, indent=1, sort_keys=True) + "\n")


def load(where: Path = GOLDEN_DIR) -> dict:
    return {name: json.loads((where / f"{name}.json").read_text()) for name, _, _ in RUNS}

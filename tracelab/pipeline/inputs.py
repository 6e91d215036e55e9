"""The inputs of a run: which logs (or the bundled sample, or a simulated set), their
identity (content hash), and their detections streamed chunk by chunk.

Without test logs, a deterministic fraction ``holdout`` of the kept tracks is held out for
testing, chosen by a hash of (source, track_id) (:func:`holdout_mask`: independent of order
and of the other tracks; 0 disables it).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tracelab import ingest
from tracelab.data.detections import Detections, Tracks
from tracelab.errors import InputError
from tracelab.ingest.tableio import find_labels
from tracelab.synth.simulate import simulate

__all__ = ["Input", "InputStream", "SAMPLE_STEM", "sample_logs", "resolve_inputs", "read_input", "holdout_mask",
           "track_keys", "concat_tracks"]

SAMPLE_STEM = "intersection"
_SAMPLE_SUFFIXES = (".parquet", ".csv", ".mcap", ".bag", ".db3", ".csv.gz")
#: the in-memory training set when there is neither a log nor the bundled sample
_SIMULATED = {"n_tracks": 1000, "seed": 0, "approaches": 1, "realistic": False}


@dataclass
class Input:
    role: str  # "train" or "test"
    path: Path | None  # None for the in-memory simulated sample
    label: str  # the source name given to rows without one
    blake2b: str
    size: int
    simulated: dict | None = None

    def to_dict(self) -> dict:
        d = {"role": self.role, "path": str(self.path) if self.path else None, "source": self.label,
             "size": self.size, "blake2b": self.blake2b}
        if self.simulated:
            d["simulated"] = self.simulated
        return d


def sample_logs() -> Path | None:
    """The bundled sample log (``sample_logs/intersection.*`` next to the package), if any."""
    d = Path(__file__).resolve().parents[2] / "sample_logs"
    for suf in _SAMPLE_SUFFIXES:
        p = d / f"{SAMPLE_STEM}{suf}"
        if p.exists():
            return p
    if d.is_dir():
        for p in sorted(d.glob(f"{SAMPLE_STEM}.*")):
            if not p.name.endswith(".labels.csv"):
                return p
    return None


def resolve_inputs(sess, logs, test) -> tuple[list[Input], list[str]]:
    """The :class:`Input` of every log (hashed through the session's cache) and the notes
    to print (no log given: the bundled sample, else a simulated set)."""
    notes = []
    out: list[Input] = []
    if not logs:
        sample = sample_logs()
        if sample is not None:
            notes.append(f"no log given: running on the bundled sample {sample}")
            logs = [sample]
        else:
            sim = dict(_SIMULATED)
            notes.append("no log given and no bundled sample found: simulating 1000 tracks (paper set-up, seed 0) in memory")
            h = hashlib.blake2b(json.dumps(sim, sort_keys=True).encode(), digest_size=32).hexdigest()
            out.append(Input("train", None, "simulated", h, 0, sim))
    every = [Path(p) for p in list(logs) + list(test)]
    for path in every:
        if not path.exists():
            raise InputError(f"{path}: no such file or directory")
    labels = ingest.source_labels(every)
    for role, paths in (("train", logs), ("test", test)):
        for raw in paths:
            path = Path(raw)
            label = labels[str(path)]
            size = path.stat().st_size if path.is_file() else sum(f.stat().st_size for f in path.rglob("*") if f.is_file())
            out.append(Input(role, path, label, sess.input_hash(path), size))
    return out, notes


class InputStream:
    """Detections chunks of one input, every row's source set (rows without one get the
    input's name); after iteration, ``summary`` (the importer's) and ``labels``
    (``{track_id: movement}`` from the ground-truth sidecar, or None)."""

    def __init__(self, inp: Input, options: dict):
        self.inp, self.options = inp, options
        self.summary: dict = {}
        self.labels: dict | None = None

    def __iter__(self):
        inp = self.inp
        if inp.simulated is not None:
            sim = simulate(**inp.simulated)
            det = sim.detections
            self.summary = {"inputs": [{"path": None, "format": "simulated"}], "messages_read": 0, "detections": len(det),
                            "topics": {inp.label: {"topic": "", "type": "simulated", "messages": 0, "detections": len(det)}}}
            self.labels = sim.labels
            yield self._fill(det)
            return
        stream = ingest.iter_chunks(inp.path, **self.options)
        for det in stream:
            yield self._fill(det)
        self.summary = stream.summary
        self.labels = find_labels(inp.path)

    def _fill(self, det):
        if not len(det):
            return det
        src = det.source
        empty = np.asarray(src == "", dtype=bool)
        if empty.any():
            src = src.copy()
            src[empty] = self.inp.label
        name = self.inp.path.name if self.inp.path is not None else None
        if name is not None and self.inp.label != name:
            # another input has the same file name: the importer's "<name>[:topic]" sources
            # would merge their tracks; use the disambiguated label instead
            u = np.unique(src)
            ren = {v: self.inp.label + v[len(name):] for v in u.tolist() if v == name or v.startswith(name + ":")}
            if ren:
                src = np.array([ren.get(v, v) for v in src.tolist()], dtype=object)
        if src is not det.source:
            det = Detections(det.t, det.track_id, det.x, det.y, src)
        return det


def read_input(inp: Input, options: dict):
    """(Detections of the whole input, ingest summary, labels {track_id: movement})."""
    stream = InputStream(inp, options)
    det = Detections.concat(list(stream))
    return det, stream.summary, stream.labels


def holdout_mask(source, track_id, fraction: float) -> np.ndarray:
    """True for the tracks held out for testing: a hash of (source, track_id) mapped to
    [0, 1) below ``fraction``. Deterministic and independent of the other tracks."""
    if fraction <= 0:
        return np.zeros(len(source), dtype=bool)
    u = np.array([
        int.from_bytes(hashlib.blake2b(f"{s}\x1f{i}".encode(), digest_size=8).digest(), "little") / 2.0**64
        for s, i in zip(source, track_id)
    ])
    return u < fraction


def track_keys(det) -> set[tuple[str, str]]:
    """The (source, track_id) pairs of a detections chunk."""
    if not len(det):
        return set()
    if "source" in det.factorized and "track_id" in det.factorized:  # the reader's codes: the distinct pairs of them
        (cs, us), (ct, ut) = det.factorized["source"], det.factorized["track_id"]
        pair, m = cs * np.int64(len(ut)) + ct, len(us) * len(ut)
        pair = np.flatnonzero(np.bincount(pair, minlength=m)) if m <= 4 * pair.size + 1024 else np.unique(pair)
        return {(str(s), str(i)) for s, i in zip(us[pair // len(ut)].tolist(), ut[pair % len(ut)].tolist())}
    # the distinct pairs by hashing the row values, then each made a str once
    return {(str(s), str(i)) for s, i in set(zip(det.source.tolist(), det.track_id.tolist()))}


def concat_tracks(parts) -> Tracks:
    offs, base = [np.zeros(1, dtype=np.int64)], 0
    for p in parts:
        offs.append(p.offsets[1:] + base)
        base += int(p.offsets[-1])
    cat = lambda n: np.concatenate([getattr(p, n) for p in parts])  # noqa: E731
    return Tracks(cat("t"), cat("x"), cat("y"), np.concatenate(offs), cat("source"), cat("track_id"), cat("t0"))

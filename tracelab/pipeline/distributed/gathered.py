"""What the client of a distributed run keeps of what its tasks return, compactly
(:mod:`tracelab.pipeline.distributed.driver`): the global track order computed without
building string keys, the labels' digest fed in pieces, and the reconstructed batches'
summaries folded into one array per quantity as they come in. The client's memory per track
is what bounds the size of a run (issue 12: a million tracks in less than 1 GB)."""

from __future__ import annotations

import hashlib

import numpy as np

from tracelab.method.modelstats import blocks

__all__ = ["Batches", "GROUP_PARTS", "block_groups", "block_pieces", "key_order", "labels_digest", "part_hashes", "sources_of"]


def part_hashes(sess) -> dict:
    """The content hash of each tracks partition (the preprocess stage's parts) by index."""
    return {q["index"]: q["artifacts"][1]["blake2b"] for q in sess.stage("preprocess")["partitions"]}


def sources_of(hashes: dict, rows: np.ndarray) -> str:
    """The hashes (of :func:`part_hashes`) of the partitions that ``rows`` (partition, index)
    come from, joined: what a cache key of work on those rows covers of its inputs."""
    return "\x1f".join(hashes[q] for q in np.unique(rows[:, 0]).tolist())


def block_pieces(bounds: np.ndarray) -> list[tuple[int, int, list]]:
    """The blocks of the training order (:func:`tracelab.method.modelstats.blocks`) over the
    reconstructed batches whose training trajectories start at ``bounds`` (nb + 1,):
    ``[(start, stop, [(batch, local start, local stop), ...])]``, each block's rows in the
    batches' part files, in order. The model's moments and the predictor's regime moments
    are reduced over these blocks, as a single process reduces the same blocks."""
    nb = len(bounds) - 1
    out = []
    for a, z in blocks(int(bounds[-1])):
        lo_b = int(np.searchsorted(bounds, a, side="right")) - 1
        hi_b = int(np.searchsorted(bounds, z, side="left"))
        out.append((a, z, [(b, int(max(a, bounds[b]) - bounds[b]), int(min(z, bounds[b + 1]) - bounds[b]))
                           for b in range(max(lo_b, 0), min(hi_b, nb)) if bounds[b] < z and bounds[b + 1] > a]))
    return out


#: trajectory parts whose blocks one task of :func:`block_groups` reduces
GROUP_PARTS = 4


def block_groups(bounds: np.ndarray, parts: int | None = None) -> list[list[tuple[int, int, list]]]:
    """:func:`block_pieces` in groups of consecutive blocks, one task each: the blocks that
    start in the same ``parts`` (default :data:`GROUP_PARTS`) consecutive trajectory parts,
    so that a task reads each of its parts once (and one more part at most: the last block's
    end) instead of each block reading its one or two."""
    per = int(parts or GROUP_PARTS)
    out: list = []
    last = None
    for blk in block_pieces(bounds):
        g = blk[2][0][0] // per if blk[2] else -1
        if g != last:
            out.append([])
            last = g
        out[-1].append(blk)
    return out


class Batches:
    """What the client keeps of the reconstructed batches' summaries (:func:`.tasks.batch_summary`),
    folded in batch order as they come in: per training track its features, hyperparameters,
    first grid values and the alignment's attach inputs, each one array over the batches
    (:meth:`close`: one copy, the pieces dropped); per batch its count of training tracks and
    its posterior variances' order statistics; the grid, dimensions and fitted state once
    (the same in every batch); per track its row and split."""

    PER_TRACK = ("features", "theta", "sigma2", "head")

    def __init__(self):
        self.pieces: dict[str, list] = {f: [] for f in self.PER_TRACK + ("split", "rows")}
        self.attach_pieces: dict[str, list] = {}
        self.ntr: list[int] = []
        self.var: list = []
        self.counts: list[dict] = []
        self.dropped: list = []
        self.n = 0
        self.grid = self.dims = self.extra = None

    def add(self, r: dict, rows: np.ndarray) -> None:
        if self.grid is None:
            self.grid, self.dims, self.extra = r["grid"], r["dims"], dict(r["extra"])
        for f in self.PER_TRACK + ("split",):
            self.pieces[f].append(r[f])
        self.pieces["rows"].append(rows[r["pos"]])  # the rows of the reconstructed tracks, in the trajectories' order
        for k, v in r["attach"].items():
            self.attach_pieces.setdefault(k, []).append(v)
        self.ntr.append(int(len(r["features"])))
        self.var.append(r["var"])
        self.n += int(r["n"])
        self.counts.append(r["counts"])
        self.dropped.extend(r["dropped"])

    def close(self) -> None:
        for f, lst in self.pieces.items():
            setattr(self, f, np.concatenate(lst) if lst else np.zeros(0))
            lst.clear()
        self.attach = {}
        for k, lst in self.attach_pieces.items():
            self.attach[k] = np.concatenate(lst)
            lst.clear()
        del self.pieces, self.attach_pieces


def key_order(source: np.ndarray, track_id: np.ndarray, dups: bool = False):
    """The order of (source, track id) pairs sorted as tuples: the stable order of the keys
    ``source + "\\x1f" + track_id`` (as the single-process run sorts them), computed without
    building them (a track costs its track id's characters, not its key's three copies):
    by the rank of its source's ``source + "\\x1f"`` (a handful of distinct sources), then by
    track id. ``dups``: also return, for each pair after the first in that order, whether it
    equals the one before it."""
    n = source.size
    if n == 0:
        return (np.zeros(0, dtype=np.int64), np.zeros(0, dtype=bool)) if dups else np.zeros(0, dtype=np.int64)
    uniq = sorted(set(source.tolist()), key=str)
    if any("\x1f" in str(u) for u in uniq):  # a source holding the separator: compare the keys themselves
        key = np.char.add(np.char.add(source.astype(str), "\x1f"), track_id.astype(str))
        o = np.argsort(key, kind="stable")
        return (o, key[o][1:] == key[o][:-1]) if dups else o
    rank = np.empty(len(uniq), dtype=np.int64)
    rank[np.argsort(np.array([f"{u}\x1f" for u in uniq]), kind="stable")] = np.arange(len(uniq))
    of = dict(zip(uniq, rank.tolist()))
    code = np.fromiter((of[v] for v in source.tolist()), dtype=np.int64, count=n)
    t = track_id.astype(str)
    o = np.argsort(t, kind="stable")
    o = o[np.argsort(code[o], kind="stable")]
    if not dups:
        return o
    co, to = code[o], t[o]
    return o, (co[1:] == co[:-1]) & (to[1:] == to[:-1])


def labels_digest(source: np.ndarray, track_id: np.ndarray, movement: np.ndarray, chunk: int = 1 << 16) -> str:
    """``digest("\\x1e".join(f"{s}\\x1f{i}\\x1f{m}" ...))`` of the labelled training tracks (in
    the order given), fed to the hash in pieces (the joined text of a million tracks is not
    built whole): the same value."""
    h = hashlib.blake2b(digest_size=32)
    h.update(b"s")
    for a in range(0, source.size, chunk):
        z = slice(a, a + chunk)
        text = "\x1e".join(f"{x}\x1f{y}\x1f{m}" for x, y, m in zip(source[z].tolist(), track_id[z].tolist(),
                                                                   movement[z].tolist()))
        h.update(("\x1e" + text if a else text).encode())
    return h.hexdigest()

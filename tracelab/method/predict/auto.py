"""The ``auto`` prediction method (issue 16, docs/method.md §31): per track and step, the
grid method's or the path method's prediction, by where the vehicle is.

:class:`Hybrid` holds two predictors of one model, one of each method, each with its own
options and calibration (``auto={"grid": {...}, "path": {...}, "choice": ...}``; what the
two methods share is given once), feeds both every observation and, at each prediction,
takes each track's modes, weights, positions, covariances and movement probabilities from
the method its *place* names: ``choice`` holds one method per place of :data:`PLACES`
(where the vehicle is relative to the gate, from the Kalman filter's position and
velocity, :func:`place_of`); with ``fill`` (the default) a track whose chosen method's most
probable mode has no position at the longest horizon (the grid method past its model) takes
the other method's prediction where that has one. The choice is fitted on held-out training
windows (:func:`tracelab.method.predict.heldout.fit_choice`): nothing of it is set by hand.
Without a choice every place takes the grid method (the default method's predictions).

The two predictors run the same classifier on the same observations, so their Kalman
filters, decisions and constant-velocity predictions are identical; each keeps its own
(numpy or compiled) step, so the hybrid's predictions are, window by window, those of one
of the two methods alone.
"""

from __future__ import annotations

import numpy as np

from tracelab.errors import UsageError

__all__ = ["INNER", "METHODS", "PLACES", "Hybrid", "Stepping", "choice_codes", "place_of"]

#: the places (as :mod:`tracelab.experiments.preddiag`): outside the gate coming in, inside
#: it coming in, near the centre, inside going out, outside going out
PLACES = ("approach_out", "approach", "inside", "exit", "exit_out")
#: "near the centre": within this share of the gate's radius (the breakdown's split)
INNER = 0.4
METHODS = ("grid", "path")
#: the options only the path method reads (left out of the grid predictor's)
PATH_ONLY = ("members", "path_weights", "path_reach", "path_opts", "path_standing")
#: the options only the grid method reads (left out of the path predictor's)
GRID_ONLY = ("regimes", "components", "joint")


def place_of(pos: np.ndarray, vel: np.ndarray, centre, radius, inner: float = INNER) -> np.ndarray:
    """(m,) index into :data:`PLACES` of each vehicle at filtered position ``pos`` (m, 2) with
    velocity ``vel`` (m, 2), for a gate of ``centre`` and ``radius``: coming in when its
    velocity points nearer the centre; no gate (``centre`` None): every vehicle ``approach``."""
    m = pos.shape[0]
    if centre is None or radius is None or not np.isfinite(radius):
        return np.ones(m, dtype=np.int64)
    rel = pos - np.asarray(centre, dtype=np.float64)[None]
    r = np.hypot(rel[:, 0], rel[:, 1])
    coming = np.sum(rel * vel, axis=1) < 0
    out = np.where(coming, 1, 3)
    out = np.where(r < inner * radius, 2, out)
    return np.where(r > radius, np.where(coming, 0, 4), out).astype(np.int64)


def choice_codes(choice) -> np.ndarray:
    """(len(PLACES),) method index (into :data:`METHODS`) of ``choice``: None (the grid method
    everywhere), a dict place -> method or a sequence of method names or indices."""
    if choice is None:
        return np.zeros(len(PLACES), dtype=np.int64)
    if isinstance(choice, dict):
        bad = set(choice) - set(PLACES)
        if bad:
            raise UsageError(f"auto choice: unknown place {sorted(bad)[0]!r} (places: {', '.join(PLACES)})")
        choice = [choice.get(p, "grid") for p in PLACES]
    out = []
    for c in choice:
        if isinstance(c, str):
            if c not in METHODS:
                raise UsageError(f"auto choice: method must be 'grid' or 'path', not {c!r}")
            c = METHODS.index(c)
        out.append(int(c))
    if len(out) != len(PLACES) or any(c not in (0, 1) for c in out):
        raise UsageError(f"auto choice: one method per place ({', '.join(PLACES)})")
    return np.asarray(out, dtype=np.int64)


def _gate(model):
    g = model.arc.gate if model.arc is not None else None
    return (None, None) if g is None or g.centre is None else (g.centre, g.radius)


class Stepping:
    """``step``: feed one observation of each track of ``idx`` (``observe``) and predict them
    all (``predict``, timed in ``timing["prediction"]`` by ``clock``): shared by
    :class:`tracelab.method.predict.predictor.Predictor` and :class:`Hybrid`."""

    def step(self, idx, t, x, y):
        t = np.ascontiguousarray(t, dtype=np.float64)
        dec = self.observe(idx, t, x, y)
        t1 = self.clock()
        out = self.predict(idx, t, dec)
        self.timing["prediction"] += self.clock() - t1
        return out


class Hybrid(Stepping):
    """Grid or path prediction per track by place (module docstring); built by
    ``Predictor(model, horizons, method="auto", ...)`` through ``make(**options)``, which
    builds a predictor of one method with the given options."""

    def __init__(self, make, kw: dict):
        kw = dict(kw)
        kw.pop("method", None)
        auto = dict(kw.pop("auto", None) or {})
        bad = set(auto) - {"grid", "path", "choice", "fill"}
        if bad:
            raise UsageError(f"auto: unknown key {sorted(bad)[0]!r} (grid, path, choice, fill)")
        self.choice = choice_codes(auto.get("choice"))
        self.fill = bool(auto.get("fill", True))
        g_kw = {k: v for k, v in kw.items() if k not in PATH_ONLY}
        p_kw = {k: v for k, v in kw.items() if k not in GRID_ONLY}
        self.subs = (make(**{**g_kw, **dict(auto.get("grid") or {}), "method": "grid"}),
                     make(**{**p_kw, **dict(auto.get("path") or {}), "method": "path"}))
        g = self.subs[0]
        self.model, self.tau, self.M, self.arc = g.model, g.tau, g.M, g.arc
        self.centre, self.radius = _gate(g.model)
        self.path = self.subs[1].path
        self.last_methods = None  # (m,) the method (index into METHODS) of each track of the last predict

    # the timing and clock of the pair (a benchmark sets the clock, reads the sums): the
    # classification is the grid predictor's classifier; the path predictor's classifier,
    # there only to predict, counts as prediction
    @property
    def timing(self) -> dict:
        a, b = (s.timing for s in self.subs)
        return _Timing(self, {"classification": a["classification"], "prediction": a["prediction"] + b["prediction"] + b["classification"],
                              "steps": a["steps"]})

    @property
    def clock(self):
        return self.subs[0].clock

    @clock.setter
    def clock(self, fn) -> None:
        for s in self.subs:
            s.clock = fn

    def observe(self, idx, t, x, y) -> np.ndarray:
        dec = self.subs[0].observe(idx, t, x, y)
        self.subs[1].observe(idx, t, x, y)
        return dec

    def places(self, idx) -> np.ndarray:
        """(m,) place of each track of ``idx`` now (:func:`place_of`)."""
        p_now, _, vel, _ = self.subs[0].kalman_state(np.asarray(idx, dtype=np.int64))
        return place_of(p_now, vel, self.centre, self.radius)

    def methods(self, idx) -> np.ndarray:
        """(m,) method (index into :data:`METHODS`) each track of ``idx`` is predicted by now."""
        return self.choice[self.places(idx)]

    def predict(self, idx, t, decision=None):
        """Each track's prediction by the method its place names (:meth:`methods`); with
        ``fill``, a track whose most probable mode has no position at the longest horizon
        (the grid method past its model, ``beyond_model``) takes the other method's
        prediction when that has one there."""
        idx = np.asarray(idx, dtype=np.int64)
        t = np.asarray(t, dtype=np.float64)
        dec = None if decision is None else np.asarray(decision)
        use = self.methods(idx)
        got = [None, None]
        for k, s in enumerate(self.subs):
            rows = np.flatnonzero(use == k)
            if rows.size:
                got[k] = (rows, s.predict(idx[rows], t[rows], None if dec is None else dec[rows]))
        if self.fill:
            for k in (0, 1):
                if got[k] is None:
                    continue
                rows, pr = got[k]
                none = ~np.isfinite(pr.mean[np.arange(rows.size), np.argmax(pr.weight, axis=1), -1, 0])
                if none.any():
                    r2 = rows[none]
                    alt = self.subs[1 - k].predict(idx[r2], t[r2], None if dec is None else dec[r2])
                    ok = np.isfinite(alt.mean[np.arange(r2.size), np.argmax(alt.weight, axis=1), -1, 0])
                    use[r2[ok]] = 1 - k
                    got.append((r2[ok], _take(alt, ok)))
        done = [g for g in got if g is not None]
        self.last_methods = use
        if len(done) == 1 and done[0][0].size == idx.size:
            return done[0][1]
        out = _empty(done[0][1], idx.size)
        if any(pr.slice is not None for _, pr in done):  # sub-modes (submodes.py): their slices, 0 where a method split none
            out.slice = np.zeros(out.weight.shape, dtype=np.int8)
        for rows, pr in done:  # (the filled rows last: they overwrite)
            for f in _FIELDS:
                getattr(out, f)[rows] = getattr(pr, f)
            if out.slice is not None:
                out.slice[rows] = 0 if pr.slice is None else pr.slice
        out.track, out.t = idx, t
        return out

    def posterior(self, idx, t=None) -> np.ndarray:
        idx = np.asarray(idx, dtype=np.int64)
        use = self.methods(idx)
        out = None
        for k, s in enumerate(self.subs):
            rows = np.flatnonzero(use == k)
            if rows.size:
                p = s.posterior(idx[rows], None if t is None else np.asarray(t)[rows])
                p = p[:, : self.model.k] if k == 1 else p
                if k == 0 and s.C != s.model.k:  # regime components summed per cluster
                    p = np.stack([np.sum(p[:, s.comp_cluster == c], axis=1) for c in range(s.model.k)], axis=1)
                if out is None:
                    out = np.full((idx.size, self.model.k), np.nan)
                out[rows] = p
        return np.full((0, self.model.k), np.nan) if out is None else out

    def cv(self, idx):
        return self.subs[0].cv(idx)

    def kalman_state(self, idx):
        return self.subs[0].kalman_state(idx)

    def is_standing(self, idx) -> np.ndarray:
        return self.subs[0].is_standing(idx)

    def finish(self, idx) -> None:
        for s in self.subs:
            s.finish(idx)


class _Timing(dict):
    """The pair's timing sums; a key set on it (``timing["prediction"] += dt``, as a replay
    does) adds the change to the grid predictor's own."""

    def __init__(self, owner, d):
        super().__init__(d)
        self.owner = owner

    def __setitem__(self, k, v):
        self.owner.subs[0].timing[k] += v - self[k]
        super().__setitem__(k, v)


_FIELDS = ("movement", "weight", "mean", "cov", "status", "posterior", "standing", "decision")


def _take(pr, sel):
    """The rows ``sel`` of a :class:`Prediction`."""
    return type(pr)(pr.track[sel], pr.t[sel], pr.horizons, **{f: getattr(pr, f)[sel] for f in _FIELDS},
                    slice=None if pr.slice is None else pr.slice[sel])


def _empty(pr, m: int):
    """A :class:`Prediction` like ``pr`` for ``m`` tracks (to be filled row by row)."""
    new = {f: np.zeros((m,) + getattr(pr, f).shape[1:], dtype=getattr(pr, f).dtype) for f in _FIELDS}
    return type(pr)(pr.track, pr.t, pr.horizons, **new)

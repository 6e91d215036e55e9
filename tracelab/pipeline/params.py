"""The run's parameters and cache keys: :data:`RUN_DEFAULTS` (defined in
:mod:`tracelab.defaults`, which imports nothing, for the help paths), the stages and the method
parameters each uses, and the key a stage is cached under.

The cache key of a stage is a hash of the content hashes of its inputs, the parameters that
stage uses (:data:`STAGE_PARAMS`; a parameter not listed there counts for every stage from
preprocessing on), the artifact schema versions and the tracelab version.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import numpy as np

from tracelab.data.params import Params
from tracelab.defaults import RUN_DEFAULTS
from tracelab.errors import ModelError, UsageError
from tracelab.method.model import load_model
from tracelab.session.directory import Session, is_session
from tracelab.session.files import hash_file
from tracelab.session.tables import VERSIONS
from tracelab.session.templates import read_templates, templates_artifact
from tracelab.version import __version__

__all__ = ["RUN_DEFAULTS", "STAGES", "STAGE_PARAMS", "ARC_PARAMS", "TEMPLATES_KEY", "NO_REFERENCE_TEMPLATES", "param_fields", "param_dict",
           "reference_gate", "gate_templates",
           "resolve_params", "stage_params", "stage_key", "digest"]

STAGES = ("ingest", "preprocess", "reconstruct", "cluster", "model", "classify", "evaluate")
#: the method parameters each stage uses (stages.Params fields)
STAGE_PARAMS = {
    "ingest": (),
    "preprocess": ("along", "horizon", "min_duration", "max_duration", "nonfinite"),
    "reconstruct": ("along", "horizon", "rate"),
    "cluster": ("k", "k_min", "k_max", "seed"),
    "model": ("jitter", "default_cluster"),
    "classify": ("rule",),
    "predict": ("rule",),  # not in STAGES: tracelab run adds it after classify unless predictions are off
    "evaluate": (),
}
#: parameters of the arc-length grid only: they count (for reconstruct) when along="arc"
#: the key of a frozen gate's JSON naming the reference run's alignment templates
TEMPLATES_KEY = "templates"
#: said by a run frozen to a reference that kept no alignment templates
NO_REFERENCE_TEMPLATES = ("--gate: the reference kept no alignment templates (a model file outside its session, or a "
                          "session from an older tracelab), so tracks first seen inside the gate are aligned to the "
                          "gated tracks of their own batch; give --gate a session run with this tracelab to align them alike")
ARC_PARAMS = ("gate", "gate_radius", "arc_length", "arc_factor", "arc_n")


def param_fields() -> list[tuple[str, str, object]]:
    """``(name, annotation, default)`` of every :class:`tracelab.method.stages.Params` field."""
    return [(f.name, f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type)), f.default)
            for f in dataclasses.fields(Params)]


def param_dict(params=None, **overrides) -> dict:
    """The method parameters as a plain dict: Params defaults, RUN_DEFAULTS, ``params``
    (a Params or a dict), then overrides (None values ignored). Not validated: see
    :func:`resolve_params`."""
    base = {name: default for name, _, default in param_fields()}
    base["along"] = RUN_DEFAULTS["along"]
    if params is not None:
        base.update(params.to_dict() if hasattr(params, "to_dict") else dict(params))
    given = {k for k, v in overrides.items() if v is not None}
    base.update({k: v for k, v in overrides.items() if v is not None})
    if isinstance(params, dict):
        given |= set(params)
    return reference_gate(base, keep_n="arc_n" in given)


def reference_gate(d: dict, keep_n: bool = False) -> dict:
    """``d`` with a ``gate`` that names an earlier session directory or a ``model.npz``
    (along arc) replaced by that model's frozen gate (centre, radius or entry lines, fine
    time step) and grid (``arc_length``; ``arc_n`` too unless ``keep_n``): the same grid as
    the reference, so that models of several runs (days, fleets) compare point by point, and
    nothing of the gate is chosen from the data, so that a changed input file does not move
    it (a distributed run then reconstructs only the partitions that changed)."""
    spec = d.get("gate")
    if d.get("along") != "arc" or not isinstance(spec, str) or spec in ("auto", "first") or spec.lstrip().startswith("{"):
        return d
    path = Path(spec)
    if not (path.is_dir() or path.suffix == ".npz"):
        return d  # a JSON file of entry lines (the gate module reads it)
    ref = None  # the reference session's alignment templates, where it kept them
    if path.is_dir():
        if not is_session(path):
            raise UsageError(f"--gate {spec}: a directory but not a tracelab session (no manifest.json)")
        sess = Session(path, create=False)
        with sess.reading():  # the manifest as of now, no run writing
            if not sess.has("model.npz"):
                raise UsageError(f"--gate {spec}: the session has no model yet (run tracelab run --session {spec} first)")
            model = sess.model()
            ref = _templates_ref(sess)
    else:
        try:
            model = load_model(path)
        except FileNotFoundError:
            raise UsageError(f"--gate {spec}: no such model file") from None
        except ModelError as e:
            raise UsageError(f"--gate {spec}: {e}") from None
        ref = _model_session_templates(path)
    if model.arc is None:
        raise UsageError(f"--gate {spec}: that model's grid is along {model.along}, it has no gate (use a model along arc)")
    a = model.arc
    frozen = a.gate_spec if isinstance(a.gate_spec, str) and a.gate_spec.lstrip().startswith("{") else json.dumps(a.gate.to_dict())
    g = json.loads(frozen)
    g.pop(TEMPLATES_KEY, None)
    if ref is not None:
        g[TEMPLATES_KEY] = ref  # split off again by gate_templates() before the gate is used
    out = {**d, "gate": json.dumps(g), "gate_radius": None, "arc_length": float(a.length)}
    if not keep_n:
        out["arc_n"] = int(a.n)
    return out


def _templates_ref(sess: Session) -> dict | None:
    """Where ``sess`` (read under its lock) keeps its alignment templates, by content."""
    art = templates_artifact(sess.stage("reconstruct"))
    if art is None:
        return None
    return {"session": str(sess.path.resolve()), "path": art["path"], "blake2b": art["blake2b"]}


def _model_session_templates(path: Path) -> dict | None:
    """The templates of the session a ``model.npz`` is the model of (None: a model file
    elsewhere, or not the one its directory's manifest records)."""
    if path.name != "model.npz" or not is_session(path.parent):
        return None
    sess = Session(path.parent, create=False)
    with sess.reading():
        if sess.artifact_hashes("model").get("model.npz") != hash_file(path):
            return None
        return _templates_ref(sess)


def gate_templates(p: Params) -> tuple[Params, np.ndarray | None, bool]:
    """``p`` with the reference to an earlier session's alignment templates taken out of its
    gate (:func:`reference_gate` put it there, so that it is part of the parameters: the cache
    keys), the templates it names (read and verified), and whether ``p`` is a gate frozen to
    an earlier run (``--gate``; with None: one that kept no templates)."""
    spec = p.gate
    if p.along != "arc" or not isinstance(spec, str) or not spec.lstrip().startswith("{"):
        return p, None, False
    try:
        g = json.loads(spec)
    except ValueError:
        return p, None, False  # the gate module names what is wrong with it
    if not isinstance(g, dict) or "fine_dt" not in g:
        return p, None, False  # entry lines given as JSON: nothing frozen
    ref = g.pop(TEMPLATES_KEY, None)
    if ref is None:
        return p, None, True
    p = p.replace(gate=json.dumps(g))
    try:
        where = Path(ref["session"]) / ref["path"]
        templates = read_templates(where, ref["blake2b"])
    except (KeyError, TypeError):
        raise UsageError(f"gate: the reference to alignment templates {ref!r} is not one tracelab wrote") from None
    if templates is None:
        raise UsageError(f"--gate: the reference session's alignment templates {where} are missing or changed since "
                         "its gate was read; give --gate again")
    return p, templates, True


def resolve_params(params=None, **overrides) -> Params:
    """A validated :class:`tracelab.method.stages.Params` (see :func:`param_dict`)."""
    return Params.from_dict(param_dict(params, **overrides))


def stage_params(stage: str, d: dict) -> dict:
    """The parameters (of the dict ``d``) that count for ``stage``'s cache key."""
    known = {n for names in STAGE_PARAMS.values() for n in names} | set(ARC_PARAMS)
    out = {n: d[n] for n in STAGE_PARAMS[stage]}
    if stage == "reconstruct" and d.get("along") == "arc":
        out.update({n: d[n] for n in ARC_PARAMS if n in d})
    if stage not in ("ingest", "evaluate"):
        out.update({n: v for n, v in d.items() if n not in known})  # new parameters: conservative
    return out


def stage_key(stage: str, inputs: dict, params: dict) -> str:
    """The cache key of ``stage`` with these input hashes and (all) parameters."""
    doc = {"stage": stage, "tracelab": __version__, "schemas": VERSIONS, "inputs": inputs,
           "params": stage_params(stage, params)}
    return hashlib.blake2b(json.dumps(doc, sort_keys=True, default=str).encode(), digest_size=16).hexdigest()


def digest(*parts) -> str:
    """BLAKE2b of arrays and strings (dtype, shape and bytes; object arrays as text)."""
    h = hashlib.blake2b(digest_size=32)
    for a in parts:
        if isinstance(a, str):
            h.update(b"s" + a.encode())
            continue
        a = np.asarray(a)
        h.update(f"{a.dtype.str if a.dtype != object else 'O'}{a.shape}".encode())
        if a.dtype == object:
            h.update("\x1f".join(map(str, a.reshape(-1).tolist())).encode())
        else:
            h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()

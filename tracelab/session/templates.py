"""The alignment templates a run kept (along arc): the x, y, t on the grid (J, 3, N) of the
sampled training tracks that cross the gate, which every track first seen inside the gate
is aligned to (docs/method.md §26). A session keeps them as an artifact of its reconstruct
stage (schema ``alignment-templates/1``, a plain ``.npy``), so that a later run frozen to it
(``--gate SESSION``) aligns its inside starts to the same templates, whatever batch or
partition they fall in."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from tracelab.session.files import Artifact, AtomicFile, read_verified

__all__ = ["TEMPLATES_SCHEMA", "TEMPLATES_FILE", "write_templates", "read_templates", "templates_artifact"]

TEMPLATES_SCHEMA = "alignment-templates/1"
#: the file name of a single-process session's templates (a distributed run keeps them in
#: ``partitions/``, beside the partitions that read them)
TEMPLATES_FILE = "alignment-templates.npy"


def write_templates(path, templates: np.ndarray) -> Artifact:
    """Write ``templates`` (float64, C order) atomically to ``path``; its record."""
    with AtomicFile(Path(path), TEMPLATES_SCHEMA) as af, af.open() as fh:
        np.save(fh, np.ascontiguousarray(templates, dtype=np.float64), allow_pickle=False)
    return af.artifact


def read_templates(path, blake2b: str | None) -> np.ndarray | None:
    """The templates in ``path`` if its content hash is ``blake2b``; None if the file is
    missing or changed."""
    data = read_verified(path, blake2b)
    if data is None:
        return None
    return np.load(io.BytesIO(data), allow_pickle=False)


def templates_artifact(stage: dict | None) -> dict | None:
    """The templates' artifact record (``path``, ``size``, ``blake2b``) in a reconstruct
    stage record of a manifest (None: the stage kept none: along time, or a session made
    before tracelab kept them)."""
    for a in (stage or {}).get("artifacts", []):
        if a.get("schema") == TEMPLATES_SCHEMA:
            return a
    return None

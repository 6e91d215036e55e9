"""The alignment templates a session keeps (tracelab.session.templates)."""

from __future__ import annotations

import numpy as np

from tracelab.session.templates import TEMPLATES_SCHEMA, read_templates, templates_artifact, write_templates


def test_templates_round_trip_and_a_changed_file_reads_as_none(tmp_path):
    t = np.random.default_rng(0).normal(size=(5, 3, 7))
    t[1, 2, 4:] = np.nan  # a template ending before the grid's end
    art = write_templates(tmp_path / "t.npy", t[:, :, ::1])
    assert art.schema == TEMPLATES_SCHEMA and art.size == (tmp_path / "t.npy").stat().st_size
    back = read_templates(tmp_path / "t.npy", art.blake2b)
    np.testing.assert_array_equal(back, t)
    assert back.dtype == np.float64 and back.flags.c_contiguous
    raw = bytearray((tmp_path / "t.npy").read_bytes())
    raw[-1] ^= 1
    (tmp_path / "t.npy").write_bytes(bytes(raw))
    assert read_templates(tmp_path / "t.npy", art.blake2b) is None
    assert read_templates(tmp_path / "missing.npy", art.blake2b) is None


def test_the_templates_artifact_of_a_stage_record():
    arts = [{"path": "trajectories.parquet", "size": 1, "blake2b": "a", "schema": "trajectories/1"},
            {"path": "partitions/alignment-templates.npy", "size": 2, "blake2b": "b", "schema": TEMPLATES_SCHEMA}]
    assert templates_artifact({"artifacts": arts})["path"] == "partitions/alignment-templates.npy"
    assert templates_artifact({"artifacts": arts[:1]}) is None and templates_artifact(None) is None

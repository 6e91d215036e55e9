"""Synthetic writers never write through a planted link and only ever show complete files
(issue 14): every format of ``tracelab simulate`` goes through
``tracelab.synth.writers.atomic_output``."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

import tracelab.ingest as ingest
from tracelab.cli.app import main
from tracelab.errors import UsageError
from tracelab.ingest.tableio import labels_path_for
from tracelab.synth import writers
from tracelab.synth.simulate import simulate
from tracelab.synth.videosim import truth_path_for

OUTPUTS = [("csv", "o.csv"), ("csv", "o.csv.gz"), ("parquet", "o.parquet"), ("mcap", "o.mcap"), ("mcap-json", "o.mcap"),
           ("bag", "o.bag"), ("rosbag2-sqlite", "o_bag2"), ("rosbag2-mcap", "o_bag2"), ("video", "o.avi")]
PRECIOUS = b"precious: must survive\n"


def _victim(tmp_path: Path, name: str) -> Path:
    v = tmp_path / "elsewhere" / name
    v.parent.mkdir(exist_ok=True)
    v.write_bytes(PRECIOUS)
    return v


@pytest.mark.parametrize("fmt,name", OUTPUTS)
def test_planted_links_are_replaced_not_written_through(tmp_path, fmt, name, capsys):
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    out = out_dir / name
    planted = {out: _victim(tmp_path, "victim-out"), labels_path_for(out): _victim(tmp_path, "victim-labels")}
    if fmt == "video":
        planted[truth_path_for(out)] = _victim(tmp_path, "victim-truth")
    for link, target in planted.items():
        os.symlink(target, link)
    assert main(["simulate", str(out), "--format", fmt, "--tracks", "3"]) == 0, capsys.readouterr().err
    for link, target in planted.items():
        assert target.read_bytes() == PRECIOUS, f"{link.name} was written through its link"
        assert not link.is_symlink() and link.exists()
    if fmt != "video":
        assert len(ingest.open(out).detections) > 0
    # nothing else is left in the directory (no temporary)
    assert sorted(p.name for p in out_dir.iterdir()) == sorted(p.name for p in planted)


def test_a_link_to_a_directory_at_a_bag_directory_output(tmp_path, capsys):
    victim_dir = tmp_path / "victim_dir"
    victim_dir.mkdir()
    (victim_dir / "keep.txt").write_bytes(PRECIOUS)
    out = tmp_path / "bag2"
    os.symlink(victim_dir, out)
    assert main(["simulate", str(out), "--format", "rosbag2-sqlite", "--tracks", "3"]) == 0, capsys.readouterr().err
    assert sorted(p.name for p in victim_dir.iterdir()) == ["keep.txt"] and (victim_dir / "keep.txt").read_bytes() == PRECIOUS
    assert out.is_dir() and not out.is_symlink() and len(ingest.open(out).detections) > 0
    # written again over the existing (real) directory: replaced whole
    assert main(["simulate", str(out), "--format", "rosbag2-sqlite", "--tracks", "4"]) == 0
    assert ingest.open(out).summary["tracks"] == 4


def test_output_appears_only_complete(tmp_path):
    """While the writer writes, the final name still holds the previous file; a failing
    writer leaves it as it was and no temporary behind."""
    out = tmp_path / "o.parquet"
    out.write_bytes(b"old")
    seen = []

    def write(p, sim):
        writers.WRITERS["parquet"](p, sim)
        seen.append((p.parent != out.parent, out.read_bytes(), p.parent.name.startswith(".o.parquet.tmp-"),
                     oct(p.parent.stat().st_mode & 0o777)))

    writers.atomic_output(out, simulate(3, seed=1), write=write)
    assert seen == [(True, b"old", True, "0o700")]
    assert len(ingest.open(out).detections) > 0

    def fails(p, sim):
        writers.WRITERS["parquet"](p, sim)
        raise UsageError("stopped half way")

    before = out.read_bytes()
    with pytest.raises(UsageError):
        writers.atomic_output(out, simulate(3, seed=1), write=fails)
    assert out.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["o.parquet"]

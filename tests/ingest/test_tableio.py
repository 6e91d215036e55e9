"""Tests of the canonical detections table I/O, the labels sidecar and the writer registry."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from tracelab.data.detections import Detections
from tracelab.errors import FormatError, InputError, UsageError
from tracelab.ingest.tableio import (
    SCHEMA,
    find_labels,
    labels_path_for,
    read_detections,
    read_labels,
    write_detections,
    write_labels,
)
from tracelab.synth import writers
from tracelab.synth.simulate import simulate


def _det():
    rng = np.random.default_rng(0)
    n = 500
    return Detections.from_arrays(
        rng.uniform(0, 100, n),
        np.array([f"{i % 7:04d}" for i in range(n)], dtype=object),  # leading zeros must survive
        rng.normal(0, 30, n) * np.pi,
        rng.normal(0, 1e-7, n),
        np.array(["cam,1" if i % 2 else "" for i in range(n)], dtype=object),  # comma, empty
    )


def _equal(a: Detections, b: Detections) -> bool:
    return (
        np.array_equal(a.t, b.t)
        and np.array_equal(a.x, b.x)
        and np.array_equal(a.y, b.y)
        and a.track_id.tolist() == b.track_id.tolist()
        and a.source.tolist() == b.source.tolist()
        and b.t.dtype == np.float64
    )


@pytest.mark.parametrize("name", ["d.csv", "d.parquet", "d.pq", "d.csv.gz"])
def test_round_trip_exact(tmp_path, name):
    det = _det()
    write_detections(tmp_path / name, det)
    assert _equal(det, read_detections(tmp_path / name))


def test_round_trip_simulated(tmp_path):
    det = simulate(100, seed=1).detections
    for name in ("s.csv", "s.parquet"):
        write_detections(tmp_path / name, det)
        assert _equal(det, read_detections(tmp_path / name))


def test_empty_round_trip(tmp_path):
    for name in ("e.csv", "e.parquet"):
        write_detections(tmp_path / name, Detections.empty())
        assert len(read_detections(tmp_path / name)) == 0


def test_parquet_schema_metadata(tmp_path):
    write_detections(tmp_path / "d.parquet", _det())
    f = pq.read_table(tmp_path / "d.parquet")
    assert f.schema.metadata[b"tracelab.schema"] == SCHEMA.encode() == b"detections/1"
    assert [str(t) for t in f.schema.types] == ["double", "string", "double", "double", "string"]
    assert f.schema.names == ["t", "track_id", "x", "y", "source"]
    # another version is refused
    pq.write_table(f.replace_schema_metadata({"tracelab.schema": "detections/9"}), tmp_path / "v9.parquet")
    with pytest.raises(FormatError, match="detections/9"):
        read_detections(tmp_path / "v9.parquet")


def test_foreign_tables(tmp_path):
    # no source column, integer ids: accepted, ids as strings
    (tmp_path / "a.csv").write_text("t,track_id,x,y\n0.5,7,1.0,2.0\n0.6,7,1.5,2.5\n")
    det = read_detections(tmp_path / "a.csv")
    assert det.track_id.tolist() == ["7", "7"] and det.source.tolist() == ["", ""]
    pq.write_table(pa.table({"t": [0.0, 1.0], "track_id": [3, 4], "x": [1.0, 2.0], "y": [0.0, 0.0]}), tmp_path / "b.parquet")
    assert read_detections(tmp_path / "b.parquet").track_id.tolist() == ["3", "4"]
    # missing column
    (tmp_path / "c.csv").write_text("t,id,x,y\n0,1,2,3\n")
    with pytest.raises(FormatError, match="track_id"):
        read_detections(tmp_path / "c.csv")
    # empty / garbage / unknown suffix / missing file
    (tmp_path / "e.csv").write_text("")
    with pytest.raises(FormatError):
        read_detections(tmp_path / "e.csv")
    (tmp_path / "g.parquet").write_bytes(b"not parquet at all")
    with pytest.raises(FormatError):
        read_detections(tmp_path / "g.parquet")
    with pytest.raises(FormatError):
        read_detections(tmp_path / "x.txt")
    with pytest.raises(InputError):
        read_detections(tmp_path / "missing.csv")
    (tmp_path / "n.csv").write_text("t,track_id,x,y\nabc,1,2,3\n")
    with pytest.raises(FormatError):
        read_detections(tmp_path / "n.csv")


def test_labels_round_trip(tmp_path):
    labels = {"veh0000": "S_left", "0012": "S_right", "a,b": "X_to_E"}
    p = write_labels(tmp_path / "l.labels.csv", labels)
    back = read_labels(p)
    assert back == labels and list(back) == list(labels)
    assert all(isinstance(k, str) for k in back)


def test_labels_path_convention(tmp_path):
    assert labels_path_for("out/sim.parquet") == Path("out/sim.labels.csv")
    assert labels_path_for("sim.csv") == Path("sim.labels.csv")
    assert labels_path_for("log.csv.gz") == Path("log.labels.csv")
    assert labels_path_for("run.mcap") == Path("run.labels.csv")
    assert labels_path_for("bag2/") == Path("bag2.labels.csv")
    assert labels_path_for("bag2") == Path("bag2.labels.csv")
    d = tmp_path / "rec.v1"
    d.mkdir()
    assert labels_path_for(d) == tmp_path / "rec.v1.labels.csv"  # a directory keeps its name
    assert find_labels(tmp_path / "none.parquet") is None
    write_labels(tmp_path / "x.labels.csv", {"a": "S_left"})
    assert find_labels(tmp_path / "x.parquet") == {"a": "S_left"}


def test_writer_registry(tmp_path):
    fm = writers.available_formats()
    assert {"csv", "parquet"} <= set(fm)
    assert writers.format_for_path("a.csv") == "csv"
    assert writers.format_for_path("a.PARQUET") == "parquet"
    assert writers.format_for_path("a.csv.gz") == "csv"
    assert writers.format_for_path("noext") == "parquet"
    with pytest.raises(UsageError, match="available"):
        writers.get_writer("no-such-format")
    sim = simulate(20, seed=0)
    writers.get_writer("csv")(tmp_path / "w.csv", sim)
    writers.get_writer("parquet")(tmp_path / "w.parquet", sim)
    assert _equal(sim.detections, read_detections(tmp_path / "w.csv"))
    assert _equal(sim.detections, read_detections(tmp_path / "w.parquet"))


def test_writer_registry_missing_provider(monkeypatch):
    # a provider module that does not exist contributes nothing; the built-ins remain
    monkeypatch.setattr(writers, "PROVIDERS", (("tracelab.no_such_provider_module", "X"),))
    assert writers.available_formats() == ["csv", "parquet"]


def test_writer_registry_picks_up_provider_modules(tmp_path, monkeypatch):
    # a provider module on the path contributes its formats and suffixes without edits here
    (tmp_path / "tl_provider_ok.py").write_text(
        "from pathlib import Path\n"
        "def _w(path, sim, **opts):\n"
        "    Path(path).write_text(str(len(sim.detections)))\n"
        "EXTRA = {'count': _w}\n"
        "SUFFIXES = {'.cnt': 'count'}\n"
    )
    # a provider whose own dependency is missing is a bug, not an absent format
    (tmp_path / "tl_provider_broken.py").write_text("import tl_no_such_dependency_xyz\nEXTRA = {}\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(writers, "PROVIDERS", (("tl_provider_ok", "EXTRA"), ("tl_absent_provider_xyz", "EXTRA")))
    assert writers.available_formats() == ["count", "csv", "parquet"]
    assert writers.format_for_path("a.cnt") == "count"
    sim = simulate(5, seed=0)
    writers.get_writer("count")(tmp_path / "a.cnt", sim)
    assert (tmp_path / "a.cnt").read_text() == str(len(sim.detections))
    monkeypatch.setattr(writers, "PROVIDERS", (("tl_provider_broken", "EXTRA"),))
    with pytest.raises(ModuleNotFoundError):
        writers.available_formats()


def test_own_parquet_has_page_checksums_that_reads_verify(tmp_path):
    """pyarrow writes no page checksums by default: a flipped bit inside a data page would be
    a silently changed value. Ours carry them, and the readers check them (issue 14)."""
    import random

    import tracelab.ingest as ingest
    from tracelab.errors import TracelabError

    det = simulate(30, seed=2).detections
    p = tmp_path / "d.parquet"
    writers.get_writer("parquet")(p, simulate(30, seed=2))
    data = p.read_bytes()
    md = pq.ParquetFile(p).metadata
    rng = random.Random(5)
    changed = 0
    for k in range(40):
        col = md.row_group(0).column(k % md.num_columns)
        start = col.dictionary_page_offset if col.has_dictionary_page else col.data_page_offset
        j = rng.randrange(start, start + col.total_compressed_size)  # inside the column chunk's pages
        d = bytearray(data)
        d[j] ^= 1 << rng.randrange(8)
        q = tmp_path / f"m{k}.parquet"
        q.write_bytes(bytes(d))
        try:
            got = ingest.open(q).detections
        except TracelabError:
            continue
        changed += not (np.array_equal(got.x, det.x) and np.array_equal(got.y, det.y) and np.array_equal(got.t, det.t))
    assert changed == 0

"""No file is opened for writing through a planted link (issue 14): AtomicFile's temporaries are
random ``mkstemp`` names written through their own descriptor, a temporary replaced by a link
before the rename is refused, a planted final name is replaced (the link, not its target)."""

from __future__ import annotations

import os

import pyarrow as pa
import pytest

from tracelab.errors import UsageError
from tracelab.session import files as F
from tracelab.session import tables as T


@pytest.fixture
def victim(tmp_path):
    v = tmp_path / "victim.txt"
    v.write_text("precious data\n")
    return v


def test_pre_planted_temporary_names_are_never_written(tmp_path, victim):
    d = tmp_path / "S"
    d.mkdir()
    target = d / "a.bin"
    # every name an older tracelab would have used, and the pid-prefixed one, planted as links
    for name in (f".a.bin.tmp-{os.getpid()}", "a.bin.tmp", f".a.bin.tmp-{os.getpid()}.tmp", f".a.bin.tmp-{os.getpid()}-"):
        os.symlink(victim, d / name)
    F.atomic_write_bytes(target, b"new")
    T.write_table(d / "t.parquet", pa.table({"source": ["s"], "track_id": ["1"], "movement": ["l"]}), "labels")
    assert target.read_bytes() == b"new" and victim.read_text() == "precious data\n"
    assert all((d / n).is_symlink() for n in (f".a.bin.tmp-{os.getpid()}", "a.bin.tmp"))


def test_temporary_replaced_by_a_link_is_refused(tmp_path, victim):
    target = tmp_path / "a.bin"
    F.atomic_write_bytes(target, b"old")
    with pytest.raises(UsageError, match="was replaced while tracelab wrote it"):
        with F.AtomicFile(target) as af:
            with af.open() as f:
                f.write(b"new")
            os.unlink(af.tmp)
            os.symlink(victim, af.tmp)  # swapped for a link before the rename
    assert victim.read_text() == "precious data\n"
    assert target.read_bytes() == b"old" and not target.is_symlink()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.bin", "victim.txt"]


def test_planted_final_name_link_is_replaced_not_followed(tmp_path, victim):
    target = tmp_path / "a.bin"
    os.symlink(victim, target)
    F.atomic_write_json(target, {"a": 1})
    assert not target.is_symlink() and victim.read_text() == "precious data\n"


def test_table_writer_writes_its_own_descriptor(tmp_path, victim):
    schema = pa.schema([("a", pa.int64())])
    w = T.TableWriter(tmp_path / "t.parquet", None, schema)
    os.unlink(w.tmp)
    os.symlink(victim, w.tmp)  # whatever is at the name now, the writer holds its own file
    w.write(pa.table({"a": [1, 2]}))
    with pytest.raises(UsageError, match="was replaced"):
        w.close()
    assert victim.read_text() == "precious data\n" and not (tmp_path / "t.parquet").exists()

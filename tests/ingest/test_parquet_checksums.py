"""Every bundled Parquet sample carries page checksums (issue 14: pyarrow writes none by
default, so damage inside a data page would pass unseen; tracelab's writer,
``tracelab.ingest.tableio.write_detections``, writes them).

Page headers are Thrift compact structs: ``PageHeader`` field 1 type, 2 uncompressed size,
3 compressed size (i32 each), then the optional field 4, ``crc`` (i32).  They are parsed
here by hand (pyarrow does not expose them) and checked; then a byte flipped inside a
page's data must make the checksum-verifying read fail.
"""

from __future__ import annotations

from pathlib import Path

import pyarrow.parquet as pq
import pytest

from tests.conftest import ROOT
from tracelab.data.detections import Detections
from tracelab.ingest.tableio import write_detections

SAMPLES = Path(__file__).resolve().parents[2] / "sample_logs"
BUNDLED = sorted(p.relative_to(SAMPLES).as_posix() for p in SAMPLES.rglob("*") if p.suffix in (".parquet", ".pq"))


def _varint(buf: bytes, i: int) -> tuple[int, int]:
    out = shift = 0
    while True:
        b = buf[i]
        i += 1
        out |= (b & 0x7F) << shift
        shift += 7
        if not b & 0x80:
            return out, i


def _page_header(buf: bytes, i: int) -> dict:
    """The leading i32 fields of the page header at ``i``: 1-3 and 4 (``crc``) when written."""
    fields, fid = {}, 0
    while True:
        b = buf[i]
        i += 1
        ftype = b & 0x0F
        delta = b >> 4
        if delta == 0 or ftype != 5:  # not a short-form i32 field: a nested struct begins
            break
        fid += delta
        v, i = _varint(buf, i)
        fields[fid] = (v >> 1) ^ -(v & 1)
    return fields


def _pages(path: Path):
    """(column, header start, header fields) of every page of every column chunk."""
    data = path.read_bytes()
    md = pq.ParquetFile(path).metadata
    for g in range(md.num_row_groups):
        for c in range(md.num_columns):
            col = md.row_group(g).column(c)
            start = col.dictionary_page_offset if col.has_dictionary_page else col.data_page_offset
            end = start + col.total_compressed_size
            pos = start
            while pos < end:
                fields = _page_header(data, pos)
                yield col.path_in_schema, pos, fields
                pos = _data_start(data, pos) + fields[3]  # the data: compressed_page_size bytes


def _skip(buf: bytes, i: int, ftype: int) -> int:
    """Skip one Thrift compact value of ``ftype`` at ``i``."""
    if ftype in (1, 2):  # bool true / false: no payload
        return i
    if ftype == 3:  # byte
        return i + 1
    if ftype in (4, 5, 6):  # i16, i32, i64
        return _varint(buf, i)[1]
    if ftype == 7:  # double
        return i + 8
    if ftype == 8:  # binary
        n, i = _varint(buf, i)
        return i + n
    if ftype in (9, 10):  # list, set
        b = buf[i]
        i += 1
        n, et = b >> 4, b & 0x0F
        if n == 15:
            n, i = _varint(buf, i)
        for _ in range(n):
            i = _skip(buf, i, et)
        return i
    if ftype == 12:  # struct
        while True:
            b = buf[i]
            i += 1
            if b == 0:
                return i
            if b >> 4 == 0:
                i = _varint(buf, i)[1]  # long-form field id
            i = _skip(buf, i, b & 0x0F)
    raise ValueError(f"thrift type {ftype}")


def _data_start(buf: bytes, start: int) -> int:
    """Where the page whose header starts at ``start`` has its data (the header skipped)."""
    return _skip(buf, start, 12)


@pytest.mark.parametrize("name", BUNDLED)
def test_bundled_parquet_has_page_checksums(name):
    path = SAMPLES / name
    pages = list(_pages(path))
    assert pages
    missing = [(col, pos) for col, pos, f in pages if 4 not in f]
    assert not missing, f"{name}: pages without a checksum: {missing[:5]} (regenerate with scripts/make_sample_logs.py)"


def test_bundled_samples_exist():
    assert "small.parquet" in BUNDLED


@pytest.mark.parametrize("name", BUNDLED)
def test_flipped_byte_inside_a_page_is_detected(tmp_path, name):
    """Flip one byte in the data of each page in turn: the verifying read refuses it."""
    path = SAMPLES / name
    data = path.read_bytes()
    pq.read_table(path, page_checksum_verification=True)  # the intact file reads
    for col, pos, f in _pages(path):
        i = _data_start(data, pos) + f[3] // 2
        bad = bytearray(data)
        bad[i] ^= 0x55
        p = tmp_path / "bad.parquet"
        p.write_bytes(bytes(bad))
        with pytest.raises(OSError, match="(?i)crc|checksum"):
            pq.read_table(p, page_checksum_verification=True)


def test_the_header_parser_tells_with_and_without(tmp_path):
    """The check can fail: pyarrow's default writer leaves the crc out, tracelab's puts it in."""
    det = Detections.from_arrays([0.0, 0.1, 0.2], ["a", "a", "b"], [1.0, 2.0, 3.0], [0.0, 0.0, 1.0])
    ours = write_detections(tmp_path / "ours.parquet", det)
    plain = tmp_path / "plain.parquet"
    pq.write_table(pq.read_table(ours), plain)
    assert all(4 in f for _, _, f in _pages(ours))
    assert not any(4 in f for _, _, f in _pages(plain))


def test_damaged_size_statistics_are_a_clean_error_not_an_abort():
    """Mutant 1311 of bench/fuzz.py on small.parquet (a flipped byte in the footer's size
    statistics): pyarrow's column-chunk metadata accessor aborted the whole process (an
    uncaught C++ exception); it must be one clean error. Run in a child process, since an
    abort would take pytest with it."""
    import subprocess
    import sys

    code = ("import sys; sys.path.insert(0, '.'); from tests.ingest.fuzzing import Fuzzer; "
            "print(Fuzzer('small.parquet').run(1311)[1])")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-500:]
    assert r.stdout.strip().splitlines()[-1] in ("clean error", "faithful", "counted change"), r.stdout

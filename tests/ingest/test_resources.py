"""Resource attacks of issue 14: every import stays below 500 MB RSS and says why it stopped.

Each attack file is generated here (small on disk, huge once decoded); ``tracelab ingest``
runs on it in a subprocess that reports its own peak RSS (``resource.getrusage``).
"""

from __future__ import annotations

import struct
import subprocess
import sys
from pathlib import Path

import lz4.frame
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.records import Chunk, DataEnd, Footer, Header

from tracelab.data.detections import Detections
from tracelab.synth.logwriters import write_bag

ROOT = Path(__file__).resolve().parents[2]
LIMIT_MB = 500
GIB = 1 << 30
MCAP_MAGIC = b"\x89MCAP0\r\n"

# peak RSS of this process's own memory: VmHWM (reset at exec). getrusage's ru_maxrss is not
# used: Linux carries it over from the forking parent across exec, so a child of a large
# pytest process would report the parent's size
_RUN = (
    "import sys\n"
    "from tracelab.cli.app import main\n"
    "rc = main(sys.argv[1:])\n"
    "hwm = next(l for l in open('/proc/self/status') if l.startswith('VmHWM:')).split()[1]\n"
    "print('PEAK_RSS_KB', hwm, file=sys.stderr)\n"
    "sys.exit(rc)\n"
)


def _ingest(*argv) -> tuple[int, float, str]:
    """(exit code, peak RSS in MB, stderr) of ``tracelab ingest ARGV`` in a fresh process."""
    p = subprocess.run([sys.executable, "-c", _RUN, "ingest", *map(str, argv)], cwd=ROOT, capture_output=True, text=True,
                       timeout=600, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin", "OMP_NUM_THREADS": "1"})
    line = next(ln for ln in p.stderr.splitlines() if ln.startswith("PEAK_RSS_KB"))
    return p.returncode, int(line.split()[1]) / 1024, p.stderr


def _zeros_zstd(n: int) -> bytes:
    c = zstandard.ZstdCompressor(level=1).compressobj()
    block = bytes(1 << 20)
    out = [c.compress(block) for _ in range(n >> 20)]
    out.append(c.flush())
    return b"".join(out)


def _zeros_lz4(prefix: bytes, n: int) -> bytes:
    c = lz4.frame.LZ4FrameCompressor()
    out = [c.begin(), c.compress(prefix)]
    block = bytes(1 << 20)
    left = n - len(prefix)
    while left > 0:
        out.append(c.compress(block[: min(left, len(block))]))
        left -= len(block)
    out.append(c.flush())
    return b"".join(out)


def _mcap_with_chunk(path: Path, data: bytes, claimed: int) -> Path:
    b = RecordBuilder()
    Header(profile="", library="attack").write(b)
    Chunk(compression="zstd", data=data, message_start_time=0, message_end_time=0, uncompressed_crc=0, uncompressed_size=claimed).write(b)
    DataEnd(data_section_crc=0).write(b)
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(b)
    path.write_bytes(MCAP_MAGIC + b.end() + MCAP_MAGIC)
    return path


@pytest.fixture(scope="module")
def gib_zstd():
    return _zeros_zstd(GIB)


def test_mcap_chunk_of_1_gib(tmp_path, gib_zstd):
    """A ~35 KB MCAP whose chunk says (truthfully) that it holds 1 GiB."""
    p = _mcap_with_chunk(tmp_path / "bomb.mcap", gib_zstd, GIB)
    assert p.stat().st_size < 200_000
    rc, rss, err = _ingest(p, "-o", tmp_path / "o.parquet")
    assert rc == 2 and "max_chunk_bytes" in err and "Traceback" not in err, err
    assert rss < LIMIT_MB, rss
    rc, rss, err = _ingest(p, "--salvage", "--json")
    assert rc == 0 and rss < LIMIT_MB and "Traceback" not in err


def test_mcap_chunk_that_lies_about_its_size(tmp_path, gib_zstd):
    """The chunk claims 64 KiB and decompresses to 1 GiB: read no further than it claims."""
    p = _mcap_with_chunk(tmp_path / "liar.mcap", gib_zstd, 1 << 16)
    rc, rss, err = _ingest(p, "-o", tmp_path / "o.parquet")
    assert rc == 2 and "decompresses to more than" in err and "Traceback" not in err, err
    assert rss < LIMIT_MB, rss


def _bag_records(d: bytes, pos: int):
    """(start, header fields, data start, data length) of the ROS 1 bag records from ``pos``."""
    while pos + 4 <= len(d):
        (hl,) = struct.unpack_from("<I", d, pos)
        fields, i = {}, pos + 4
        while i < pos + 4 + hl:
            (k,) = struct.unpack_from("<I", d, i)
            name, _, value = d[i + 4 : i + 4 + k].partition(b"=")
            fields[name] = value
            i += 4 + k
        (dl,) = struct.unpack_from("<I", d, i)
        yield pos, fields, i + 4, dl
        pos = i + 4 + dl


def _fields(fields: dict) -> bytes:
    body = b"".join(struct.pack("<I", len(k) + 1 + len(v)) + k + b"=" + v for k, v in fields.items())
    return struct.pack("<I", len(body)) + body


def _bag_bomb(tmp_path: Path, claimed_big: bool) -> Path:
    """A ROS 1 bag (written by rosbags) whose one chunk becomes an lz4 chunk of 1 GiB."""
    det = Detections.from_arrays(np.arange(20) * 0.1, ["a"] * 20, np.arange(20.0), np.zeros(20))
    src = write_bag(tmp_path / "src.bag", det)
    d = src.read_bytes()
    magic = d.index(b"\n") + 1
    recs = list(_bag_records(d, magic))
    bag_head = recs[0]
    chunk = next(r for r in recs if r[1].get(b"op") == b"\x05")
    start, fields, dstart, dlen = chunk
    assert fields[b"compression"] == b"none"
    raw = d[dstart : dstart + dlen]
    payload = _zeros_lz4(raw, GIB)
    fields = {b"op": b"\x05", b"compression": b"lz4", b"size": struct.pack("<I", GIB if claimed_big else len(raw))}
    new = _fields(fields) + struct.pack("<I", len(payload)) + payload
    out = bytearray(d[:start] + new + d[dstart + dlen :])
    delta = len(new) - (dstart + dlen - start)
    # the bag header's index_pos moves with everything after the chunk
    hstart = bag_head[0] + 4
    i = out.index(b"index_pos=", hstart) + len(b"index_pos=")
    (ipos,) = struct.unpack_from("<Q", out, i)
    struct.pack_into("<Q", out, i, ipos + delta)
    p = tmp_path / ("bomb.bag" if claimed_big else "liar.bag")
    p.write_bytes(bytes(out))
    return p


@pytest.mark.parametrize("claimed_big", [True, False])
def test_ros1_bag_with_a_1_gib_lz4_chunk(tmp_path, claimed_big):
    p = _bag_bomb(tmp_path, claimed_big)
    assert p.stat().st_size < 6_000_000
    rc, rss, err = _ingest(p, "-o", tmp_path / "o.parquet")
    assert rc == 2 and "Traceback" not in err, err
    assert ("max_chunk_bytes" if claimed_big else "decompresses to more than") in err
    assert rss < LIMIT_MB, rss


def test_parquet_with_1_mib_track_ids(tmp_path):
    n = 3000
    ids = pa.DictionaryArray.from_arrays(pa.array(np.zeros(n, np.int32)), pa.array(["v" * (1 << 20)]))
    tbl = pa.table({"t": np.arange(n) * 0.1, "track_id": ids, "x": np.zeros(n), "y": np.zeros(n)})
    p = tmp_path / "ids.parquet"
    pq.write_table(tbl, p, compression="zstd")
    assert p.stat().st_size < 100_000
    rc, rss, err = _ingest(p, "-o", tmp_path / "o.parquet")
    assert rc == 2 and "max_id_length" in err and "Traceback" not in err, err
    assert rss < LIMIT_MB, rss


@pytest.mark.slow
def test_parquet_with_10_million_distinct_ids(tmp_path):
    p = tmp_path / "many.parquet"
    schema = pa.schema([("t", pa.float64()), ("track_id", pa.string()), ("x", pa.float64()), ("y", pa.float64())])
    with pq.ParquetWriter(p, schema, compression="zstd") as w:
        for k in range(10):
            i = np.arange(k * 1_000_000, (k + 1) * 1_000_000)
            w.write_table(pa.table({"t": i * 1e-3, "track_id": pa.array(i).cast(pa.string()), "x": np.zeros(i.size), "y": np.zeros(i.size)},
                                   schema=schema))
    rc, rss, err = _ingest(p, "-o", tmp_path / "o.parquet")
    assert rc == 2 and "max_tracks" in err and "Traceback" not in err, err
    assert rss < LIMIT_MB, rss


def test_limits_are_options(tmp_path):
    """A genuine log over a limit reads with the limit raised; a non-positive limit is refused."""
    ids = pa.array(["w" * 2000] * 5)
    p = tmp_path / "long.parquet"
    pq.write_table(pa.table({"t": np.arange(5) * 0.1, "track_id": ids, "x": np.zeros(5), "y": np.zeros(5)}), p)
    rc, _, err = _ingest(p)
    assert rc == 2 and "max_id_length" in err
    rc, _, err = _ingest(p, "--json", "--max-id-length", "4096")
    assert rc == 0, err
    rc, _, err = _ingest(p, "--max-id-length", "0")
    assert rc == 2 and "max_id_length" in err and "Traceback" not in err


def _gzip_csv_bomb(path: Path, n: int, row: bytes = b"0,a,0,0\n") -> Path:
    """A gzip'd canonical CSV whose ``n`` decompressed bytes are one short row repeated
    (deflate at level 9: about 1,000 to 1)."""
    import zlib

    c = zlib.compressobj(9, zlib.DEFLATED, 31)
    block = (row * ((1 << 20) // len(row) + 1))[: 1 << 20]
    with open(path, "wb") as f:
        f.write(c.compress(b"t,track_id,x,y\n"))
        for _ in range(n >> 20):
            f.write(c.compress(block))
        f.write(c.flush())
    return path


def test_gzip_csv_bomb_over_the_limit(tmp_path):
    """1.5 MB of gzip, 1 GiB of CSV rows: decompressed by streaming and refused at the limit
    (issue 14: the whole file used to be decompressed and parsed at once, 6.6 GB peak for a
    quarter of it)."""
    p = _gzip_csv_bomb(tmp_path / "bomb.csv.gz", GIB)
    assert p.stat().st_size < 2_000_000
    rc, rss, err = _ingest(p, "--max-decompressed-bytes", str(128 << 20))
    assert rc == 2 and f"max_decompressed_bytes={128 << 20}" in err and "Traceback" not in err, err
    assert rss < LIMIT_MB, rss


def test_gzip_bomb_of_zeros_is_a_clean_error(tmp_path):
    """A header and then 1 GiB of NUL bytes (no line end): a one-line error, bounded memory."""
    p = _gzip_csv_bomb(tmp_path / "zeros.csv.gz", GIB, row=b"\0")
    rc, rss, err = _ingest(p)
    assert rc == 2 and "Traceback" not in err and len([ln for ln in err.splitlines() if ln.startswith("error")]) == 1, err
    assert rss < LIMIT_MB, rss


@pytest.mark.slow
def test_gzip_csv_bomb_read_whole_with_flat_memory(tmp_path):
    """The 1 GiB bomb under the default limit (2 GiB) is read whole, every row counted,
    in bounded memory."""
    p = _gzip_csv_bomb(tmp_path / "bomb.csv.gz", GIB)
    rc, rss, err = _ingest(p, "--json")
    assert rc == 0 and "Traceback" not in err, err
    assert rss < LIMIT_MB, rss

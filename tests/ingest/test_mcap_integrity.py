"""MCAP damage is detected, never turned into changed detections (issue 14, MCAP findings).

Each log is written by the real writer (``mcap_ros2``), then damaged the way the fault probe
did: one flipped byte in an uncompressed chunk, a whole chunk removed from the middle, a
Channel record whose topic length runs past its body, the 2nd of 12 chunks damaged under
``--salvage``.
"""

from __future__ import annotations

import struct

import numpy as np
import pytest
from mcap.reader import make_reader

import tracelab.ingest as ingest
from tracelab.cli.app import main
from tracelab.data.detections import Detections
from tracelab.errors import FormatError
from tracelab.synth.logwriters import write_mcap

N_TRACKS, N_FRAMES = 4, 240


def _det() -> Detections:
    t = np.tile(np.arange(N_FRAMES) * 0.1, N_TRACKS)
    ids = np.repeat([f"v{i}" for i in range(N_TRACKS)], N_FRAMES)
    x = np.tile(np.arange(N_FRAMES) * 1.0, N_TRACKS)
    y = np.repeat(np.arange(N_TRACKS) * 10.0, N_FRAMES)
    return Detections.from_arrays(t, ids, x, y)


def _chunks(path):
    """[(start, end, message count)] of every chunk, from the summary's indexes."""
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    out = []
    for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
        out.append((ci.chunk_start_offset, ci.chunk_start_offset + ci.chunk_length, ci))
    return out, summary


def _messages_in(path, ci) -> int:
    with path.open("rb") as f:
        r = make_reader(f)
        return sum(1 for _ in r.iter_messages(starting_at=ci.message_start_time, ending_at=ci.message_end_time))


def _rows(det) -> set:
    return set(zip(det.t.round(9).tolist(), det.track_id.tolist(), det.x.tolist(), det.y.tolist()))


@pytest.fixture()
def twelve(tmp_path):
    """An uncompressed MCAP of 12 chunks, and its detections."""
    p = tmp_path / "twelve.mcap"
    write_mcap(p, _det(), chunk_size=7000, compression="none")
    chunks, summary = _chunks(p)
    assert len(chunks) == 12, len(chunks)
    return p, chunks, summary, ingest.open(p).detections


def _damage(src, dst, edits):
    d = bytearray(src.read_bytes())
    for i, b in edits:
        d[i] = b
    dst.write_bytes(bytes(d))
    return dst


def test_flipped_byte_in_uncompressed_chunk_is_a_crc_error(twelve, tmp_path, capsys):
    p, chunks, _, full = twelve
    s, e, ci = chunks[3]
    mid = (s + e) // 2
    bad = _damage(p, tmp_path / "flip.mcap", [(mid, p.read_bytes()[mid] ^ 0x10)])
    with pytest.raises(FormatError, match="CRC"):
        ingest.open(bad)
    rc = main(["ingest", str(bad), "-o", str(tmp_path / "o.parquet")])
    err = capsys.readouterr().err
    assert rc == 2 and "CRC" in err and "Traceback" not in err and not (tmp_path / "o.parquet").exists()
    res = ingest.open(bad, salvage=True)
    sv = res.summary["salvage"]
    assert sv["chunks_lost"] == 1 and sv["chunks_read"] == 11
    assert sv["messages_lost"] == _messages_in(p, ci)
    assert _rows(res.detections) <= _rows(full)  # nothing changed, only a chunk missing
    assert len(res.detections) == len(full) - N_TRACKS * sv["messages_lost"]


def test_chunk_removed_from_the_middle_is_detected(twelve, tmp_path):
    p, chunks, summary, full = twelve
    s, _, _ = chunks[5]
    e = chunks[6][0]  # the chunk and its message indexes
    d = p.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(d[:s] + d[e:])
    with pytest.raises(FormatError, match="Statistics"):
        ingest.open(cut)
    res = ingest.open(cut, salvage=True)
    sv = res.summary["salvage"]
    assert sv["messages_lost"] == _messages_in(p, chunks[5][2]) and sv["chunks_lost"] == 1
    assert any("Statistics" in w for w in res.summary["warnings"])


def test_channel_topic_length_past_its_record(tmp_path, capsys):
    """Unchunked file: the Channel record's topic length field claims 1000 bytes more than
    the record holds: a one-line error with or without --salvage, never mcap's EndOfFile."""
    from mcap.writer import Writer

    p = tmp_path / "chan.mcap"
    with p.open("wb") as f:
        w = Writer(f, use_chunking=False)
        w.start()
        sid = w.register_schema("Thing", "jsonschema", b"{}")
        cid = w.register_channel("/tracks", "json", sid)
        for i in range(5):
            w.add_message(cid, log_time=i, publish_time=i, data=b'{"x": 1, "y": 2, "id": "a"}')
        w.finish()
    d = bytearray(p.read_bytes())
    at = d.index(b"/tracks") - 4  # the u32 length of the first topic string (the data section's Channel)
    assert struct.unpack_from("<I", d, at)[0] == len("/tracks")
    struct.pack_into("<I", d, at, 1007)
    p.write_bytes(bytes(d))
    for salvage in (False, True):
        try:
            res = ingest.open(p, salvage=salvage)
        except FormatError as e:
            assert "\n" not in str(e)
        else:
            assert salvage and res.summary["salvage"]["problems"]
    rc = main(["ingest", str(p)])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err and "EndOfFile" not in err


def test_salvage_skips_the_damaged_chunk_and_goes_on(twelve, tmp_path):
    """The 2nd of 12 chunks zeroed in its middle: salvage keeps the ten intact chunks after
    it (the old walker kept 1 of 12 and garbage), and says what was lost."""
    p, chunks, _, full = twelve
    s, e, ci = chunks[1]
    mid = (s + e) // 2
    bad = _damage(p, tmp_path / "zero.mcap", [(i, 0) for i in range(mid, mid + 40)])
    with pytest.raises(FormatError, match="--salvage"):
        ingest.open(bad)
    res = ingest.open(bad, salvage=True)
    sv = res.summary["salvage"]
    lost = _messages_in(p, ci)
    assert sv["chunks_lost"] == 1 and sv["chunks_read"] == 11 and sv["messages_lost"] == lost
    assert len(res.detections) == len(full) - N_TRACKS * lost
    assert _rows(res.detections) <= _rows(full)


def test_salvage_resyncs_after_a_broken_chunk_header(twelve, tmp_path):
    """The 3rd chunk's record length overwritten: the stream cannot go on from there; salvage
    jumps to the next chunk through the summary's chunk index."""
    p, chunks, _, full = twelve
    s, _, ci = chunks[2]
    d = bytearray(p.read_bytes())
    struct.pack_into("<Q", d, s + 1, 1 << 40)
    bad = tmp_path / "len.mcap"
    bad.write_bytes(bytes(d))
    with pytest.raises(FormatError):
        ingest.open(bad)
    res = ingest.open(bad, salvage=True)
    sv = res.summary["salvage"]
    assert sv["chunks_lost"] == 1 and sv["messages_lost"] == _messages_in(p, ci)
    assert _rows(res.detections) <= _rows(full) and len(res.detections) == len(full) - N_TRACKS * sv["messages_lost"]


def test_statistics_checked_on_intact_files(twelve):
    p, _, _, full = twelve
    res = ingest.open(p)
    assert "salvage" not in res.summary and len(res.detections) == N_TRACKS * N_FRAMES
    assert "integrity" not in res.summary["inputs"][0]  # everything was checked


def test_what_could_not_be_checked_is_said(tmp_path):
    from mcap.writer import Writer

    p = tmp_path / "nocrc.mcap"
    with p.open("wb") as f:
        w = Writer(f, enable_crcs=False, use_statistics=False)
        w.start()
        sid = w.register_schema("Thing", "jsonschema", b"{}")
        cid = w.register_channel("/tracks", "json", sid)
        w.add_message(cid, log_time=1, publish_time=1, data=b'{"x": 1, "y": 2, "id": "a"}')
        w.finish()
    integ = ingest.open(p).summary["inputs"][0]["integrity"]
    assert integ == {"chunks_with_crc": 0, "chunks_without_crc": 1, "statistics_checked": False}

"""MCAP records through the ``mcap`` library, with bounded memory and every check it offers.

* :func:`chunk_data`: a Chunk record's records, decompressed by streaming into a buffer no
  larger than the chunk claims (and never larger than ``max_bytes``), its length and CRC
  checked; a chunk that fails raises :class:`ChunkDamage` and the reader can go on with
  the next one.
* :func:`chunk_records`: the Schema, Channel and Message records of decompressed chunk data
  (messages cut from the buffer with ``struct``, schemas and channels parsed by
  ``mcap.records`` from their own bodies), lazily, each record's length checked.
* :func:`footer_index`: the summary section located from the footer (chunk offsets,
  schemas, channels, statistics) for a salvage that must jump past damage.
* :func:`summary_crc_ok`: the footer's summary CRC checked over the file's bytes.

Top-level records are read by :class:`mcap.stream_reader.StreamReader` (``emit_chunks``,
``validate_crcs``: the data-section CRC of DataEnd, when the writer set one).
"""

from __future__ import annotations

import io
import struct
import zlib
from dataclasses import dataclass, field
from typing import BinaryIO, Iterator

import lz4.frame
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, ChunkIndex, Footer, Message, Schema, Statistics
from mcap.stream_reader import StreamReader

__all__ = ["MAGIC", "ChunkDamage", "ChunkTooLarge", "READ_ERRORS", "chunk_data", "chunk_records", "FileIndex",
           "footer_index", "summary_crc_ok", "stream_records"]

MAGIC = b"\x89MCAP0\r\n"
_FOOTER = struct.Struct("<BQQQI")  # opcode, length (20), summary_start, summary_offset_start, summary_crc
_BLOCK = 1 << 20
_RECORD_HEAD = struct.Struct("<BQ")  # opcode, record length
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_OP_MESSAGE, _OP_CHANNEL, _OP_SCHEMA = int(Opcode.MESSAGE), int(Opcode.CHANNEL), int(Opcode.SCHEMA)

#: what the ``mcap`` readers (and the decompressors) raise on damaged bytes
READ_ERRORS = (McapError, struct.error, EOFError, ValueError, KeyError, IndexError, OverflowError, MemoryError,
               zstandard.ZstdError, RuntimeError)


class ChunkDamage(Exception):
    """One chunk cannot be read (bad compression data, wrong length or CRC, broken records)."""


class ChunkTooLarge(ChunkDamage):
    """A chunk claims more uncompressed bytes than the ``max_chunk_bytes`` limit."""


def _zstd(data: bytes, size: int) -> bytes:
    out = bytearray()
    with zstandard.ZstdDecompressor().stream_reader(data) as r:
        while len(out) <= size:
            block = r.read(min(_BLOCK, size + 1 - len(out)))
            if not block:
                break
            out += block
    return bytes(out)


def chunk_data(chunk: Chunk, max_bytes: int) -> bytes:
    """The decompressed records of ``chunk``; raises :class:`ChunkDamage` (or
    :class:`ChunkTooLarge`) instead of allocating more than the chunk claims or ``max_bytes``."""
    size = int(chunk.uncompressed_size)
    if size > max_bytes:
        raise ChunkTooLarge(f"a chunk claims {size} uncompressed bytes, over the limit max_chunk_bytes={max_bytes}")
    try:
        if chunk.compression == "zstd":
            data = _zstd(chunk.data, size)
        elif chunk.compression == "lz4":
            data = lz4.frame.LZ4FrameDecompressor().decompress(chunk.data, max_length=size + 1)
        elif chunk.compression == "":
            data = chunk.data
        else:
            raise ChunkDamage(f"unsupported chunk compression {chunk.compression[:40]!r}")
    except READ_ERRORS as e:
        raise ChunkDamage(f"bad compressed data ({type(e).__name__})") from None
    if len(data) != size:
        raise ChunkDamage(f"a chunk decompresses to {'more than ' if len(data) > size else ''}{len(data)} bytes, its header says {size}")
    if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
        raise ChunkDamage("chunk CRC mismatch (its bytes changed since it was written)")
    return data


def chunk_records(data: bytes) -> Iterator[Schema | Channel | Message]:
    """Schema, Channel and Message records of decompressed chunk ``data``, in order; other
    records are skipped. Raises :class:`ChunkDamage` on a record that does not fit its body.

    Message records (nearly all of a chunk) are cut straight from the buffer with one
    ``struct`` call (channel id, sequence, log and publish time, then the data): the
    ``mcap`` library's stream reader costs about eight Python calls a record (measured on
    ``sample_logs/intersection.mcap``, best of 7: 152k -> 193k detections per CPU-second).
    Schema and Channel records (a few per file) are parsed by ``mcap.records`` from their
    own body, so that no field can run past it."""
    end = len(data)
    pos = 0
    head = _RECORD_HEAD.unpack_from
    msg = _MESSAGE_HEAD.unpack_from
    try:
        while pos < end:
            if pos + 9 > end:
                raise ChunkDamage(f"a record header runs past the end of its chunk ({end - pos} bytes left)")
            op, length = head(data, pos)
            start = pos + 9
            pos = start + length
            if pos > end:
                raise ChunkDamage(f"a record of {length} bytes runs past the end of its chunk")
            if op == _OP_MESSAGE:
                if length < 22:
                    raise ChunkDamage(f"a message record of {length} bytes is shorter than its header")
                channel_id, sequence, log_time, publish_time = msg(data, start)
                yield Message(channel_id=channel_id, sequence=sequence, log_time=log_time, publish_time=publish_time,
                              data=data[start + 22 : pos])
            elif op == _OP_CHANNEL or op == _OP_SCHEMA:
                stream = ReadDataStream(io.BytesIO(data[start:pos]))
                yield Channel.read(stream) if op == _OP_CHANNEL else Schema.read(stream)
    except READ_ERRORS as e:
        raise ChunkDamage(f"broken record inside a chunk ({type(e).__name__})") from None


def stream_records(f: BinaryIO, size: int, *, skip_magic: bool = False) -> Iterator:
    """Top-level records of an open MCAP file (Chunk records whole, not broken up), with the
    data-section CRC validated when it reads from the start; no record may exceed ``size``."""
    return StreamReader(f, skip_magic=skip_magic, emit_chunks=True, validate_crcs=not skip_magic,
                        record_size_limit=size).records


@dataclass
class FileIndex:
    """What the summary section says (located from the footer)."""

    chunk_starts: list[int] = field(default_factory=list)
    schemas: dict = field(default_factory=dict)
    channels: dict = field(default_factory=dict)
    statistics: Statistics | None = None


def _footer(f: BinaryIO, size: int) -> tuple[int, int, int] | None:
    """``(summary_start, summary_offset_start, summary_crc)`` from the footer, or None."""
    if size < 2 * len(MAGIC) + _FOOTER.size:
        return None
    f.seek(size - len(MAGIC) - _FOOTER.size)
    tail = f.read(_FOOTER.size + len(MAGIC))
    if len(tail) != _FOOTER.size + len(MAGIC) or tail[-len(MAGIC):] != MAGIC:
        return None
    op, length, start, offset_start, crc = _FOOTER.unpack_from(tail)
    if op != Opcode.FOOTER or length != 20 or not (len(MAGIC) <= start < size):
        return None
    return start, offset_start, crc


def summary_crc_ok(f: BinaryIO, size: int, summary_start: int, footer_end: int, crc: int) -> bool:
    """Whether the summary CRC (bytes from ``summary_start`` through the footer's
    summary_offset_start field) matches ``crc``; True when the writer set none."""
    if not crc:
        return True
    stop = footer_end - 4
    if not (0 < summary_start <= stop <= size):
        return False
    f.seek(summary_start)
    got, left = 0, stop - summary_start
    while left > 0:
        block = f.read(min(_BLOCK, left))
        if not block:
            return False
        got = zlib.crc32(block, got)
        left -= len(block)
    return got == crc


def footer_index(f: BinaryIO, size: int) -> FileIndex | None:
    """The summary section of a seekable MCAP file (None when it has none or it is damaged)."""
    ft = _footer(f, size)
    if ft is None or not ft[0]:
        return None
    start, _, crc = ft
    if not summary_crc_ok(f, size, start, size - len(MAGIC), crc):
        return None
    idx = FileIndex()
    f.seek(start)
    try:
        for rec in StreamReader(f, skip_magic=True, record_size_limit=size).records:
            if isinstance(rec, ChunkIndex):
                idx.chunk_starts.append(int(rec.chunk_start_offset))
            elif isinstance(rec, Schema):
                idx.schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                idx.channels[rec.id] = rec
            elif isinstance(rec, Statistics):
                idx.statistics = rec
            elif isinstance(rec, Footer):
                break
    except READ_ERRORS:
        return None
    idx.chunk_starts.sort()
    return idx

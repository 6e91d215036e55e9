"""Seeded mutants of the sample logs and the classification of what the importer made of them.

Used by ``tests/ingest/test_bad_input.py`` (a few mutants per format, in CI) and by
``bench/fuzz.py`` (thousands). A mutant's seed comes from a stable digest of the sample's
name and the mutant's number (never ``hash()``, which Python randomises per process).

Mutations: ``truncate`` (cut at a random byte), ``flip`` (1-20 random bytes replaced),
``zero`` (a run of 10-500 bytes zeroed), ``duplicate`` (a random slice of 16-4096 bytes
repeated in place, as a duplicated chunk or record), ``huge`` (a 4- or 8-byte field
overwritten with a huge length).

Outcomes:

* ``clean error``: a :class:`~tracelab.errors.TracelabError` with a one-line message;
* ``faithful``: the detections are exactly the original's;
* ``counted change``: the detections differ and the summary says so (salvage report, more
  skipped messages or dropped rows, or a warning the original did not have);
* ``unverifiable change``: the detections differ, nothing is reported, and the damaged
  bytes are covered by no checksum (ROS bags, sqlite, CSV, Parquet without page checksums,
  MCAP chunks written without a CRC): no reader can tell such a change from real data;
* ``silent change``: the same where a checksum covered the bytes: a bug;
* ``traceback``: any other exception: a bug;
* ``hang``: no answer within the time limit: a bug.
"""

from __future__ import annotations

import hashlib
import random
import shutil
import signal
import struct
import tempfile
from pathlib import Path

import tracelab.ingest as ingest
from tracelab.errors import TracelabError

SAMPLES = Path(__file__).resolve().parents[2] / "sample_logs"
FORMATS = ("small.mcap", "small-json.mcap", "small.bag", "small_rosbag2_sqlite", "small_rosbag2_mcap", "small.csv", "small.parquet")
KINDS = ("truncate", "flip", "zero", "duplicate", "huge")
OUTCOMES = ("clean error", "faithful", "counted change", "unverifiable change", "silent change", "traceback", "hang")
FAILURES = ("silent change", "traceback", "hang")


def seed_for(name: str, trial: int) -> int:
    """A stable seed (the same in every process, whatever PYTHONHASHSEED)."""
    return int.from_bytes(hashlib.blake2b(f"{name}/{trial}".encode(), digest_size=8).digest(), "little")


def mutate(data: bytes, kind: str, rng: random.Random) -> bytes:
    d = bytearray(data)
    n = len(d)
    if kind == "truncate":
        return bytes(d[: rng.randrange(1, n)])
    if kind == "flip":
        for _ in range(rng.randint(1, 20)):
            d[rng.randrange(n)] = rng.randrange(256)
    elif kind == "zero":
        i = rng.randrange(n)
        k = min(n - i, rng.randint(10, 500))
        d[i : i + k] = bytes(k)
    elif kind == "duplicate":
        i = rng.randrange(n)
        k = min(n - i, rng.randint(16, 4096))
        d[i:i] = d[i : i + k]
    elif kind == "huge":
        w = rng.choice((4, 8))
        i = rng.randrange(max(1, n - w))
        value = rng.choice((2**31 - 1, 2**32 - 1, 2**40, 2**63 - 1, 2**64 - 1)) % (1 << (8 * w))
        d[i : i + w] = struct.pack("<I" if w == 4 else "<Q", value)
    else:
        raise ValueError(kind)
    return bytes(d)


def _victim(path: Path) -> Path:
    return next(f for f in sorted(path.iterdir()) if f.suffix in (".db3", ".mcap")) if path.is_dir() else path


def checksummed(name: str) -> bool:
    """Whether every byte the detections come from is covered by a checksum the reader checks."""
    if not name.endswith(".mcap"):
        return False
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    with (SAMPLES / name).open("rb") as f:
        return all(r.uncompressed_crc for r in StreamReader(f, emit_chunks=True).records if isinstance(r, Chunk))


class _Hang(Exception):
    pass


def _alarm(*_):
    raise _Hang()


def _rows(det) -> list:
    """Every detection, its source without the file name (mutants have other names)."""
    topics = [s.split(":", 1)[1] if ":" in s else "" for s in det.source.tolist()]
    return sorted(zip(det.t.tolist(), det.track_id.tolist(), det.x.tolist(), det.y.tolist(), topics))


def _reported(s: dict, ref: dict) -> bool:
    if s.get("salvage"):
        return True
    for key in ("skipped", "rows_dropped"):
        for k, v in (s.get(key) or {}).items():
            if v > (ref.get(key) or {}).get(k, 0):
                return True
    for key in ("duplicate_rows", "non_monotonic_times", "duplicate_ids_across_sources"):
        if (s.get(key) or 0) > (ref.get(key) or 0):
            return True
    return bool(set(s.get("warnings", [])) - set(ref.get("warnings", [])))


class Fuzzer:
    """Runs mutants of one sample format in a scratch directory."""

    def __init__(self, name: str, workdir: Path | None = None, timeout: int = 30):
        self.name = name
        self.src = SAMPLES / name
        self.work = Path(workdir or tempfile.mkdtemp(prefix="tracelab-fuzz-"))
        self.timeout = timeout
        ref = ingest.open(self.src)
        self.ref_rows = _rows(ref.detections)
        self.ref_summary = ref.summary
        self.data = _victim(self.src).read_bytes()
        self.checksummed = checksummed(name)

    def _place(self, data: bytes, trial: int) -> Path:
        if self.src.is_dir():
            d = self.work / f"d{trial}"
            if d.exists():
                shutil.rmtree(d)
            shutil.copytree(self.src, d)
            _victim(d).write_bytes(data)
            return d
        p = self.work / f"m{trial}{self.src.suffix}"
        p.write_bytes(data)
        return p

    def run(self, trial: int) -> tuple[str, str, str]:
        """(mutation kind, outcome, detail) of mutant ``trial``."""
        rng = random.Random(seed_for(self.name, trial))
        kind = KINDS[trial % len(KINDS)]
        salvage = bool(trial // len(KINDS) % 2)
        path = self._place(mutate(self.data, kind, rng), trial)
        old = signal.signal(signal.SIGALRM, _alarm)
        signal.alarm(self.timeout)
        try:
            res = ingest.open(path, salvage=salvage)
        except _Hang:
            return kind, "hang", f"no answer within {self.timeout} s"
        except TracelabError as e:
            msg = str(e).strip()
            if not msg or "\n" in msg:
                return kind, "traceback", f"{type(e).__name__} with a message of {msg.count(chr(10)) + 1} lines"
            return kind, "clean error", msg[:200]
        except Exception as e:  # noqa: BLE001 - the point: anything else is a bug
            return kind, "traceback", f"{type(e).__name__}: {str(e)[:200]}"
        finally:
            signal.alarm(0)
            signal.signal(signal.SIGALRM, old)
            if path.is_dir():
                shutil.rmtree(path, ignore_errors=True)
            else:
                path.unlink(missing_ok=True)
        s = res.summary
        if s.get("detections") != len(res.detections):
            return kind, "traceback", f"summary counts {s.get('detections')} detections, {len(res.detections)} returned"
        if _rows(res.detections) == self.ref_rows:
            return kind, "faithful", ""
        if _reported(s, self.ref_summary):
            return kind, "counted change", ""
        if not self.checksummed:
            return kind, "unverifiable change", f"{len(res.detections)} detections (original {len(self.ref_rows)})"
        return kind, "silent change", f"{len(res.detections)} detections (original {len(self.ref_rows)})"

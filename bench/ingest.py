"""Ingest throughput and peak memory.

    python bench/ingest.py                 # throughput + the 1 GB memory run
    python bench/ingest.py --gb 0.2        # smaller memory run
    python bench/ingest.py --no-memory     # throughput only

Throughput (target: >= 100k detections/s from the ROS 2 CDR sample and from the rosbag2
sqlite sample): ``sample_logs/intersection.mcap`` (1000 simulated vehicles, ROS 2 CDR
Detection2DArray) and the same traffic written as a rosbag2 sqlite directory, ROS 1 bag,
rosbag2 MCAP directory, JSON MCAP and Parquet into /tmp. Best of 3 runs of
``tracelab.ingest.open``; also the generic paths (rosbags' deserialiser without the
Detection2DArray fast path, and ``mcap_ros2``'s decoder) on the same file, as ratios.

Memory (target: peak RSS < 500 MB for a ~1 GB log): a ROS 2 CDR MCAP of simulated traffic
with one classification hypothesis (pose + covariance) per detection, as real detectors
write, about 450 bytes a detection in uncompressed chunks, generated into /tmp (the MCAP container by
``mcap.writer``; the message bytes by a small CDR encoder here, checked against rosbags'
deserialiser on a sample, because the generic serialisers run at ~10k detections/s). Then
``tracelab ingest LOG -o out.parquet`` runs in a subprocess which reports its own peak
RSS (``resource.getrusage``), for the 1 GB log and for one a tenth of the size.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

TARGET_RATE = 100_000
TARGET_RSS_MB = 500


def _best(fn, runs=5):
    """(best wall seconds, best CPU seconds, result): the machine is shared, so both."""
    best = cpu = None
    out = None
    for _ in range(runs):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        best = dt if best is None else min(best, dt)
        cpu = dc if cpu is None else min(cpu, dc)
    return best, cpu, out


def throughput(tmp: Path) -> list[dict]:
    import tracelab.ingest as ingest
    from tracelab.synth import writers
    from tracelab.synth.simulate import simulate

    sample = ROOT / "sample_logs" / "intersection.mcap"
    sim = simulate(n_tracks=1000, seed=0)
    files = {"mcap (ROS 2 CDR)": sample}
    for label, fmt, name in (
        ("rosbag2 sqlite", "rosbag2-sqlite", "r2_sqlite"),
        ("rosbag2 mcap", "rosbag2-mcap", "r2_mcap"),
        ("ROS 1 bag", "bag", "ros1.bag"),
        ("mcap JSON", "mcap-json", "json.mcap"),
        ("parquet", "parquet", "t.parquet"),
    ):
        p = tmp / name
        writers.get_writer(fmt)(p, sim)
        files[label] = p
    rows = []
    ingest.open(files["mcap (ROS 2 CDR)"])  # warm imports
    for label, p in files.items():
        dt, dc, res = _best(lambda p=p: ingest.open(p))
        n = len(res.detections)
        rows.append({"input": label, "detections": n, "seconds": dt, "det_per_s": n / dt, "det_per_cpu_s": n / dc})
    # generic decoders on the CDR sample
    rows.append(_generic_rosbags(sample))
    rows.append(_mcap_ros2(sample))
    return rows


def _generic_rosbags(path: Path) -> dict:
    """Same reader, the fast path switched off (rosbags' generated deserialiser + adapter)."""
    import tracelab.ingest as ingest
    import tracelab.ingest.mcap as m

    orig = m.vision4_layout
    m.vision4_layout = lambda *a, **k: False
    try:
        dt, dc, res = _best(lambda: ingest.open(path))
    finally:
        m.vision4_layout = orig
    n = len(res.detections)
    return {"input": "mcap, rosbags generic deserialiser", "detections": n, "seconds": dt, "det_per_s": n / dt, "det_per_cpu_s": n / dc}


def _mcap_ros2(path: Path) -> dict:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    from tracelab.ingest.messages import ADAPTERS, TopicContext

    adapt = ADAPTERS["vision_msgs/Detection2DArray"]
    ctx = TopicContext("/tracks")

    def run():
        n = 0
        with path.open("rb") as f:
            for _s, _c, _m, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
                n += len(adapt(msg, ctx)[1])
        return n

    dt, dc, n = _best(run)
    return {"input": "mcap, mcap_ros2 decoder", "detections": n, "seconds": dt, "det_per_s": n / dt, "det_per_cpu_s": n / dc}


# the large log -----------------------------------------------------------------------------

_COV = struct.pack("<36d", *([0.0] * 36))


class _Cdr:
    """Little-endian CDR writer (alignment relative to the payload start)."""

    def __init__(self):
        self.b = bytearray(b"\x00\x01\x00\x00")

    def _align(self, n):
        pad = -(len(self.b) - 4) & (n - 1)
        self.b += b"\x00" * pad

    def u32(self, v):
        self._align(4)
        self.b += struct.pack("<I", v)

    def stamp(self, ns):
        self._align(4)
        self.b += struct.pack("<iI", ns // 1_000_000_000, ns % 1_000_000_000)

    def string(self, s):
        e = s.encode() + b"\x00"
        self.u32(len(e))
        self.b += e

    def doubles(self, *v):
        self._align(8)
        self.b += struct.pack(f"<{len(v)}d", *v)

    def raw8(self, data):
        self._align(8)
        self.b += data


def encode_det2d(t_ns, ids, xs, ys, frame_id="camera_front") -> bytes:
    """vision_msgs 4.x Detection2DArray, one 'car' hypothesis with pose per detection."""
    w = _Cdr()
    w.stamp(t_ns)
    w.string(frame_id)
    w.u32(len(ids))
    for i, x, y in zip(ids, xs, ys):
        w.stamp(t_ns)
        w.string(frame_id)
        w.u32(1)  # results
        w.string("car")
        w.doubles(0.9)  # score
        w.doubles(x, y, 0.0, 0.0, 0.0, 0.0, 1.0)  # position, orientation
        w.raw8(_COV)
        w.doubles(x, y, 0.0, 4.5, 1.8)  # bbox center (x, y, theta), size
        w.string(i)
    return bytes(w.b)


def make_big_mcap(path: Path, gb: float) -> dict:
    """Write ~``gb`` GB of simulated Detection2DArray traffic; returns its figures."""
    from mcap.writer import CompressionType, Writer

    from tracelab.ingest.msgdefs import default_typestore
    from tracelab.synth.logwriters import frames
    from tracelab.synth.simulate import simulate

    ts = default_typestore()
    mt = "vision_msgs/msg/Detection2DArray"
    target = int(gb * 1e9)
    n_det = n_msg = 0
    seed = 0
    t_off = 0
    checked = False
    t0 = time.perf_counter()
    with path.open("wb") as f:
        w = Writer(f, compression=CompressionType.NONE)  # uncompressed: ~450 bytes a detection
        w.start(profile="ros2", library="tracelab-bench")
        sid = w.register_schema(name=mt, encoding="ros2msg", data=ts.generate_msgdef(mt, ros_version=2)[0].encode())
        cid = w.register_channel(topic="/perception/detections", message_encoding="cdr", schema_id=sid)
        while f.tell() < target:
            sim = simulate(n_tracks=5000, seed=seed)
            last = 0
            for t_ns, ids, xs, ys in frames(sim.detections):
                t = t_off + t_ns
                data = encode_det2d(t, [f"s{seed}-{i}" for i in ids], xs, ys)
                if not checked:  # the encoder agrees with rosbags' deserialiser
                    m = ts.deserialize_cdr(data, mt)
                    assert m.detections[0].id == f"s{seed}-{ids[0]}" and m.detections[0].bbox.center.position.x == xs[0]
                    assert m.detections[0].results[0].hypothesis.class_id == "car"
                    checked = True
                w.add_message(channel_id=cid, log_time=t, publish_time=t, data=data)
                n_det += len(ids)
                n_msg += 1
                last = t_ns
                if n_msg % 20000 == 0 and f.tell() >= target:
                    break
            t_off += last + 1_000_000_000
            seed += 1
        w.finish()
    return {"path": str(path), "bytes": path.stat().st_size, "messages": n_msg, "detections": n_det, "write_seconds": time.perf_counter() - t0}


_CHILD = r"""
import json, resource, sys, time
sys.path.insert(0, sys.argv[1])
from tracelab.cli.app import main
import tracelab.ingest, tracelab.ingest.mcap, tracelab.ingest.tableio, pyarrow.parquet, rosbags.typesys
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
t0 = time.perf_counter()
rc = main(["ingest", sys.argv[2], "-o", sys.argv[3], "-q"])
dt = time.perf_counter() - t0
hwm = [int(l.split()[1]) / 1024 for l in open("/proc/self/status") if l.startswith("VmHWM:")]
print(json.dumps({"rc": rc, "seconds": dt, "vm_hwm_mb": hwm[0] if hwm else None, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, "rss_after_imports_mb": base}))
"""


def measure_ingest(log: Path, out: Path) -> dict:
    r = subprocess.run([sys.executable, "-c", _CHILD, str(ROOT), str(log), str(out)], capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"ingest subprocess failed:\n{r.stderr}")
    res = json.loads(r.stdout.strip().splitlines()[-1])
    import pyarrow.parquet as pq

    res["rows_written"] = pq.ParquetFile(out).metadata.num_rows
    return res


def _sub(*args) -> dict:
    """Run this script in a fresh process (keeps the parent small: a child's getrusage
    peak would otherwise start from the parent's high-water mark) and return its JSON."""
    r = subprocess.run([sys.executable, __file__, *args], capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"bench subprocess {args} failed:\n{r.stderr}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="ingest throughput and memory benchmark")
    ap.add_argument("--gb", type=float, default=1.0, help="size of the generated log for the memory run (default 1.0)")
    ap.add_argument("--no-memory", action="store_true", help="skip the memory run")
    ap.add_argument("--keep", action="store_true", help="keep the generated files in /tmp")
    ap.add_argument("--_throughput", metavar="TMP", help=argparse.SUPPRESS)
    ap.add_argument("--_generate", nargs=2, metavar=("PATH", "GB"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args._throughput:
        print(json.dumps(throughput(Path(args._throughput))))
        return 0
    if args._generate:
        print(json.dumps(make_big_mcap(Path(args._generate[0]), float(args._generate[1]))))
        return 0
    tmp = Path(tempfile.mkdtemp(prefix="tracelab-bench-ingest-", dir="/tmp"))
    try:
        print(f"throughput (best of 5, tracelab.ingest.open; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)")
        rows = _sub("--_throughput", str(tmp))
        print(f"  {'input':<38} {'detections':>10} {'wall s':>7} {'det/s':>9} {'det/cpu-s':>10} {'x target':>9}")
        for r in rows:
            print(f"  {r['input']:<38} {r['detections']:>10} {r['seconds']:>7.3f} {r['det_per_s']:>9.0f} {r['det_per_cpu_s']:>10.0f} {r['det_per_s'] / TARGET_RATE:>9.2f}")
        by = {r["input"]: r["det_per_s"] for r in rows}
        byc = {r["input"]: r["det_per_cpu_s"] for r in rows}
        g = "mcap, rosbags generic deserialiser"
        print(f"  (CPU time) fast path vs rosbags generic: {byc['mcap (ROS 2 CDR)'] / byc[g]:.1f}x; "
              f"rosbags generic vs mcap_ros2 decoder: {byc[g] / byc['mcap, mcap_ros2 decoder']:.1f}x")
        for key in ("mcap (ROS 2 CDR)", "rosbag2 sqlite"):
            ok = by[key] >= TARGET_RATE
            print(f"  target >= {TARGET_RATE} det/s from {key}: {'met' if ok else 'NOT met'} ({by[key] / TARGET_RATE:.2f}x wall, {byc[key] / TARGET_RATE:.2f}x CPU)")
        if not args.no_memory:
            print(f"memory: ~{args.gb:g} GB ROS 2 CDR MCAP generated in {tmp}, then tracelab ingest LOG -o out.parquet in a subprocess")
            results = []
            for gb in (args.gb / 10, args.gb):
                log = tmp / f"big_{gb:g}GB.mcap"
                info = _sub("--_generate", str(log), str(gb))
                m = measure_ingest(log, tmp / "out.parquet")
                results.append((info, m))
                print(
                    f"  log {info['bytes'] / 1e9:.2f} GB, {info['messages']} messages, {info['detections']} detections "
                    f"(written in {info['write_seconds']:.0f} s): ingest {m['seconds']:.1f} s "
                    f"({m['rows_written'] / m['seconds']:.0f} det/s), peak RSS {m['peak_rss_mb']:.0f} MB (getrusage; "
                    f"VmHWM {m['vm_hwm_mb']:.0f} MB; {m['rss_after_imports_mb']:.0f} MB after imports), rows {m['rows_written']}"
                )
                if not args.keep:
                    log.unlink()
            (small, ms), (big, mb) = results
            print(f"  peak RSS ratio for a {big['bytes'] / small['bytes']:.0f}x larger log: {mb['peak_rss_mb'] / ms['peak_rss_mb']:.2f}x")
            ok = mb["peak_rss_mb"] < TARGET_RSS_MB
            print(f"  target peak RSS < {TARGET_RSS_MB} MB for {big['bytes'] / 1e9:.2f} GB: {'met' if ok else 'NOT met'} "
                  f"({mb['peak_rss_mb'] / TARGET_RSS_MB:.2f}x of the limit)")
    finally:
        if not args.keep:
            shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

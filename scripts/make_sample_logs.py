"""Regenerate ``sample_logs/``: the same simulated intersection traffic in every log format.

Run from the project root::

    python scripts/make_sample_logs.py            # writes sample_logs/ (replaces it)
    python scripts/make_sample_logs.py --out DIR  # elsewhere

Contents (all through the real writers of ``tracelab simulate --format``, i.e.
``tracelab.synth.writers`` -> ``tracelab.synth.logwriters`` / ``tracelab.ingest.tableio``):

* ``small.*`` — 20 vehicles (paper setup, seed 0) in every format: ``small.mcap`` (ROS 2
  CDR ``vision_msgs/Detection2DArray``), ``small-json.mcap`` (JSON messages),
  ``small.bag`` (ROS 1), ``small_rosbag2_sqlite/`` and ``small_rosbag2_mcap/`` (rosbag2
  directories), ``small.csv``, ``small.parquet``, each with its ``*.labels.csv`` sidecar;
  plus ``small-poses.mcap`` (one ``geometry_msgs/PoseStamped`` topic per vehicle) and
  ``small-noids.mcap`` (Detection2DArray without ids: exercises the association).
* ``intersection.mcap`` (+ ``intersection.labels.csv``) — 1000 vehicles, paper setup,
  seed 0, the input of the README's first command (``tracelab run
  sample_logs/intersection.mcap``).

Everything together stays under 5 MB. ``tests/test_ingest_formats.py`` checks that every
format ingests to the same detections.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

SMALL_TRACKS = 20
BIG_TRACKS = 1000
SEED = 0

#: file name -> (format, writer options)
SMALL = {
    "small.mcap": ("mcap", {}),
    "small-json.mcap": ("mcap-json", {}),
    "small.bag": ("bag", {}),
    "small_rosbag2_sqlite": ("rosbag2-sqlite", {}),
    "small_rosbag2_mcap": ("rosbag2-mcap", {}),
    "small.csv": ("csv", {}),
    "small.parquet": ("parquet", {}),
    "small-poses.mcap": ("mcap", {"message": "posestamped"}),
    "small-noids.mcap": ("mcap", {"empty_ids": True}),
}


def _write(out: Path, fmt: str, sim, opts: dict) -> None:
    from tracelab.ingest.tableio import labels_path_for, write_labels
    from tracelab.synth import writers

    if out.exists():
        shutil.rmtree(out) if out.is_dir() else out.unlink()
    writers.get_writer(fmt)(out, sim, **opts)
    writers.atomic_output(labels_path_for(out), sim.labels, write=write_labels)


def make(out_dir: Path) -> list[Path]:
    from tracelab.synth.simulate import simulate

    out_dir.mkdir(parents=True, exist_ok=True)
    small = simulate(n_tracks=SMALL_TRACKS, seed=SEED)
    written = []
    for name, (fmt, opts) in SMALL.items():
        _write(out_dir / name, fmt, small, opts)
        written.append(out_dir / name)
    big = simulate(n_tracks=BIG_TRACKS, seed=SEED)
    _write(out_dir / "intersection.mcap", "mcap", big, {})
    written.append(out_dir / "intersection.mcap")
    return written


def _size(p: Path) -> int:
    return sum(f.stat().st_size for f in p.rglob("*") if f.is_file()) if p.is_dir() else p.stat().st_size


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "sample_logs"), help="output directory (default: sample_logs/)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    make(out)
    total = _size(out)
    print(f"wrote {out} ({total / 1e6:.2f} MB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

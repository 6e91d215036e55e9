"""Regenerate ``docs/screenshots/*.png``: each view of the bundled sample's recording, rendered
by the real Rerun viewer with ``rrd-screenshot`` (headless, software Vulkan).

    python scripts/screenshots.py [--rrd REC.rrd] [--out docs/screenshots] [--tool PATH]

Without ``--rrd`` the recording is made first: ``tracelab run sample_logs/intersection.mcap
--rrd`` in a temporary session. The tool is ``--tool``, else ``$RRD_SCREENSHOT``, else
``rrd-screenshot`` on PATH; it needs ``apt-get install -y --no-install-recommends
mesa-vulkan-drivers libvulkan1`` (it says so when that is missing, exit 3).
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "sample_logs" / "intersection.mcap"

#: file name -> the tool's options (views by the blueprint's names; times on the per-track clock)
SHOTS = {
    "overview.png": ["--time", "40%"],
    "map.png": ["--time", "40%", "--view", "map", "--maximize", "map", "--hide", "all"],
    "distances.png": ["--time", "end", "--view", "one track per movement", "--maximize", "one track per movement",
                      "--hide", "all"],
    "distances_all.png": ["--time", "end", "--view", "all replayed tracks", "--maximize", "all replayed tracks",
                          "--hide", "all"],
    "decisions.png": ["--time", "end", "--view", "decisions", "--maximize", "decisions", "--hide", "all"],
}


def find_tool(explicit: str | None) -> str:
    for cand in (explicit, os.environ.get("RRD_SCREENSHOT"), shutil.which("rrd-screenshot")):
        if cand and Path(cand).is_file():
            return cand
    raise SystemExit("rrd-screenshot not found: pass --tool PATH or set RRD_SCREENSHOT")


def make_recording(workdir: Path) -> Path:
    rrd = workdir / "sample.rrd"
    cmd = [sys.executable, "-m", "tracelab", "run", str(SAMPLE), "--session", str(workdir / "session"), "--rrd", str(rrd), "-q"]
    print("recording:", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True, cwd=ROOT)
    return rrd


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rrd", type=Path, default=None, help="the recording (default: made from the bundled sample)")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "screenshots")
    ap.add_argument("--tool", default=None, help="path of rrd-screenshot")
    ap.add_argument("--size", default="1600x1000")
    a = ap.parse_args(argv)
    tool = find_tool(a.tool)
    a.out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="tracelab-screenshots-") as tmp:
        rrd = a.rrd or make_recording(Path(tmp))
        failed = []
        for name, opts in SHOTS.items():
            cmd = [sys.executable, tool, str(rrd), str(a.out / name), "--size", a.size, *opts]
            r = subprocess.run(cmd, capture_output=True, text=True, check=False)
            print(f"{name:18s} {'ok' if r.returncode == 0 else f'FAILED ({r.returncode})'}  {r.stdout.strip() or r.stderr.strip()[-300:]}",
                  flush=True)
            if r.returncode != 0:
                failed.append(name)
                if r.returncode == 3:  # a missing dependency: the same for every shot
                    break
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())

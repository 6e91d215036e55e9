"""Regenerate the reference digests of tests/golden/ (checked by tests/test_golden.py).

Only run this deliberately, when a change of behaviour is intended and reviewed: the digests
are the proof that a refactoring changed nothing.

    python scripts/golden.py                          # run the reference commands with this tree
    python scripts/golden.py --from /work/golden --repo /work/main
                                                      # digest artifacts made earlier (by
                                                      # another checkout, at repo --repo)
    python scripts/golden.py --check                  # rerun and compare, print differences

The reference commands (run from the repository root) are in ``tests/goldens.py: RUNS``:
``tracelab run sample_logs/intersection.mcap --along arc|time``, ``tracelab evaluate
--approaches 1 --seed 0 --json`` and ``tracelab classify sample_logs/small.mcap --model
SESSION --out DIR`` for both sessions.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests import goldens  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--from", dest="src", type=Path, help="digest this directory of earlier artifacts instead of running")
    ap.add_argument("--repo", type=Path, default=ROOT, help="the repository the artifacts were made in (paths inside them)")
    ap.add_argument("--out", type=Path, default=goldens.GOLDEN_DIR, help="where to write the digests")
    ap.add_argument("--check", action="store_true", help="compare with the stored digests instead of writing")
    a = ap.parse_args(argv)
    if a.src is not None:
        digests = goldens.from_reference_dir(a.src, a.repo)
    else:
        with tempfile.TemporaryDirectory() as tmp:
            digests = goldens.produce(ROOT, Path(tmp))
    if a.check:
        ref = goldens.load(a.out)
        diffs = [f"{run}: {d}" for run in sorted(set(ref) | set(digests))
                 for d in (goldens.compare_dirs(ref[run], digests[run]) if run in ref and run in digests
                           else [f"run {'missing' if run in ref else 'not in the reference'}"])]
        print("\n".join(diffs) or "same")
        return 1 if diffs else 0
    goldens.write(digests, a.out)
    print(f"wrote {', '.join(sorted(digests))} to {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

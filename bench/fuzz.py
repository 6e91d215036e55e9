"""Fuzz the importers: N seeded mutants of the seven sample formats, outcomes tabulated.

    python bench/fuzz.py              # 10,000 mutants (about 1/7 per format)
    python bench/fuzz.py -n 700       # fewer
    python bench/fuzz.py --json out.json

Mutations and outcomes are those of ``tests/ingest/fuzzing.py`` (truncate, flip, zero,
duplicate, huge length; clean error, faithful, counted change, unverifiable change, silent
change, traceback, hang). Target (issue 14): 0 tracebacks, 0 hangs, 0 silent changes. Exit
status 1 if any mutant ended in one of those, with the first few listed.
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.ingest.fuzzing import FAILURES, FORMATS, KINDS, OUTCOMES, Fuzzer  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="fuzz the importers with seeded mutants of the sample logs")
    ap.add_argument("-n", type=int, default=10_000, help="number of mutants in all (default 10000)")
    ap.add_argument("--start", type=int, default=0, help="first mutant number (to resume or split a run)")
    ap.add_argument("--timeout", type=int, default=30, help="seconds per mutant before it counts as a hang")
    ap.add_argument("--json", default=None, help="also write the counts and failures to this file")
    args = ap.parse_args(argv)
    per = -(-args.n // len(FORMATS))
    table: dict[str, collections.Counter] = {}
    by_kind: dict[str, collections.Counter] = {k: collections.Counter() for k in KINDS}
    failures = []
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="tracelab-fuzz-") as tmp:
        for name in FORMATS:
            fz = Fuzzer(name, Path(tmp), timeout=args.timeout)
            c = table[name] = collections.Counter()
            for trial in range(args.start, args.start + per):
                kind, outcome, detail = fz.run(trial)
                c[outcome] += 1
                by_kind[kind][outcome] += 1
                if outcome in FAILURES:
                    failures.append({"format": name, "mutant": trial, "kind": kind, "outcome": outcome, "detail": detail})
            print(f"  {name}: {sum(c.values())} mutants in {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    cols = [o for o in OUTCOMES]
    w = max(len(n) for n in FORMATS) + 2
    print(f"{per * len(FORMATS)} mutants ({per} per format), {time.perf_counter() - t0:.0f} s")
    print("format".ljust(w) + "".join(f"{c:>22}" for c in cols))
    total = collections.Counter()
    for name, c in table.items():
        total.update(c)
        print(name.ljust(w) + "".join(f"{c[o]:>22}" for o in cols))
    print("all".ljust(w) + "".join(f"{total[o]:>22}" for o in cols))
    print()
    print("mutation".ljust(w) + "".join(f"{c:>22}" for c in cols))
    for kind, c in by_kind.items():
        print(kind.ljust(w) + "".join(f"{c[o]:>22}" for o in cols))
    bad = sum(total[o] for o in FAILURES)
    print(f"\ntarget: 0 tracebacks, 0 hangs, 0 silent changes: {'met' if not bad else f'NOT met ({bad})'}")
    for f in failures[:20]:
        print(f"  {f['format']} mutant {f['mutant']} ({f['kind']}): {f['outcome']}: {f['detail']}")
    if args.json:
        Path(args.json).write_text(json.dumps({"per_format": {k: dict(v) for k, v in table.items()},
                                               "per_kind": {k: dict(v) for k, v in by_kind.items()},
                                               "failures": failures}, indent=1))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())

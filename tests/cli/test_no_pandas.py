"""The command-line process does not import pandas (pyarrow would, 0.2-0.7 s, for
conversions no command uses; issue 15), and a caller of ``main(argv)`` keeps it."""

from __future__ import annotations

import importlib.util
import subprocess
import sys

import pytest

from tests.conftest import ROOT

pytestmark = pytest.mark.skipif(importlib.util.find_spec("pandas") is None, reason="pandas not installed")

SCRIPT = """
import runpy, sys
sys.argv = ["tracelab", "ingest", sys.argv[1], "-o", sys.argv[2], "-q"]
try:
    runpy.run_module("tracelab", run_name="__main__")
except SystemExit as e:
    assert e.code == 0, e.code
import pyarrow as pa
pa.table({"x": pa.array([1.0])})  # pyarrow looked for pandas at least once by now
print("pandas" in sys.modules)
"""


def test_cli_process_writes_parquet_without_pandas(tmp_path):
    out = tmp_path / "det.parquet"
    r = subprocess.run([sys.executable, "-c", SCRIPT, str(ROOT / "sample_logs" / "small.csv"), str(out)], cwd=ROOT,
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip().splitlines()[-1] == "False"
    assert out.stat().st_size > 0


def test_main_with_argv_leaves_pandas_importable(tmp_path):
    code = ("import sys; from tracelab.cli.app import main; "
            f"rc = main(['ingest', {str(ROOT / 'sample_logs' / 'small.csv')!r}, '-o', {str(tmp_path / 'd.parquet')!r}, '-q']); "
            "import pandas; print(rc)")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip().splitlines()[-1] == "0"

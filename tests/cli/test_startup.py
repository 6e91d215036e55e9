"""Start-up of the command line (issue 15): what ``tracelab --help`` loads.

Not a timing test (timings depend on the machine's load; ``bench/startup.py`` measures
them): each case runs in a fresh interpreter and checks ``sys.modules`` afterwards, so a
heavy import slipping back onto the help path fails here whatever the load.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

#: never loaded by ``import tracelab.cli.app`` + parsing ``--help`` / ``--version`` / bad usage
HEAVY = ("numpy", "scipy", "pyarrow", "pandas", "rich", "numba", "sklearn", "rerun", "cv2", "mcap", "rosbags")
#: nor any tracelab module below the CLI, nor the CLI's runner and console
LAYERS = ("tracelab.data", "tracelab.ingest", "tracelab.method", "tracelab.synth", "tracelab.session",
          "tracelab.sinks", "tracelab.pipeline", "tracelab.experiments", "tracelab.api",
          "tracelab.cli.console", "tracelab.cli.execute")

PROBE = r"""
import json, sys
from tracelab.cli import app
code = None
argv = json.loads(sys.argv[1])
if argv is None:
    app.build_parser([])
    app.build_parser(["--help"])
else:
    try:
        code = app.main(argv)
    except SystemExit as e:
        code = e.code
print(json.dumps({"code": code, "modules": sorted(sys.modules)}))
"""


def _loaded(argv, code=PROBE):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, "-c", code, json.dumps(argv)], capture_output=True, text=True, env=env,
                       cwd=ROOT, timeout=120)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    return out["code"], out["modules"]


def _heavy(modules):
    return sorted(m for m in modules if any(m == h or m.startswith(h + ".") for h in HEAVY + LAYERS))


@pytest.mark.parametrize(
    "argv, code",
    [
        (None, None),  # import + build the parser
        (["--help"], 0),
        ([], 2),  # no command: the help, exit 2
        (["--version"], 0),
        (["bogus"], 2),  # bad usage
        (["-q", "--help"], 0),
        # a command's --help and bad usage load its parser (argparse), not its handler; run and
        # audit read the method parameters' defaults from tracelab.defaults, not the pipeline
        (["run", "--help"], 0),
        (["audit", "--help"], 0),
        (["run", "--no-such-flag"], 2),
        (["simulate", "--help"], 0),
        (["ingest", "--help"], 0),
        (["evaluate", "--help"], 0),
        (["classify", "--help"], 0),
        (["view", "--help"], 0),
        (["predict", "--help"], 0),
        (["classify"], 2),  # missing arguments
        (["simulate", "--no-such-flag"], 2),
    ],
)
def test_help_path_loads_nothing_heavy(argv, code):
    got, modules = _loaded(argv)
    assert got == code
    assert "argparse" in modules and "tracelab.cli.app" in modules  # the probe did run the CLI
    assert _heavy(modules) == []


def test_import_tracelab_loads_nothing_heavy():
    _, modules = _loaded(None, code="import json, sys\nimport tracelab\n"
                         "print(json.dumps({'code': None, 'modules': sorted(sys.modules)}))")
    assert "tracelab" in modules
    assert _heavy(modules) == []


def test_the_help_lists_the_params_fields():
    """The table the parsers read the method parameters from (:data:`tracelab.defaults.PARAMS`,
    importing nothing) is the Params dataclass's fields, names, annotations and defaults; the
    run defaults are the pipeline's."""
    from tracelab import defaults
    from tracelab.pipeline import RUN_DEFAULTS, param_fields

    assert list(defaults.PARAMS) == param_fields()
    assert RUN_DEFAULTS is defaults.RUN_DEFAULTS


def test_the_probe_sees_a_heavy_import(tmp_path):
    """The check can fail: ``audit`` of a log loads the pipeline (numpy ...) before it finds the
    log missing (exit 2); running a command loads its handler, the runner and its console."""
    got, modules = _loaded(["audit", str(ROOT / "no-such.mcap"), "--session", str(tmp_path / "session")])
    assert got == 2
    assert "numpy" in _heavy(modules) and "tracelab.pipeline" in modules
    got, modules = _loaded(["run", "--help"])
    assert got == 0 and "tracelab.cli.parsers.run" in modules
    assert "tracelab.cli.commands.run" not in modules  # the parser only, not the handler
    got, modules = _loaded(["classify", str(ROOT / "no-such.mcap"), "--model", str(ROOT / "no-such")])
    assert got == 2
    assert {"rich", "tracelab.cli.execute", "tracelab.cli.console"} <= set(_heavy(modules))


def _help(parser, name):
    """What ``tracelab NAME --help`` prints with this parser."""
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit) as e:
        parser.parse_args([name, "--help"])
    assert e.value.code == 0
    return out.getvalue()


def test_a_command_without_parser_module_registers_from_its_handler_module(monkeypatch):
    """The fallback for a command whose ``register`` is in its handler module (as every command's
    was): same parser, byte for byte, and ``func`` set by that ``register``."""
    from tracelab.cli import app
    from tracelab.cli.commands import classify

    light = {name: _help(app.build_parser([name]), name) for name in app.COMMANDS}
    monkeypatch.setattr(app, "PARSER_MODULE", "tracelab.cli.parsers.no_such_{}")
    for name in app.COMMANDS:
        assert _help(app.build_parser([name]), name) == light[name], name
    args = app.build_parser(["classify"]).parse_args(["classify", "x.mcap", "--model", "m"])
    assert args.func is classify.handler

"""Shared fixtures: the repository's paths, the bundled sample logs, the optional real data.

* ``repo_root`` / ``ROOT``: the clone (the directory holding ``pyproject.toml``);
* ``sample_logs`` / ``SAMPLE_LOGS``: ``<repo>/sample_logs`` (bundled, always present);
* ``real_data_dir`` / ``REAL_DATA``: the optional real recordings, not in the repository:
  ``$TRACELAB_REAL_DATA`` if set, else ``<repo>/../shared/data/real``; in a git worktree the
  main clone's ``../shared/data/real`` is tried too (so a worktree sees the same data);
* ``real_file(name)``: the path of one real recording, or the test is *skipped* with a reason
  saying where it was looked for (the only skip the suite allows: the data is optional).
"""

from __future__ import annotations

import importlib.util
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SAMPLE_LOGS = ROOT / "sample_logs"


def tracelab_cli(*args, env=None, cwd=None, check=None, timeout=300):
    """``python -m tracelab ARGS`` in a fresh process running this clone's code (PYTHONPATH),
    with no crash-test hook unless ``env`` sets ``TRACELAB_DEBUG_HOOK``; with ``check``, the
    exit code is asserted (stdout/stderr tails in the message)."""
    e = dict(os.environ)
    e.pop("TRACELAB_DEBUG_HOOK", None)
    e.update(env or {})
    e["PYTHONPATH"] = str(ROOT) + os.pathsep + e.get("PYTHONPATH", "")
    r = subprocess.run([sys.executable, "-m", "tracelab", *map(str, args)], capture_output=True, text=True, env=e,
                       cwd=cwd, timeout=timeout)
    if check is not None:
        assert r.returncode == check, (r.returncode, r.stdout[-2000:], r.stderr[-2000:])
    return r


def main_clone(root: Path) -> Path | None:
    """The main working tree of a git worktree (``.git`` is then a file ``gitdir: <main>/.git/worktrees/x``)."""
    dotgit = root / ".git"
    if not dotgit.is_file():
        return None
    line = dotgit.read_text().strip()
    if not line.startswith("gitdir:"):
        return None
    gitdir = Path(line.split(":", 1)[1].strip())
    # <main>/.git/worktrees/<name>
    return gitdir.parents[2] if len(gitdir.parents) >= 3 and gitdir.parent.name == "worktrees" else None


def real_data_candidates(root: Path = ROOT) -> list[Path]:
    out = []
    if os.environ.get("TRACELAB_REAL_DATA"):
        out.append(Path(os.environ["TRACELAB_REAL_DATA"]))
    out.append(root.parent / "shared" / "data" / "real")
    main = main_clone(root)
    if main is not None:
        out.append(main.parent / "shared" / "data" / "real")
    return out


def _find_real_data() -> Path:
    cands = real_data_candidates()
    return next((c for c in cands if c.is_dir()), cands[0])


REAL_DATA = _find_real_data()


def real_path(name: str) -> Path:
    """The path of a real recording (it may not exist: see :func:`real_file`)."""
    return REAL_DATA / name


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return ROOT


@pytest.fixture(scope="session")
def sample_logs() -> Path:
    assert SAMPLE_LOGS.is_dir(), f"bundled sample logs missing: {SAMPLE_LOGS}"
    return SAMPLE_LOGS


@pytest.fixture(scope="session")
def real_data_dir() -> Path:
    return REAL_DATA


@pytest.fixture(scope="session")
def real_file():
    """``real_file("vtp-crossroad-DJI_0592.txt")`` -> Path, or skip when the optional data is absent."""

    def get(name: str) -> Path:
        p = real_path(name)
        if not p.is_file():
            looked = ", ".join(str(c / name) for c in real_data_candidates())
            pytest.skip(f"optional real recording {name!r} not found (looked in {looked}; set TRACELAB_REAL_DATA)")
        return p

    return get


def stop_process_group(proc: subprocess.Popen, timeout: float = 10) -> None:
    """Stop a process started with ``start_new_session=True`` and everything it started: the
    ``rerun`` entry point is a Python wrapper whose viewer binary is its child, and
    terminating only the wrapper left the viewer running (orphaned) after the test."""
    def group(sig):
        try:
            os.killpg(proc.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass
    group(signal.SIGTERM)
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        pass
    group(signal.SIGKILL)  # whatever of the group is still there
    proc.wait(timeout=timeout)


def build_aot(out: Path, builder: str, name: str):
    """An ahead-of-time kernel extension built into the directory ``out`` by the ``build``
    entry point of the module ``builder`` (the one setup.py runs), in a child process, and
    loaded as the module ``name``."""
    r = subprocess.run([sys.executable, "-c", f"import sys; from {builder} import build; print(build(sys.argv[1]))", str(out)],
                       cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    spec = importlib.util.spec_from_file_location(name, r.stdout.strip().splitlines()[-1])
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod

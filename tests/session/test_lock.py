"""The session lock (tracelab.session.lock): runs exclusive, readers shared; a run in progress
refused by readers with its pid; a planted ``.lock`` (link, hard link, directory) refused in one
line and never written through (issue 14)."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from tracelab.errors import UsageError
from tracelab.session import files as F
from tracelab.session import lock as L
from tracelab.session.directory import Session

ROOT = Path(__file__).resolve().parents[2]


def _session(tmp_path) -> Session:
    s = Session(tmp_path / "S")
    art = F.atomic_write_bytes(s.file("a.bin"), b"A1")
    s.commit("a", "k", [art], 0.1)
    art = F.atomic_write_bytes(s.file("b.bin"), b"B1")
    s.commit("b", "k", [art], 0.1)
    return s


def test_reader_refuses_a_run_in_progress_naming_its_pid(tmp_path):
    run = _session(tmp_path)
    run.lock()
    try:
        with pytest.raises(UsageError, match=rf"run in progress \(pid {os.getpid()}\)"):
            Session(run.path, create=False)._bytes("a.bin")
        assert run._bytes("a.bin") == b"A1"  # the run reads its own session
    finally:
        run.unlock()
    assert Session(run.path, create=False)._bytes("a.bin") == b"A1"


def test_reader_in_another_process_sees_the_pid(tmp_path):
    run = _session(tmp_path)
    run.lock()
    code = ("import sys; from tracelab.session.directory import Session\n"
            "from tracelab.errors import UsageError\n"
            "try:\n    Session(sys.argv[1], create=False)._bytes('a.bin')\n"
            "except UsageError as e:\n    print(e); sys.exit(3)\n")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    r = subprocess.run([sys.executable, "-c", code, str(run.path)], capture_output=True, text=True, env=env)
    run.unlock()
    assert r.returncode == 3 and f"pid {os.getpid()}" in r.stdout and str(run.path) in r.stdout


def test_a_run_waits_for_readers_then_takes_the_session(tmp_path, monkeypatch):
    s = _session(tmp_path)
    reader = Session(s.path, create=False)
    held = threading.Event()

    def read():
        with reader.reading():
            held.set()
            time.sleep(0.6)

    th = threading.Thread(target=read)
    th.start()
    held.wait(5)
    t0 = time.monotonic()
    run = Session(s.path)
    run.lock()  # waits for the reader
    waited = time.monotonic() - t0
    run.unlock()
    th.join()
    assert 0.3 < waited < 5


def test_a_run_gives_up_on_a_reader_that_does_not_finish(tmp_path, monkeypatch):
    s = _session(tmp_path)
    monkeypatch.setattr(L, "READER_WAIT_S", 0.2)
    reader = Session(s.path, create=False)
    with reader.reading():
        with pytest.raises(UsageError, match="read by another tracelab process"):
            Session(s.path).lock()
    Session(s.path).lock()  # free again


def test_one_session_never_mixes_two_runs(tmp_path):
    s = _session(tmp_path)
    reader = Session(s.path, create=False)
    assert reader._bytes("a.bin") == b"A1"
    run = Session(s.path)  # another run rewrites both stages
    run.lock()
    for n, c in (("a", b"A2"), ("b", b"B2")):
        run.commit(n, "k2", [F.atomic_write_bytes(run.file(f"{n}.bin"), c)], 0.1)
    run.unlock()
    with pytest.raises(UsageError, match="changed by another run since it was opened"):
        reader._bytes("b.bin")
    assert Session(s.path, create=False)._bytes("b.bin") == b"B2"  # a new Session reads the new run


def test_incomplete_manifest_is_refused(tmp_path):
    s = _session(tmp_path)
    s.manifest["complete"] = False  # what tracelab run writes first; a killed run leaves it so
    s.save_manifest()
    with pytest.raises(UsageError, match="is incomplete"):
        Session(s.path, create=False)._bytes("a.bin")
    s.manifest["complete"] = True
    s.save_manifest()
    assert Session(s.path, create=False)._bytes("a.bin") == b"A1"


@pytest.mark.parametrize("kind", ["symlink", "hardlink", "fifo"])
def test_planted_lock_link_is_refused_and_its_target_untouched(tmp_path, kind):
    s = _session(tmp_path)
    victim = tmp_path / "victim.txt"
    victim.write_text("precious data\n")
    (s.path / ".lock").unlink(missing_ok=True)
    if kind == "fifo":
        os.mkfifo(s.path / ".lock")  # would block an open without O_NONBLOCK
    else:
        (os.symlink if kind == "symlink" else os.link)(victim, s.path / ".lock")
    why = r"\.lock is (a symbolic link|a hard link|not a regular file)"
    with pytest.raises(UsageError, match=why):
        Session(s.path).lock()
    with pytest.raises(UsageError, match=why):
        Session(s.path, create=False)._bytes("a.bin")
    assert victim.read_text() == "precious data\n"


def test_lock_as_a_directory_is_one_line_exit_2(tmp_path):
    s = _session(tmp_path)
    (s.path / ".lock").unlink(missing_ok=True)
    (s.path / ".lock").mkdir()
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop("TRACELAB_DEBUG_HOOK", None)
    for args in (["audit", s.path], ["view", s.path], ["run", tmp_path / "none.csv", "--session", s.path]):
        r = subprocess.run([sys.executable, "-m", "tracelab", *map(str, args)], capture_output=True, text=True, env=env,
                           timeout=120)
        assert r.returncode == 2 and "Traceback" not in r.stderr, (args, r.stderr)
        assert r.stderr.strip().splitlines() == [f"error: {s.path / '.lock'} is a directory; tracelab will not use it "
                                                 "as the session lock: remove it"], (args, r.stderr)

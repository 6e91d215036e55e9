"""Readers of a session (``tracelab view``, ``audit``, ``classify --model SESSION``, the API's
Session) never crash and never mix two runs (issue 14): a real ``tracelab run`` that changes K is
SIGKILLed between its cluster and model stages; every reader then refuses the session in one
line (exit 2) instead of an IndexError or the old model with the new clusters; the next run
finishes it and the readers read it. A run in progress is refused with its pid. A planted
``recording.rrd.tmp`` link does not make ``view`` overwrite its target."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import tracelab
from tests.conftest import tracelab_cli
from tracelab.errors import UsageError
from tracelab.ingest.tableio import write_detections, write_labels
from tracelab.synth.simulate import simulate

ROOT = Path(__file__).resolve().parents[2]


def _env(hook=None):
    e = dict(os.environ)
    e.pop("TRACELAB_DEBUG_HOOK", None)
    if hook:
        e["TRACELAB_DEBUG_HOOK"] = hook
    e["PYTHONPATH"] = str(ROOT) + os.pathsep + e.get("PYTHONPATH", "")
    return e


def tl(*args, hook=None):
    return tracelab_cli(*args, env={"TRACELAB_DEBUG_HOOK": hook} if hook else None)


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    d = tmp_path_factory.mktemp("readers")
    sim = simulate(n_tracks=160, seed=5)
    write_detections(d / "log.parquet", sim.detections)
    write_labels(d / "log.labels.csv", sim.labels)
    return d / "log.parquet"


def _one_line_exit_2(r, *needles):
    assert r.returncode == 2 and "Traceback" not in r.stderr, (r.returncode, r.stderr[-3000:])
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    for n in needles:
        assert n in lines[0], (n, lines[0])


def test_readers_refuse_a_session_left_between_stages_by_a_killed_run(log, tmp_path, capsys):
    S = tmp_path / "S"
    r = tl("run", log, "--session", S, "--k", "3", "--along", "time", "-q")
    assert r.returncode == 0, r.stderr
    # K 3 -> 4, killed once the new clusters are committed, before the model stage
    r = tl("run", log, "--session", S, "--k", "4", "--along", "time", "-q", hook="kill=committed:cluster")
    assert r.returncode == -signal.SIGKILL
    m = json.loads((S / "manifest.json").read_text())
    assert m["complete"] is False and m["stages"]["cluster"]["counts"]["k"] == 4
    assert m["stages"]["model"]["counts"]["k"] == 3  # the premise: a stale model beside the new clusters
    other = tmp_path / "other.parquet"
    write_detections(other, simulate(n_tracks=20, seed=6).detections)
    for args in (["audit", S], ["audit", S, "--json"], ["view", S, "--rrd", tmp_path / "v.rrd"],
                 ["classify", other, "--model", S, "--out", tmp_path / "out"]):
        _one_line_exit_2(tl(*args), f"session {S} is incomplete")
    assert not (tmp_path / "v.rrd").exists() and not (tmp_path / "out" / "final.parquet").exists()
    with pytest.raises(UsageError, match="is incomplete"):
        tracelab.Session(S).model()
    # the bare model file is still a consistent (old) model: it may be read on its own
    assert tracelab.Session(S).file("model.npz").is_file()
    # even marked complete (as by hand, or a manifest without the flag), the mismatch is refused
    S2 = tmp_path / "S2"
    shutil.copytree(S, S2, ignore=shutil.ignore_patterns(".lock"))
    m["complete"] = True
    (S2 / "manifest.json").write_text(json.dumps(m))
    from tracelab.cli.app import main

    for args in (["audit", S2], ["view", S2, "--rrd", tmp_path / "v.rrd"],
                 ["classify", other, "--model", S2, "--out", tmp_path / "out"]):
        rc = main([str(a) for a in args])
        err = capsys.readouterr().err
        assert rc == 2 and "Traceback" not in err and len(err.strip().splitlines()) == 1, (args, err)
        assert "its model has 3 clusters, its clustering 4" in err, err
    assert not (tmp_path / "v.rrd").exists() and not (tmp_path / "out" / "final.parquet").exists()
    # the next run finishes the session; the readers then see one run, K = 4 throughout
    r = tl("run", log, "--session", S, "--k", "4", "--along", "time", "-q")
    assert r.returncode == 0, r.stderr
    r = tl("audit", S, "--json")
    assert r.returncode == 0, r.stderr
    a = json.loads(r.stdout)["sessions"][0]
    assert a["clusters"]["k"] == 4 and len(a["clusters"]["clusters"]) == 4
    s = tracelab.Session(S)
    assert s.model().k == 4 and s.clusters()[0].k == 4


def test_readers_refuse_a_run_in_progress_with_its_pid(log, tmp_path):
    S = tmp_path / "S"
    # a run that pauses 30 s after its first committed stage: the readers come meanwhile
    p = subprocess.Popen([sys.executable, "-m", "tracelab", "run", log, "--session", S, "--k", "3", "-q"],
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=_env("sleep=30"))
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            m = S / "manifest.json"
            if m.is_file() and json.loads(m.read_text()).get("stages") and (S / ".lock").read_text() == str(p.pid):
                break
            assert p.poll() is None
            time.sleep(0.2)
        else:
            pytest.fail("the run did not commit its first stage")
        r = tl("audit", S)
        _one_line_exit_2(r, f"session {S} has a tracelab run in progress (pid {p.pid})")
        _one_line_exit_2(tl("view", S), f"(pid {p.pid})")
        with pytest.raises(UsageError, match=f"run in progress \\(pid {p.pid}\\)"):
            tracelab.Session(S).model()
        _one_line_exit_2(tl("run", log, "--session", S, "-q"), f"in use by another tracelab run (pid {p.pid})")
    finally:
        p.kill()
        p.wait()


def test_view_does_not_write_through_a_planted_temporary_link(log, tmp_path):
    S = tmp_path / "S"
    assert tl("run", log, "--session", S, "--k", "3", "--along", "time", "-q").returncode == 0
    victim = tmp_path / "victim.txt"
    victim.write_text("precious data\n")
    os.symlink(victim, S / "recording.rrd.tmp")
    os.symlink(victim, tmp_path / "elsewhere.rrd.tmp")
    r = tl("view", S)
    assert r.returncode == 0, r.stderr
    r = tl("view", S, "--rrd", tmp_path / "elsewhere.rrd")
    assert r.returncode == 0, r.stderr
    assert victim.read_text() == "precious data\n"
    for rrd in (S / "recording.rrd", tmp_path / "elsewhere.rrd"):
        assert rrd.is_file() and not rrd.is_symlink() and rrd.read_bytes()[:4] == b"RRF2"
    # a planted final name is replaced, its target untouched
    (S / "recording.rrd").unlink()
    os.symlink(victim, S / "recording.rrd")
    assert tl("view", S).returncode == 0
    assert victim.read_text() == "precious data\n" and not (S / "recording.rrd").is_symlink()
    assert not [p for p in S.iterdir() if ".tmp-" in p.name]

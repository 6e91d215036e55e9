"""``tracelab view``'s viewer launch (--spawn, --connect, --serve) against the real ``rerun``
binary: a viewer that cannot start is reported, everything binds to localhost by default, and
--connect streams to a running (headless) viewer."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import time
from pathlib import Path

import pytest

pytest.importorskip("rerun")

from tests.conftest import stop_process_group
from tracelab import stages
from tracelab.cli.app import main
from tracelab.cli.commands import view
from tracelab.synth.simulate import simulate

needs_rerun = pytest.mark.skipif(shutil.which("rerun") is None, reason="rerun CLI not on PATH")


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    tr = stages.train(simulate(n_tracks=60, seed=0).detections, stages.Params(along="time", k=3))
    return tr.model.save(tmp_path_factory.mktemp("view") / "model.npz")


def _listening(port: int, host: str = "127.0.0.1") -> bool:
    try:
        socket.create_connection((host, port), timeout=0.5).close()
        return True
    except OSError:
        return False


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@needs_rerun
def test_spawn_reports_a_viewer_that_cannot_start(tmp_path, model_path, monkeypatch, capsys):
    if _listening(view.DEFAULT_PORT):
        pytest.skip(f"a viewer already listens on {view.DEFAULT_PORT}: it would take the file")
    for k in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"):  # no desktop: the native viewer cannot open a window
        monkeypatch.delenv(k, raising=False)
    out = tmp_path / "m.rrd"
    assert main(["view", str(model_path), "--rrd", str(out), "--spawn"]) == 2
    err = capsys.readouterr().err
    assert "the Rerun viewer did not start (exit " in err and "DISPLAY" in err, err
    assert out.is_file()  # the recording is written all the same
    assert not _listening(view.DEFAULT_PORT)  # nothing left behind


@needs_rerun
def test_viewer_binds_to_localhost_unless_told(tmp_path):
    p = tmp_path / "r.rrd"
    assert view.viewer_command(p, "127.0.0.1")[1:] == ["--bind", "127.0.0.1", str(p)]
    assert view.viewer_command(p, "0.0.0.0", serve=True)[1:] == ["--serve-web", "--bind", "0.0.0.0", str(p)]
    import argparse

    sub = argparse.ArgumentParser().add_subparsers()
    view.register(sub, argparse.ArgumentParser(add_help=False))
    assert sub.choices["view"].parse_args(["x", "--spawn"]).bind == "127.0.0.1"


def test_connect_needs_a_listening_viewer(tmp_path, model_path, capsys):
    port = _free_port()
    assert main(["view", str(model_path), "--rrd", str(tmp_path / "m.rrd"), "--connect", f"127.0.0.1:{port}"]) == 2
    assert f"no Rerun viewer listening at 127.0.0.1:{port}" in capsys.readouterr().err
    assert main(["view", str(model_path), "--connect", "http://somewhere:1"]) == 2
    with pytest.raises(SystemExit) as e:  # one way to open it (argparse: mutually exclusive)
        main(["view", str(model_path), "--spawn", "--serve"])
    assert e.value.code == 2


def test_proxy_url_forms():
    port = _free_port()
    with socket.socket() as srv:  # something listening, so the address is accepted
        srv.bind(("127.0.0.1", port))
        srv.listen()
        want = f"rerun+http://127.0.0.1:{port}/proxy"
        assert view.proxy_url(f"127.0.0.1:{port}") == want
        assert view.proxy_url(str(port)) == want
        assert view.proxy_url(want) == want
        assert view.proxy_url(f"rerun+http://127.0.0.1:{port}") == want


@pytest.mark.slow
@needs_rerun
def test_connect_streams_to_a_running_viewer(tmp_path, model_path):
    """A real headless viewer (software Vulkan) receives the recording and its blueprint."""
    from rerun.experimental import ViewerClient

    port = _free_port()
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    xdg = tmp_path / "xdg"
    xdg.mkdir(mode=0o700)
    env.update(WGPU_BACKEND="vulkan", CI="1", RERUN_APP_ONLY="true", XDG_RUNTIME_DIR=str(xdg))
    with open(tmp_path / "viewer.log", "w") as log:
        proc = subprocess.Popen(["rerun", "--headless", "--bind", "127.0.0.1", "--port", str(port), "--hide-welcome-screen"],
                                stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True)
        try:
            deadline = time.monotonic() + 60
            while not _listening(port) and proc.poll() is None and time.monotonic() < deadline:
                time.sleep(0.25)
            if proc.poll() is not None or not _listening(port):
                pytest.skip("the headless Rerun viewer did not start (software Vulkan missing? apt-get install "
                            f"mesa-vulkan-drivers libvulkan1): {Path(log.name).read_text()[-500:]}")
            assert main(["view", str(model_path), "--rrd", str(tmp_path / "m.rrd"), "--connect", f"127.0.0.1:{port}", "-q"]) == 0
            client = ViewerClient(f"rerun+http://127.0.0.1:{port}/proxy")
            st = None
            while time.monotonic() < deadline:
                st = client.get_state()
                if st.recordings and st.views:
                    break
                time.sleep(0.25)
            assert st is not None and any("model:model.npz" in r.store_id for r in st.recordings), st
            assert {v.view_class for v in st.views} >= {"2D", "TimeSeries", "TextLog"}
        finally:
            stop_process_group(proc)

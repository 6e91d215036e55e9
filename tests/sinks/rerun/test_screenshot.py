"""The bundled sample's recording rendered by the real Rerun viewer (its headless mode, software
Vulkan), looked at as pixels: the map is not blank and shows every cluster in its colour.

Needs Mesa's Vulkan driver (``apt-get install -y --no-install-recommends mesa-vulkan-drivers
libvulkan1``, which ``.ci/run`` installs); skipped, saying so, where the renderer is missing."""

from __future__ import annotations

import io
import os
import shutil
import socket
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rerun")
Image = pytest.importorskip("PIL.Image")  # pillow: a dependency of rerun-sdk

from tests.conftest import stop_process_group
from tracelab.cli.app import main
from tracelab.method.model import load_model
from tracelab.sinks.rerun.layout import TRACK_TIMELINE, cluster_colors

SAMPLE = Path(__file__).resolve().parents[3] / "sample_logs" / "intersection.mcap"
RENDERER_MISSING = ("Failed to get render context", "No suitable graphics adapter", "vulkan", "Vulkan", "libvulkan")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _render_map(rrd: Path, workdir: Path, at_s: float, timeline: str = TRACK_TIMELINE) -> np.ndarray:
    """The map view of ``rrd`` at ``at_s`` seconds of ``timeline``, as (H, W, 3) uint8."""
    from rerun.experimental import ViewerClient

    port = _free_port()
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    xdg = workdir / "xdg"
    xdg.mkdir(mode=0o700, exist_ok=True)
    env.update(WGPU_BACKEND="vulkan", CI="1", RERUN_APP_ONLY="true", XDG_RUNTIME_DIR=str(xdg))
    log_path = workdir / "viewer.log"
    with open(log_path, "w") as log:
        proc = subprocess.Popen(["rerun", "--headless", "--bind", "127.0.0.1", "--port", str(port), "--window-size", "1600x1000",
                                 "--hide-welcome-screen", str(rrd)],
                                stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True)
        try:
            deadline = time.monotonic() + 120
            client, st = None, None
            while time.monotonic() < deadline:
                if proc.poll() is not None:
                    text = log_path.read_text()
                    if any(s in text for s in RENDERER_MISSING):
                        pytest.skip("the Rerun viewer has no renderer here (apt-get install -y --no-install-recommends "
                                    f"mesa-vulkan-drivers libvulkan1): {text.strip().splitlines()[-1][:300]}")
                    raise AssertionError(f"the headless viewer exited {proc.returncode}: {text[-1500:]}")
                try:
                    client = client or ViewerClient(f"rerun+http://127.0.0.1:{port}/proxy")
                    st = client.get_state()
                    if st.recordings and st.views and not st.loading:
                        break
                except ConnectionError:  # not up yet
                    client = None
                time.sleep(0.25)
            assert st is not None and st.views, f"the recording did not load: {log_path.read_text()[-1500:]}"
            (map_view,) = [v for v in st.views if v.view_class == "2D" and v.name.startswith("map")]
            client.set_time(timeline, duration=at_s, play_state="paused")
            png, prev = client.take_screenshot(map_view.view_id), None
            for _ in range(8):  # let late chunks land: two equal captures
                time.sleep(0.5)
                prev, png = png, client.take_screenshot(map_view.view_id)
                if png == prev:
                    break
            return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))
        finally:
            stop_process_group(proc)


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("rerun") is None, reason="rerun CLI not on PATH")
def test_sample_map_in_the_real_viewer(tmp_path):
    rrd = tmp_path / "sample.rrd"
    assert main(["run", str(SAMPLE), "--session", str(tmp_path / "s"), "--rrd", str(rrd), "-q"]) == 0
    img = _render_map(rrd, tmp_path, at_s=1.5).astype(np.int64)
    h, w, _ = img.shape
    assert h > 200 and w > 200
    # not blank: a good part of the view differs from its background
    bg = np.median(img.reshape(-1, 3), axis=0)
    drawn = np.abs(img - bg).sum(axis=-1) > 60
    assert drawn.mean() > 0.05, f"only {drawn.mean():.1%} of the map is drawn"
    # every cluster shows in its own colour (its mean path and ellipses); the model reads
    # first: each cluster colour covers more of the map than the grey detections
    k = load_model(tmp_path / "s" / "model.npz").k
    cols = cluster_colors(k).astype(np.int64)
    near = [(np.abs(img - c).max(axis=-1) < 40).mean() for c in cols]
    for c, frac in enumerate(near):
        assert frac > 0.002, f"cluster {c} colour {cols[c].tolist()} on {frac:.3%} of the map"
    # the raw detections are faint: few bright grey pixels (they covered the model before)
    grey = ((img.max(axis=-1) - img.min(axis=-1) < 12) & (img.mean(axis=-1) > bg.mean() + 40)).mean()
    assert grey < 0.5 * min(near), f"grey {grey:.3%} vs cluster colours {[f'{f:.3%}' for f in near]}"

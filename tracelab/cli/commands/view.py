"""``tracelab view RUN_OR_SESSION [--rrd PATH] [--spawn | --connect ADDRESS | --serve] [--bind IP]``:
write (and optionally open) the Rerun recording of a run.

* a session directory (``manifest.json``): the recording is rebuilt from its artifacts (model,
  tracks, trajectories, clusters, classifications, detections); default output
  ``SESSION/recording.rrd``, recording id ``session:<directory name>``.
* a model ``.npz`` with ``--detections TABLE`` (CSV/Parquet): the table is preprocessed and
  classified in-process with the model's parameters and shown with the model; default output
  next to the model, ``<model>.rrd``.

Viewer (``rerun``, shipped with rerun-sdk), all bound to ``--bind`` (default 127.0.0.1, this machine only):

* ``--spawn`` starts the native viewer on the file (``rerun --bind IP FILE``); when it exits within
  a few seconds with an error (no display, no GPU driver, ...) the command fails with its error
  (exit 2). A viewer already running on the port receives the file instead (exit 0).
* ``--connect ADDRESS`` streams the recording, as it is written, to a running viewer: ``HOST:PORT``,
  a port, or a ``rerun+http://HOST:PORT/proxy`` URL (default port 9876).
* ``--serve`` serves the web viewer with the file on http://IP:9090 (``rerun --serve-web``) until
  interrupted.
"""

from __future__ import annotations

import shutil
import socket
import subprocess
import tempfile
from pathlib import Path
from urllib.parse import urlparse

from tracelab.cli.parsers import view as parser
from tracelab.errors import InputError, UsageError
from tracelab.ingest.tableio import read_detections
from tracelab.method.model import load_model
from tracelab.method.stages import Params
from tracelab.pipeline import chain
from tracelab.pipeline.recording import session_inputs
from tracelab.session.directory import Session, is_session
from tracelab.sinks.rerun import DEFAULT_MAX_REPLAY, TestInput, write_recording


def register(sub, common) -> None:
    """Add the ``view`` parser (:mod:`tracelab.cli.parsers.view`) with this module's handler."""
    parser.register(sub, common).set_defaults(func=handler)


def _max_replay(v):
    if v is None:
        return DEFAULT_MAX_REPLAY
    return None if v < 0 else v


def inputs_from_session(path: Path) -> dict:
    """See :func:`tracelab.pipeline.recording.session_inputs`."""
    return session_inputs(Session(path, create=False))


def inputs_from_model(model_path: Path, det_path: Path | None) -> dict:
    """A model ``.npz`` (and optionally a detections table, classified here)."""
    model = load_model(model_path)
    out: dict = {"model": model, "recording_id": f"model:{model_path.name}" + (f":{det_path.name}" if det_path else "")}
    if det_path is None:
        return out
    det = read_detections(det_path)
    method = model.params.get("method", {}) if isinstance(model.params, dict) else {}
    try:
        p = Params.from_dict(method) if method else Params(along="time")
    except (UsageError, TypeError):
        p = Params(along="time")
    res = chain.test(model, det, p)
    if len(res.tracks) == 0:
        raise InputError(f"{det_path}: no usable tracks after preprocessing")
    out["detections"] = det
    out["test"] = TestInput(res.tracks, res.replay, rule=p.rule)
    return out


def handler(args, console) -> int:
    target = Path(args.target)
    if target.is_dir():
        if not is_session(target):
            raise UsageError(f"{target} is not a tracelab session (no manifest.json); run tracelab run first")
        kw = inputs_from_session(target)
        default_out = target / "recording.rrd"
    elif target.is_file():
        kw = inputs_from_model(target, args.detections)
        default_out = target.with_suffix(".rrd")
    else:
        raise UsageError(f"{target} does not exist: give a session directory or a model .npz")
    if args.detections is not None and target.is_dir():
        raise UsageError("--detections goes with a model .npz, not a session")
    if args.recording_id:
        kw["recording_id"] = args.recording_id
    out = args.rrd or default_out
    connect = proxy_url(args.connect) if args.connect else None
    path = write_recording(out, max_replay=_max_replay(args.max_replay), connect=connect, **kw)
    console.info(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB); open it with: rerun {path}")
    if connect:
        console.info(f"streamed to the viewer at {connect}")
    if args.spawn:
        spawn_viewer(path, args.bind, console)
    elif args.serve:
        return serve_viewer(path, args.bind, console)
    return 0


# ------------------------------------------------------------------------------ the viewer
SPAWN_GRACE_S = 4.0  # a viewer that cannot start exits within this (no display: ~0.1 s)
DEFAULT_PORT = 9876


def _rerun_exe() -> str:
    exe = shutil.which("rerun")
    if exe is None:
        raise UsageError("the rerun viewer is not on PATH (it ships with rerun-sdk); open the file yourself")
    return exe


def viewer_command(path: Path, bind: str, serve: bool = False) -> list[str]:
    """The ``rerun`` command line: the native viewer on the file, or (``serve``) the web viewer."""
    return [_rerun_exe(), *(["--serve-web"] if serve else []), "--bind", bind, str(path)]


def _error_line(log: str) -> str:
    """The viewer's own error: its last line starting with ``Error``, else its last line."""
    lines = [ln.strip() for ln in log.splitlines() if ln.strip()]
    errs = [ln for ln in lines if ln.startswith("Error") or " ERROR " in ln or "panicked" in ln]
    return (errs or lines or ["(no output)"])[-1]


def spawn_viewer(path: Path, bind: str, console) -> None:
    """``rerun --bind BIND FILE`` in its own session. Waits up to ``SPAWN_GRACE_S`` for it to
    fail: an exit with an error raises (with the viewer's error); exit 0 means a viewer already
    running took the file; still running means it started."""
    with tempfile.TemporaryFile() as log:
        proc = subprocess.Popen(viewer_command(path, bind), stdin=subprocess.DEVNULL, stdout=log,
                                stderr=subprocess.STDOUT, start_new_session=True)
        try:
            rc = proc.wait(timeout=SPAWN_GRACE_S)
        except subprocess.TimeoutExpired:
            console.info(f"Rerun viewer started (pid {proc.pid}, listening on {bind}:{DEFAULT_PORT})")
            return
        if rc == 0:
            console.info("the recording was sent to the Rerun viewer already running")
            return
        log.seek(0)
        err = _error_line(log.read().decode(errors="replace"))
    raise UsageError(f"the Rerun viewer did not start (exit {rc}): {err}; "
                     f"the file is written: try --serve (web viewer) or --connect ADDRESS, or open {path} elsewhere")


def serve_viewer(path: Path, bind: str, console) -> int:
    """``rerun --serve-web --bind BIND FILE`` in the foreground, until it exits or Ctrl-C."""
    console.info(f"serving the web viewer on http://{bind}:9090 (Ctrl-C to stop)")
    proc = subprocess.Popen(viewer_command(path, bind, serve=True), stdin=subprocess.DEVNULL)
    try:
        rc = proc.wait()
    except KeyboardInterrupt:
        proc.terminate()
        proc.wait(timeout=10)
        return 0
    if rc != 0:
        raise UsageError(f"the Rerun web viewer stopped with exit code {rc} (see its messages above)")
    return 0


def proxy_url(address: str) -> str:
    """``HOST:PORT``, ``PORT`` or a ``rerun+http(s)://HOST:PORT/proxy`` URL -> the proxy URL, after
    checking that something listens there (a stream to nowhere would be dropped silently)."""
    a = address.strip()
    if "://" not in a:
        host, _, port = a.rpartition(":") if ":" in a else ("127.0.0.1", "", a)
        a = f"rerun+http://{host or '127.0.0.1'}:{port or DEFAULT_PORT}/proxy"
    u = urlparse(a)
    if u.scheme not in ("rerun", "rerun+http", "rerun+https") or not u.hostname:
        raise UsageError(f"--connect: {address!r} is not HOST:PORT, PORT or rerun+http://HOST:PORT/proxy")
    try:
        port = u.port or DEFAULT_PORT
    except ValueError:
        raise UsageError(f"--connect: bad port in {address!r}") from None
    try:
        socket.create_connection((u.hostname, port), timeout=3.0).close()
    except OSError as e:
        raise UsageError(f"--connect: no Rerun viewer listening at {u.hostname}:{port} ({e.strerror or e}); "
                         "start one with `rerun` or use --spawn") from None
    return a if u.path else f"{a.rstrip('/')}/proxy"

"""tracelab: probabilistic intersection traffic models from logs and video.

The Python API mirrors the CLI (see :mod:`tracelab.api`)::

    import tracelab
    res = tracelab.run(["sample_logs/intersection.mcap"], session="tracelab-session")
    model = tracelab.Session("tracelab-session").model()

``tracelab.api.classify`` and ``tracelab.api.audit`` mirror ``tracelab classify`` and
``tracelab audit`` (they are not re-exported here: ``tracelab.method.classify`` and
``tracelab.pipeline.audit`` are the modules of the same names). ``tracelab`` is the top
package of every layer, so it imports nothing itself (importing ``tracelab.api`` here would
be a cycle: every subpackage import runs this file first); the three names are resolved on
first use by :func:`__getattr__`.
"""

from tracelab.version import __version__

__all__ = ["Session", "run", "open_log", "__version__"]


def __getattr__(name):
    if name in ("Session", "run"):
        from tracelab import api  # lazy: the top package imports no layer (every layer imports it first)

        return getattr(api, name)
    if name == "open_log":
        from tracelab.ingest import open as open_log  # lazy: as above

        return open_log
    raise AttributeError(f"module 'tracelab' has no attribute {name!r}")

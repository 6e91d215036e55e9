"""The session directory: :mod:`~tracelab.session.files` (atomic writes, hashes),
:mod:`~tracelab.session.tables` (schemas, to/from tables), :mod:`~tracelab.session.hooks`
(crash-test hook points), :mod:`~tracelab.session.lock` (runs exclusive, readers shared),
:mod:`~tracelab.session.directory` (:class:`Session`, the manifest)."""

from tracelab.session.directory import Session

__all__ = ["Session"]

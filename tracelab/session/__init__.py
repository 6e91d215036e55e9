"""The session directory: atomic files, hashes, table schemas, the manifest."""

from tracelab.session.directory import Session

__all__ = ["Session"]

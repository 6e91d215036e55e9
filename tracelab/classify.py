"""Compatibility alias: ``tracelab.classify`` is :mod:`tracelab.method.classify` (the README's import path)."""

import sys

from tracelab.method import classify as _module

sys.modules[__name__] = _module

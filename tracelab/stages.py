"""Compatibility alias: ``tracelab.stages`` is :mod:`tracelab.method.stages` (the README's import path)."""

import sys

from tracelab.method import stages as _module

sys.modules[__name__] = _module

"""Compatibility alias: ``tracelab.simulate`` is :mod:`tracelab.synth.simulate` (the README's import path)."""

import sys

from tracelab.synth import simulate as _module

sys.modules[__name__] = _module

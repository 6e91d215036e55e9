"""Ahead-of-time build of the predictor's kernels (:mod:`tracelab.method.predict.kernels`) by
the mechanism of :mod:`tracelab.method.gp.aot` (numba's ``pycc``, the JIT kernels' flags, bit
for bit their results, a digest of the source): run at install by ``setup.py`` (or by hand,
``python -m tracelab.method.predict.aot [OUTPUT_DIR]``), never at run time.

The extension :data:`MODULE` (``predict_aot*.so`` beside this file) is loaded by
:func:`tracelab.method.predict.kernels.aot_kernels` while ``kernels.py`` is the source it was
built from (with :mod:`tracelab.method.predict.pathkernels`, the path predictor's kernel); its functions are called through a guard that checks every argument against
:data:`tracelab.method.predict.kernels.SIGNATURES` (a pycc function checks nothing).
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

from tracelab.method.gp.aot import build_extension
from tracelab.method.predict import kernels

__all__ = ["MODULE", "SIGNATURES", "build"]

MODULE = "predict_aot"
SOURCE = Path(kernels.__file__)
#: name -> pycc signature
SIGNATURES = {name: f"{ret}({', '.join(args)})" for name, (ret, args) in kernels.SIGNATURES.items()}


def build(output_dir, output_file: str | None = None, cpu: str | None = None) -> Path:
    """Compile the extension into ``output_dir`` (file name ``output_file``, default the
    platform's name for :data:`MODULE`); returns its path."""
    ns = kernels.jit_namespace()
    if ns is None:
        raise RuntimeError("numba is not installed: the predictor's kernels cannot be compiled ahead of time")
    with tempfile.TemporaryDirectory() as tmp:  # the digest is of both kernel sources (kernels.source_bytes)
        src = Path(tmp) / "source"
        src.write_bytes(kernels.source_bytes())
        return build_extension(MODULE, ns, SIGNATURES, src, output_dir, output_file, cpu)


if __name__ == "__main__":  # pragma: no cover - build entry point
    print(build(sys.argv[1] if len(sys.argv) > 1 else SOURCE.parent))

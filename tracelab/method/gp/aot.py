"""Ahead-of-time build of the GP kernels (numba's ``pycc``): run at install by ``setup.py``
(or by hand, ``python -m tracelab.method.gp.aot [OUTPUT_DIR]``), never at run time.

The extension module :data:`MODULE` (``gp_aot*.so`` beside this file) holds the kernels of
:mod:`tracelab.method.gp.numba_kernels` compiled from the same Python functions by the same
LLVM with the same flags (``error_model="numpy"``, no fastmath), so its results are bit for
bit those of the JIT kernels (``tests/method/gp/test_aot.py``).  Loading it takes
milliseconds and imports neither numba nor scipy: a fresh install compiles nothing at its
first run, and a cold process does not pay numba's start-up (~1 s).  It also exports
``source_digest()``, the digest of ``numba_kernels.py`` it was built from:
:mod:`tracelab.method.gp.kernels` uses it only while the source is unchanged (after an edit,
the JIT kernels again).  Compiled for the installing machine's CPU (``TRACELAB_AOT_CPU``
overrides it, e.g. ``generic`` for a portable build).  Unlike the JIT kernels the exported
functions hold the GIL: one thread.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numba.pycc.compiler as pycc_compiler
from numba.core.compiler import Flags
from numba.pycc import CC

from tracelab.method.gp import numba_kernels as nk
from tracelab.method.gp.kernels import source_digest

__all__ = ["MODULE", "SIGNATURES", "build"]

MODULE = "gp_aot"
SOURCE = Path(__file__).with_name("numba_kernels.py")

_A1, _A2, _A3, _A4 = "f8[::1]", "f8[:, ::1]", "f8[:, :, ::1]", "f8[:, :, :, ::1]"
SIGNATURES = {
    "fit": f"void(i8, {_A2}, {_A2}, {_A2}, {_A1}, {_A1}, {_A1}, {_A1}, {_A1}, {_A1}, {_A1}, {_A1}, {_A1}, "
           f"f8, f8, f8, i8, f8, {_A1}, {_A1}, {_A1}, i8, i8)",
    "smooth": f"void({_A2}, {_A2}, {_A2}, {_A1}, {_A1}, {_A1}, {_A1}, {_A1}, {_A1}, {_A1}, {_A1}, {_A1}, {_A2}, "
              f"{_A4}, {_A1}, i8, i8)",
    "qld": f"void({_A2}, {_A2}, {_A3}, {_A2}, {_A2}, {_A2}, {_A1}, f8, {_A3}, {_A2})",
}


class _NumpyErrorFlags(Flags):
    """pycc's compile flags with the JIT kernels' ``error_model="numpy"`` (IEEE division)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.error_model = "numpy"


def build(output_dir, output_file: str | None = None, cpu: str | None = None) -> Path:
    """Compile the extension into ``output_dir`` (file name ``output_file``, default the
    platform's name for :data:`MODULE`); returns its path."""
    digest = source_digest(SOURCE.read_bytes())
    block = nk.BLOCK
    cc = CC(MODULE)
    cc.output_dir = str(output_dir)
    if output_file:
        cc.output_file = output_file
    cc.target_cpu = cpu if cpu is not None else os.environ.get("TRACELAB_AOT_CPU", "host")
    cc.verbose = False
    for name, sig in SIGNATURES.items():
        cc.export(name, sig)(getattr(nk, name).py_func)

    def digest_fn():
        return digest

    def block_fn():
        return block

    cc.export("source_digest", "i8()")(digest_fn)
    cc.export("block", "i8()")(block_fn)
    saved = pycc_compiler.Flags
    pycc_compiler.Flags = _NumpyErrorFlags
    try:
        cc.compile()
    finally:
        pycc_compiler.Flags = saved
    return Path(cc.output_dir) / cc.output_file


if __name__ == "__main__":  # pragma: no cover - build entry point
    print(build(sys.argv[1] if len(sys.argv) > 1 else SOURCE.parent))

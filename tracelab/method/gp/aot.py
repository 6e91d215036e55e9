"""Ahead-of-time builds of the numba kernels (numba's ``pycc``): run at install by ``setup.py``
(or by hand, ``python -m tracelab.method.gp.aot [OUTPUT_DIR]``), never at run time.

:func:`build_extension` is the one mechanism: it compiles the kernels of a numba module, from
the same Python functions by the same LLVM with the same flags (``error_model="numpy"``, no
fastmath), into an extension module whose results are bit for bit those of the JIT kernels;
the extension also exports ``source_digest()``, the digest (:func:`source_digest`) of the
kernels' source it was built from, so that a loader uses it only while that source is
unchanged (after an edit, the JIT kernels again), plus any integer constants asked for.
Loading one takes milliseconds and imports neither numba nor scipy: a fresh install compiles
nothing at its first run, and a cold process does not pay numba's start-up (~1 s). Compiled
for the installing machine's CPU (``TRACELAB_AOT_CPU`` overrides it, e.g. ``generic`` for a
portable build). With ``release_gil`` (the GP kernels) the exported functions release the GIL
like the JIT kernels (``nogil=True``), so :mod:`tracelab.method.gp.kernels` runs them on threads
over disjoint blocks; pycc cannot build ``parallel=True`` kernels (no threading layer without
numba), threads over a GIL-free kernel are the equivalent.

Two extensions are built this way (``setup.py``): :data:`MODULE` (``gp_aot*.so`` beside this
file, the GP kernels of :mod:`tracelab.method.gp.numba_kernels`, :func:`build`; loaded by
:mod:`tracelab.method.gp.kernels`, ``tests/method/gp/test_aot.py``) and the online kernels
(:mod:`tracelab.method.align.aot`).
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

__all__ = ["MODULE", "SIGNATURES", "build", "build_extension"]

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


class _NumpyErrorNogilFlags(_NumpyErrorFlags):
    """The same, and the exported wrappers release the GIL (the JIT kernels' ``nogil=True``)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.release_gil = True


def _constant(value: int):
    def fn():
        return value

    return fn


def build_extension(module: str, kernels, signatures: dict, source: Path, output_dir, output_file: str | None = None,
                    cpu: str | None = None, constants: dict | None = None, release_gil: bool = False) -> Path:
    """Compile the JIT kernels ``signatures`` (name -> pycc signature) of the numba module
    ``kernels`` (whose source file is ``source``) into the extension module ``module`` in
    ``output_dir`` (file name ``output_file``, default the platform's name for ``module``),
    exporting also ``source_digest()`` and each of ``constants`` (name -> int) as ``i8()``;
    returns its path.  ``release_gil``: the exported kernels release the GIL while they run
    (numba's ``nogil``; the pycc wrapper honours the flag), so that threads can share them."""
    digest = source_digest(Path(source).read_bytes())
    cc = CC(module)
    cc.output_dir = str(output_dir)
    if output_file:
        cc.output_file = output_file
    cc.target_cpu = cpu if cpu is not None else os.environ.get("TRACELAB_AOT_CPU", "host")
    cc.verbose = False
    for name, sig in signatures.items():
        cc.export(name, sig)(getattr(kernels, name).py_func)
    cc.export("source_digest", "i8()")(_constant(digest))
    for name, value in (constants or {}).items():
        cc.export(name, "i8()")(_constant(int(value)))
    saved = pycc_compiler.Flags
    pycc_compiler.Flags = _NumpyErrorNogilFlags if release_gil else _NumpyErrorFlags
    try:
        cc.compile()
    finally:
        pycc_compiler.Flags = saved
    return Path(cc.output_dir) / cc.output_file


def build(output_dir, output_file: str | None = None, cpu: str | None = None) -> Path:
    """Compile the GP extension :data:`MODULE` into ``output_dir`` (file name ``output_file``,
    default the platform's name for it); returns its path."""
    return build_extension(MODULE, nk, SIGNATURES, SOURCE, output_dir, output_file, cpu, {"block": nk.BLOCK, "nogil": 1},
                           release_gil=True)


if __name__ == "__main__":  # pragma: no cover - build entry point
    print(build(sys.argv[1] if len(sys.argv) > 1 else SOURCE.parent))

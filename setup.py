"""Install-time build of the GP kernels ahead of time (issue 15: no numba compilation at the
first run after an install).  Everything else is in pyproject.toml.

The extension ``tracelab.method.gp.gp_aot`` is built by :func:`tracelab.method.gp.aot.build`
(numba's pycc and a C compiler).  It is optional: when it cannot be built the install goes on
without it and the kernels are JIT-compiled at their first use, as before.
"""

import subprocess
import sys
from pathlib import Path

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

ROOT = Path(__file__).resolve().parent
BUILD = "import sys; sys.path.insert(0, sys.argv[1]); from tracelab.method.gp import aot; aot.build(sys.argv[2], sys.argv[3])"


class BuildKernels(build_ext):
    """``build_ext`` of the one pycc extension (no C sources of its own), in a child process
    so that any failure (even an abort inside LLVM) leaves the install going without it."""

    def build_extension(self, ext):
        out = Path(self.get_ext_fullpath(ext.name))
        out.parent.mkdir(parents=True, exist_ok=True)
        r = subprocess.run([sys.executable, "-c", BUILD, str(ROOT), str(out.parent), out.name])
        if r.returncode != 0 or not out.exists():
            print(f"warning: the ahead-of-time GP kernels were not built (exit {r.returncode}); "
                  "they will be JIT-compiled at their first use", file=sys.stderr)


setup(ext_modules=[Extension("tracelab.method.gp.gp_aot", sources=[], optional=True)], cmdclass={"build_ext": BuildKernels})

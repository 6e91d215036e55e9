"""Install-time builds of the numba kernels ahead of time (issue 15: no numba compilation at the
first run after an install).  Everything else is in pyproject.toml.

Each extension is built by the ``build`` of its builder module (numba's pycc and a C compiler,
the mechanism of :mod:`tracelab.method.gp.aot`): the GP kernels ``tracelab.method.gp.gp_aot``
(:mod:`tracelab.method.gp.aot`), the online kernels ``tracelab.method.align.online_aot``
(:mod:`tracelab.method.align.aot`) and the predictor's kernels
``tracelab.method.predict.predict_aot`` (:mod:`tracelab.method.predict.aot`).  Each is optional: when one cannot be built the install
goes on without it and those kernels are JIT-compiled at their first use, as before.
"""

import subprocess
import sys
from pathlib import Path

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

ROOT = Path(__file__).resolve().parent
BUILDERS = {  # extension -> the module whose build(output_dir, output_file) compiles it
    "tracelab.method.gp.gp_aot": "tracelab.method.gp.aot",
    "tracelab.method.align.online_aot": "tracelab.method.align.aot",
    "tracelab.method.predict.predict_aot": "tracelab.method.predict.aot",
}
BUILD = ("import importlib, sys; sys.path.insert(0, sys.argv[1]); "
         "importlib.import_module(sys.argv[2]).build(sys.argv[3], sys.argv[4])")


class BuildKernels(build_ext):
    """``build_ext`` of the pycc extensions (no C sources of their own), each in a child
    process so that any failure (even an abort inside LLVM) leaves the install going without it."""

    def build_extension(self, ext):
        out = Path(self.get_ext_fullpath(ext.name))
        out.parent.mkdir(parents=True, exist_ok=True)
        r = subprocess.run([sys.executable, "-c", BUILD, str(ROOT), BUILDERS[ext.name], str(out.parent), out.name])
        if r.returncode != 0 or not out.exists():
            print(f"warning: the ahead-of-time kernels {ext.name} were not built (exit {r.returncode}); "
                  "they will be JIT-compiled at their first use", file=sys.stderr)


setup(ext_modules=[Extension(name, sources=[], optional=True) for name in BUILDERS], cmdclass={"build_ext": BuildKernels})

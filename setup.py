"""Install-time build of the GP kernels ahead of time (issue 15: no numba compilation at the
first run after an install).  Everything else is in pyproject.toml.

The extension ``tracelab.method.gp.gp_aot`` is built by :func:`tracelab.method.gp.aot.build`
(numba's pycc and a C compiler).  It is optional: when it cannot be built the install goes on
without it and the kernels are JIT-compiled at their first use, as before.
"""

import sys
from pathlib import Path

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

ROOT = Path(__file__).resolve().parent


class BuildKernels(build_ext):
    """``build_ext`` of the one pycc extension (no C sources of its own)."""

    def build_extension(self, ext):
        out = Path(self.get_ext_fullpath(ext.name))
        out.parent.mkdir(parents=True, exist_ok=True)
        sys.path.insert(0, str(ROOT))
        try:
            from tracelab.method.gp import aot

            aot.build(out.parent, out.name)
        except Exception as e:  # optional: any failure leaves the JIT kernels
            print(f"warning: the ahead-of-time GP kernels were not built ({type(e).__name__}: {e}); "
                  "they will be JIT-compiled at their first use", file=sys.stderr)
        finally:
            sys.path.remove(str(ROOT))


setup(ext_modules=[Extension("tracelab.method.gp.gp_aot", sources=[])], cmdclass={"build_ext": BuildKernels})

"""Ahead-of-time build of the online kernels (:mod:`tracelab.method.align.online_kernels`) by
the mechanism of :mod:`tracelab.method.gp.aot` (numba's ``pycc``, the JIT kernels' flags, bit
for bit their results, a digest of the source): run at install by ``setup.py`` (or by hand,
``python -m tracelab.method.align.aot [OUTPUT_DIR]``), never at run time.

The extension :data:`MODULE` (``online_aot*.so`` beside this file) is loaded by
:func:`tracelab.method.align.online.compiled` while ``online_kernels.py`` is the source it
was built from. pycc needs one signature per kernel: the arrays are C-contiguous, of the
dtypes the classifiers pass (float64 values, int64 indices, bool defaults; the callers make
them so).
"""

from __future__ import annotations

import sys
from pathlib import Path

from tracelab.method.align import online_kernels as ok
from tracelab.method.gp.aot import build_extension

__all__ = ["MODULE", "SIGNATURES", "build"]

MODULE = "online_aot"
SOURCE = Path(__file__).with_name("online_kernels.py")

_F1, _F2, _F3, _F4 = "f8[::1]", "f8[:, ::1]", "f8[:, :, ::1]", "f8[:, :, :, ::1]"
_I1, _I2, _B1, _B2 = "i8[::1]", "i8[:, ::1]", "b1[::1]", "b1[:, ::1]"
SIGNATURES = {
    # idx, t, x, y, m, P, t_last, theta, sigma2, p0, grid, k, out_tr, out_j, out_v
    "kalman_fill": f"i8({_I1}, {_F1}, {_F1}, {_F1}, {_F3}, {_F4}, {_F1}, {_F1}, {_F1}, {_F2}, {_F1}, {_I1}, "
                   f"{_I1}, {_I1}, {_F2})",
    # ptr, pj, pv, idx, w, d2, kp, mean_t, Lrows, diag_t, groups, defaults, pairs, nearest_only, dist, thr, dec
    "push_decide": f"i8({_I1}, {_I1}, {_F2}, {_I1}, {_F3}, {_F2}, {_I1}, {_F2}, {_F3}, {_F2}, {_I1}, {_B1}, {_I2}, b1, "
                   f"{_F2}, {_F2}, {_I1})",
    # dist, thr, groups, defaults, pairs, nearest_only, dec
    "decide_rows": f"void({_F2}, {_F2}, {_I1}, {_B1}, {_I2}, b1, {_I1})",
    # s, pts, r, templates, grid, tau, head, u0_out, cost_out
    "match_path": f"i8({_F1}, {_F2}, {_F1}, {_F3}, {_F1}, f8, i8, {_F1}, {_F1})",
    # ptr, s, pts, M, templates, grid, tau, head, keep, u0_out, cost_out
    "match_paths": f"i8({_I1}, {_F1}, {_F2}, {_I1}, {_F3}, {_F1}, f8, i8, i8, {_F2}, {_F2})",
    # pos, t, ok, can, eps, is_v, S, depart
    "follow": f"void({_F3}, {_F2}, {_B2}, {_B2}, f8, {_B2}, {_F2}, {_F2})",
    # a, q, out
    "count_le": f"void({_F2}, {_F2}, {_I2})",
}


def build(output_dir, output_file: str | None = None, cpu: str | None = None) -> Path:
    """Compile the extension into ``output_dir`` (file name ``output_file``, default the
    platform's name for :data:`MODULE`); returns its path."""
    return build_extension(MODULE, ok, SIGNATURES, SOURCE, output_dir, output_file, cpu)


if __name__ == "__main__":  # pragma: no cover - build entry point
    print(build(sys.argv[1] if len(sys.argv) > 1 else SOURCE.parent))

"""The standing vehicle's waiting / departing mixture, shared by the grid method's and the
path method's compiled kernels (:mod:`.kernels`, :mod:`.pathkernels`), in numba's subset of
Python; nothing here imports numba. The numpy reference is ``horizon.arc_standing``.

* :func:`departures`: per horizon and quadrature node, the probability of departing then
  and the arc travelled after it;
* :func:`finish_mixture`: the last node (still waiting: the filter's position and
  covariance, the mass left), then the mixture's moment-matched mean and covariance plus
  the detection noise, times the horizon's covariance scale.

The callers reach these as ``standkernels.departures`` (module attributes, resolved when
they compile, after :func:`compile_helpers` of :data:`HELPERS`). numba's on-disk cache of a caller does not see
edits here: after changing this file, clear ``__pycache__`` (the ahead-of-time extension's
digest does cover it, :func:`tracelab.method.predict.kernels.source_bytes`).
"""

from __future__ import annotations

import numpy as np

from tracelab.data.status import BEYOND, STANDING

__all__ = ["HELPERS", "compile_helpers", "departures", "finish_mixture"]


def departures(tau, wait_rate, accel, speed, Q):
    """Per horizon and node (H, Q): the probability mass of departing then, and the arc
    travelled after it (the same for every standing pair)."""
    H = tau.shape[0]
    t1 = speed / accel
    mass, dist = np.empty((H, Q)), np.empty((H, Q))
    for h in range(H):
        for n in range(Q):
            wq = (n + 0.5) / Q * tau[h]
            mass[h, n] = wait_rate * np.exp(-wait_rate * wq) * tau[h] / Q
            dl = tau[h] - wq
            dist[h, n] = 0.5 * accel * dl * dl if dl <= t1 else 0.5 * speed * t1 + speed * (dl - t1)
    return mass, dist


def finish_mixture(h, tot, beyond, p0, p1, cn, noise, scale, px, py, ms, cxx, cxy, cyy, om, oc, ost):
    """Horizon ``h`` of a standing pair whose departing nodes 0 .. Q - 1 are in ``px`` ..
    ``cyy`` (mass ``tot`` in all): node Q the vehicle still waiting at (p0, p1) with the
    filter's covariance ``cn``; the moment-matched mean into ``om[h]``, the covariance plus
    ``noise`` times ``scale[h]`` into ``oc[h]``, the status into ``ost[h]`` (``BEYOND``, NaN,
    when a node lies past the modelled arc; else ``STANDING``)."""
    Q = px.shape[0] - 1
    px[Q], py[Q], ms[Q] = p0, p1, min(max(1.0 - tot, 0.0), 1.0)
    cxx[Q], cxy[Q], cyy[Q] = cn[0, 0], cn[0, 1], cn[1, 1]
    mx = 0.0
    my = 0.0
    for n in range(Q + 1):
        mx += ms[n] * px[n]
        my += ms[n] * py[n]
    sxx = 0.0
    sxy = 0.0
    syy = 0.0
    for n in range(Q + 1):
        dx, dy = px[n] - mx, py[n] - my
        sxx += ms[n] * (dx * dx + cxx[n])
        sxy += ms[n] * (dx * dy + cxy[n])
        syy += ms[n] * (dy * dy + cyy[n])
    if beyond:
        mx = my = sxx = sxy = syy = np.nan
    om[h, 0], om[h, 1] = mx, my
    oc[h, 0, 0] = (sxx + noise[0, 0]) * scale[h]
    oc[h, 0, 1] = (sxy + noise[0, 1]) * scale[h]
    oc[h, 1, 0] = (sxy + noise[1, 0]) * scale[h]
    oc[h, 1, 1] = (syy + noise[1, 1]) * scale[h]
    ost[h] = BEYOND if beyond else STANDING


HELPERS = ("departures", "finish_mixture")  #: compiled functions the kernels call


def compile_helpers(namespace: dict, names, jit) -> None:
    """Replace the functions ``names`` of a module's globals ``namespace`` by their compiled
    versions (``jit``: numba's decorator), where its kernels resolve them when they compile:
    this module's own (:data:`HELPERS`), the grid kernels' and the path kernels'."""
    for name in names:
        if not hasattr(namespace[name], "py_func"):
            namespace[name] = jit(namespace[name])

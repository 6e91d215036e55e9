"""The Dask client of a distributed run: ``workers=N`` starts a ``LocalCluster`` of N worker
processes (stopped afterwards), ``scheduler=ADDRESS`` connects to an existing
``dask scheduler``, ``client=`` uses a ``distributed.Client`` the caller owns. Dask is
imported here, lazily, only when one of them is given: a single-process run never
imports it."""

from __future__ import annotations

import contextlib
import logging
import os

from tracelab.errors import UsageError

__all__ = ["CONNECT_TIMEOUT_S", "wanted", "engine"]

#: seconds to wait for a scheduler address to answer
CONNECT_TIMEOUT_S = 4.0


def wanted(workers=None, scheduler=None, client=None) -> bool:
    """Whether any of the distributed options is given."""
    return workers is not None or scheduler is not None or client is not None


@contextlib.contextmanager
def engine(workers=None, scheduler=None, client=None, console=None):
    """Yield a connected ``distributed.Client`` (see the module docstring)."""
    given = [n for n, v in (("workers", workers), ("scheduler", scheduler), ("client", client)) if v is not None]
    if len(given) > 1:
        raise UsageError(f"give one of --workers, --scheduler or client=, not {' and '.join(given)}")
    if client is not None:
        yield client
        return
    # lazy: Dask is an optional engine, imported only for a distributed run
    from distributed import Client, LocalCluster

    if scheduler is not None:
        try:
            c = Client(str(scheduler), timeout=CONNECT_TIMEOUT_S)
        except (OSError, TimeoutError, ValueError) as e:
            raise UsageError(f"the Dask scheduler at {scheduler} does not answer ({type(e).__name__}); "
                             "start one with `dask scheduler` or use --workers N") from None
        try:
            yield c
        finally:
            c.close()
        return
    n = int(workers)
    if n < 1:
        raise UsageError(f"--workers must be at least 1, not {n}")
    # one thread per worker process: the numeric core is single-threaded numpy per task
    env = {"OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0",
                           silence_logs=logging.ERROR, env=env)
    try:
        c = Client(cluster)
        try:
            if console is not None:
                console.info(f"dask: {n} local workers, dashboard {c.dashboard_link}")
            yield c
        finally:
            c.close()
    finally:
        cluster.close()

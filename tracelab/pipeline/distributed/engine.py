"""The Dask client of a distributed run: ``workers=N`` starts a ``LocalCluster`` of N worker
processes (stopped afterwards), ``scheduler=ADDRESS`` connects to an existing
``dask scheduler``, ``client=`` uses a ``distributed.Client`` the caller owns. Dask is
imported here, lazily, only when one of them is given: a single-process run never
imports it."""

from __future__ import annotations

import contextlib
import ctypes
import logging
import os

from tracelab.errors import UsageError

__all__ = ["CONNECT_TIMEOUT_S", "wanted", "engine", "Lazy", "connect", "local_cluster", "release_memory"]

#: seconds to wait for a scheduler address to answer
CONNECT_TIMEOUT_S = 4.0


#: glibc's mallopt parameters (malloc.h): M_TRIM_THRESHOLD, M_MMAP_THRESHOLD
_M_TRIM, _M_MMAP = -1, -3
#: bytes: blocks this large are mapped (and unmapped when freed), free heap beyond this is trimmed
MALLOC_THRESHOLD = 1 << 16


def _libc():
    try:
        return ctypes.CDLL("libc.so.6")
    except OSError:  # not glibc: nothing to tune
        return None


#: the thresholds after a distributed run (:func:`release_memory` ``tune=False``): the largest
#: that glibc's own dynamic thresholds reach (which setting them once switches off)
MALLOC_AFTER = {"mmap": 32 << 20, "trim": 64 << 20}


def release_memory(tune: bool | None = None) -> None:
    """Give the freed heap back to the system (glibc ``malloc_trim``). ``tune=True``: fix
    glibc's thresholds low (as Dask does for its workers), so that the client of a
    distributed run, which gathers and frees summaries partition after partition, does not
    keep their high-water mark (measured on warm 10,000 / 30,000-track runs: the client's peak
    grew 0.7 KB a track instead of 1.25); it costs the client's own numeric work about twice
    its CPU time (every large array freshly mapped: k-means of 200,000 points 14 s instead of
    7), which is why ``tune=False`` sets them back high when the distributed stages end (the
    client then has no more numeric work of its own)."""
    libc = _libc()
    if libc is None:
        return
    if tune is not None:
        mmap_, trim = (MALLOC_THRESHOLD, MALLOC_THRESHOLD) if tune else (MALLOC_AFTER["mmap"], MALLOC_AFTER["trim"])
        libc.mallopt(_M_MMAP, mmap_)
        libc.mallopt(_M_TRIM, trim)
    libc.malloc_trim(0)


def wanted(workers=None, scheduler=None, client=None) -> bool:
    """Whether any of the distributed options is given."""
    return workers is not None or scheduler is not None or client is not None


class Lazy:
    """A ``distributed.Client`` made on first use (:meth:`get`): a run whose every partition
    is cached starts no cluster."""

    def __init__(self, make):
        self.make, self.client, self.close = make, None, None

    def get(self):
        if self.client is None:
            self.client, self.close = self.make()
        return self.client

    def submit(self, *args, **kwargs):
        return self.get().submit(*args, **kwargs)


@contextlib.contextmanager
def engine(workers=None, scheduler=None, client=None, console=None):
    """Yield a :class:`Lazy` client (see the module docstring): the caller's, an existing
    scheduler's (connected at once, so that an address that does not answer fails fast) or
    a LocalCluster's (started when the first task is submitted, stopped on exit)."""
    given = [n for n, v in (("workers", workers), ("scheduler", scheduler), ("client", client)) if v is not None]
    if len(given) > 1:
        raise UsageError(f"give one of --workers, --scheduler or client=, not {' and '.join(given)}")
    release_memory(tune=True)
    try:
        yield from _engine(workers, scheduler, client, console)
    finally:
        release_memory(tune=False)


def _engine(workers, scheduler, client, console):
    if client is not None:
        yield Lazy(lambda: (client, None))
        return
    if scheduler is not None:
        c = connect(scheduler)
        try:
            yield Lazy(lambda: (c, None))
        finally:
            c.close()
        return
    n = int(workers)
    if n < 1:
        raise UsageError(f"--workers must be at least 1, not {n}")
    lazy = Lazy(lambda: local_cluster(n, console))
    try:
        yield lazy
    finally:
        if lazy.close is not None:
            lazy.close()


def connect(scheduler):
    """A client of the scheduler at ``scheduler``; one line naming it when it does not answer."""
    # lazy: Dask is an optional engine, imported only for a distributed run
    from distributed import Client

    try:
        return Client(str(scheduler), timeout=CONNECT_TIMEOUT_S)
    except (OSError, TimeoutError, ValueError) as e:
        raise UsageError(f"the Dask scheduler at {scheduler} does not answer ({type(e).__name__}); "
                         "start one with `dask scheduler` or use --workers N") from None


def local_cluster(n: int, console=None):
    """``(client, close)`` of a new LocalCluster of ``n`` single-threaded worker processes."""
    # lazy: Dask is an optional engine, imported only for a distributed run
    import dask
    from distributed import Client, LocalCluster

    # one thread per worker process, and the GP kernels single-threaded in it (the workers
    # share the cores); glibc's malloc left as it is: Dask's MALLOC_TRIM_THRESHOLD_=65536 for
    # its workers turns off the dynamic mmap threshold, and the reconstruction's temporaries
    # then cost 4x the time (measured: 18 s instead of 4.8 s for a batch of 2000 tracks)
    env = {"OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1"),
           "TRACELAB_THREADS": os.environ.get("TRACELAB_THREADS", "1")}
    # and the workers' statistical profiler off (a thread sampling every task thread's stack
    # every 10 ms, for the dashboard's profile page; measured on a 30,000-track run: the
    # workers' event-loop threads 4.0 -> 3.0 s of CPU each, of about 23 s per worker)
    with dask.config.set({"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None,
                          "distributed.worker.profile.enabled": False}):
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0",
                               silence_logs=logging.ERROR, env=env)
    c = Client(cluster)
    if console is not None:
        console.info(f"dask: {n} local worker processes, dashboard {c.dashboard_link}")

    def close():
        c.close()
        cluster.close()

    return c, close

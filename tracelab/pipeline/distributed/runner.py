"""How the client of a distributed run runs its tasks (:class:`Runner`, the base of
:class:`tracelab.pipeline.distributed.driver.Driver`): a list of calls submitted as Dask tasks
and their results folded in the order of the calls as they come in, with a progress bar; and
calls *launched ahead*: submitted as soon as their inputs are known (e.g. the predictor's
inputs, right after the reconstruction), at a lower priority, so that the workers compute them
while the client does its own serial work (clustering, the model), and folded later by the
stage that needs them, only if it would make the same calls (a token of their inputs; else
they are dropped and submitted again). The results are folded in the same order either way,
so what the stage computes does not depend on when its tasks ran."""

from __future__ import annotations

__all__ = ["Runner", "LAUNCHED_PRIORITY"]

#: the Dask priority of calls launched ahead (the tasks a stage waits for have 0; higher first)
LAUNCHED_PRIORITY = -1


class Runner:
    """Tasks of a distributed run on ``self.client`` (:class:`.engine.Lazy`), progress on ``self.con``."""

    client = None
    con = None

    def launched(self) -> dict:
        """{name: (token, futures)} of the calls launched ahead and not folded yet."""
        if "_launched" not in self.__dict__:
            self._launched = {}
        return self._launched

    def submit(self, calls: list, priority: int = 0) -> list:
        return [self.client.submit(fn, *args, pure=False, retries=2, priority=priority) for fn, args in calls]

    def launch(self, name: str, calls: list, token, priority: int = LAUNCHED_PRIORITY) -> None:
        """Submit ``calls`` [(function, args)] now, at ``priority`` (default
        :data:`LAUNCHED_PRIORITY`), for a later :meth:`fold` ``(..., ahead=name, token=token)``
        (``token``: what the calls are made of, comparable with ``==``)."""
        self.drop(name)
        self.launched()[name] = (token, self.submit(calls, priority))

    def drop(self, name: str) -> None:
        """Release the calls launched as ``name`` (not needed, or not the calls wanted)."""
        got = self.launched().pop(name, None)
        if got is not None:
            for f in got[1]:
                f.release()

    def drop_all(self) -> None:
        for name in list(self.launched()):
            self.drop(name)

    def map(self, what: str, calls: list, ahead: str | None = None, token=None, priority: int = 0) -> list:
        """Run ``calls`` [(function, args)] as tasks, with a progress bar; results in order."""
        out = [None] * len(calls)

        def keep(i, r):
            out[i] = r

        self.fold(what, calls, keep, ahead, token, priority)
        return out

    def fold(self, what: str, calls: list, step, ahead: str | None = None, token=None, priority: int = 0,
             eager: bool = True) -> None:
        """Run ``calls`` [(function, args)] as tasks, with a progress bar, and call
        ``step(i, result)`` in the order of ``calls`` as soon as the results before it are
        in (a result that comes early waits for them: only those are held). ``ahead``: the
        name the same calls were launched under (:meth:`launch`), used when its token equals
        ``token`` (else they are dropped and ``calls`` submitted). ``eager=False``: each
        result fetched only when the fold reaches it (large results: the client holds one
        at a time, however fast the tasks finish, instead of every finished one)."""
        # lazy: Dask is imported only for a distributed run
        from distributed import as_completed

        got = self.launched().pop(ahead, None) if ahead is not None else None
        if got is not None and got[0] == token and len(got[1]) == len(calls):
            futs = got[1]
        else:
            if got is not None:
                for f in got[1]:
                    f.release()
            futs = self.submit(calls, priority)
        del got
        pos = {f.key: i for i, f in enumerate(futs)}
        early: dict = {}
        nxt = 0
        # the client keeps no future once its result is here, so that the workers drop each
        # result as it is gathered (holding the list would keep every result of the map in
        # the workers' memory until its end: memory growing with the data size). The results
        # are fetched as their tasks finish, concurrently (one round trip to a worker after
        # another cost 5-50 ms a task: seconds for the hundreds of a run's launched tasks)
        pending = as_completed(futs, with_results=eager)
        del futs
        with self.con.progress(f"{what} ({len(calls)} tasks)", total=len(calls)) as adv:
            for got in pending:
                fut, res = got if eager else (got, got.result())
                early[pos[fut.key]] = res
                fut.release()
                del fut, res, got
                while nxt in early:
                    step(nxt, early.pop(nxt))
                    nxt += 1
                adv(1)

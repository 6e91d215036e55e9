"""``tracelab run --workers N | --scheduler ADDRESS`` (issue 12): the same pipeline on Dask
distributed, partition by partition, with the same artifacts as the single-process run.

* :mod:`.engine`: the Dask client (a ``LocalCluster`` started and stopped here, an
  existing scheduler, or a client given through the API); Dask is imported only here and
  only when one of them is asked for.
* :mod:`.tasks`: what runs on the workers, one function per kind of task, each reading its
  inputs from and writing its part files into the session, returning small summaries.
* :mod:`.driver`: the client's side: partitions, per-partition cache keys, the exact
  gathers (gate sample, clustering features, model moments), the manifest records.
* :mod:`.runner`: how the client runs its tasks (results folded in the order of the calls;
  calls launched ahead at a lower priority, folded by the stage that reads them);
  :mod:`.ahead`: what is launched ahead, and the clustering's candidate fits as tasks.
* :mod:`.predicting` / :mod:`.predicttasks`: the ``predict`` stage, the client's and the
  workers' sides (one task and one predictions part per batch of test tracks).
"""

"""What the client of a distributed run launches ahead of the stage that reads it
(:meth:`.runner.Runner.launch`), and the clustering's candidate fits as tasks: once every
batch is reconstructed, the model's regulariser (the posterior variances inside the bracket
of their median) and the predictor's inputs (standing episodes, calibration pool:
:func:`.predicting.launch`) are known, and the workers compute them while the client
clusters; the k-means fits of the candidate K run on the workers meanwhile, ahead of them."""

from __future__ import annotations

import numpy as np

from tracelab.method import align
from tracelab.method.cluster import compact_fit
from tracelab.method.modelstats import median_bracket
from tracelab.pipeline.distributed import predicting, tasks
from tracelab.pipeline.params import digest

__all__ = ["bracket_calls", "launch_ahead", "fits_on"]


def bracket_calls(d) -> tuple[list, str]:
    """The tasks of the model's regulariser (the posterior variances inside the bracket of
    their median, per batch) and their token: known once every batch is reconstructed."""
    lo, hi = median_bracket(d.batches.var)
    return [(tasks.var_bracket, (d.dir, b, lo, hi)) for b in range(len(d.batches.ntr))], digest(lo, hi)


def launch_ahead(d) -> None:
    """After the reconstruction: the tasks whose inputs are known now and whose results a
    later stage reads (the model's regulariser, the predictor's standing episodes and
    calibration pool), launched ahead (:class:`.runner.Runner`): the workers compute them
    while the client clusters."""
    predicting.launch(d)  # (first: the workers start on them while the client brackets the median)
    if not align.get(d.batches.grid).model_needs_tracks:
        d.brackets = bracket_calls(d)
        # the model stage's: before the predictor's (launched first, but at a lower priority)
        d.launch("model regulariser", *d.brackets, priority=0)


def fits_on(d, X: np.ndarray):
    """The candidate k-means fits of :func:`tracelab.method.cluster.cluster` and their
    silhouettes as tasks, one per K (the features sent to every worker once), ahead of the
    tasks launched ahead."""
    def fits(ks, n_init, seed, sample):
        xf = d.client.get().scatter(X, broadcast=True)
        return d.map("clustering fits", [(compact_fit, (xf, kk, n_init, seed, i, sample)) for i, kk in enumerate(ks)],
                     priority=1)
    return fits

"""The stages and their chain under the README's import path ``tracelab.stages``: the pure
stage functions of :mod:`tracelab.method.stages` (``Params``, ``preprocess``,
``reconstruct``, ``cluster_tracks``, ``build_model``, ``classify``) and the one chain of them,
:func:`tracelab.pipeline.chain.train` / :func:`~tracelab.pipeline.chain.test`."""

from tracelab.method.stages import (
    DEFAULT_ALONG,
    Params,
    Trajectories,
    build_model,
    classify,
    cluster_tracks,
    online_error_cov,
    preprocess,
    reconstruct,
)
from tracelab.pipeline.chain import TestResult, TrainResult, test, train

__all__ = ["Params", "Trajectories", "DEFAULT_ALONG", "preprocess", "reconstruct", "cluster_tracks", "build_model",
           "classify", "online_error_cov", "train", "test", "TrainResult", "TestResult"]

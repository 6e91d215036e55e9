"""The pipeline: inputs, the chain of stages, cached stages in a session, replay of logs,
report, audit.

=====================  ==============================================================
module                 what
=====================  ==============================================================
``params``             RUN_DEFAULTS, STAGES, the parameters of each stage, cache keys
``inputs``             Input, the input stream, the bundled sample, holdout
``chain``              the one chain of the stages (train, test, batches)
``steps``              the session body of each stage (artifacts in, artifacts out)
``run``                :func:`run` (``tracelab run``), RunResult
``replay``             :func:`classify_log` (``tracelab classify``)
``report``             the one score function, report.json, the run summary
``recording``          a session's Rerun recording inputs
``audit``              ``tracelab audit``
=====================  ==============================================================
"""

from tracelab.pipeline.chain import TestResult, TrainResult, test, train
from tracelab.pipeline.inputs import holdout_mask, sample_logs
from tracelab.pipeline.params import RUN_DEFAULTS, STAGES, param_dict, param_fields, resolve_params
from tracelab.pipeline.replay import ClassifyResult, classify_log, load_model_or_session
from tracelab.pipeline.report import evaluate_session, score
from tracelab.pipeline.run import RunResult, run

__all__ = ["RUN_DEFAULTS", "STAGES", "run", "RunResult", "classify_log", "ClassifyResult", "load_model_or_session",
           "train", "test", "TrainResult", "TestResult", "score", "evaluate_session", "sample_logs", "holdout_mask",
           "param_fields", "param_dict", "resolve_params"]

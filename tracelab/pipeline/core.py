"""Compatibility alias: the names of the former ``tracelab.pipeline.core`` (now split into
:mod:`tracelab.pipeline` ``params``, ``inputs``, ``chain``, ``steps``, ``run``, ``replay``,
``report``). Kept for ``bench/run.py`` and ``tests/sinks/rerun/test_record.py``; import from
:mod:`tracelab.pipeline` instead."""

from tracelab.pipeline import (
                               RUN_DEFAULTS,
                               STAGES,
                               ClassifyResult,
                               RunResult,
                               classify_log,
                               evaluate_session,
                               holdout_mask,
                               load_model_or_session,
                               param_dict,
                               param_fields,
                               resolve_params,
                               run,
                               sample_logs,
)
from tracelab.pipeline.params import STAGE_PARAMS

__all__ = ["RUN_DEFAULTS", "STAGES", "STAGE_PARAMS", "run", "RunResult", "classify_log", "ClassifyResult", "sample_logs",
           "holdout_mask", "param_fields", "param_dict", "resolve_params", "evaluate_session", "load_model_or_session"]

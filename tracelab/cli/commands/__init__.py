"""The sub-commands, one module each (``register(sub, common)`` adds its parser).

:data:`HELP` is the one-line help of every command, here so that the top-level parser can
list the commands without importing them (a command module imports the layers it drives:
``tracelab --help`` and ``tracelab ingest`` must not pay for the pipeline)."""

HELP = {
    "run": "run the pipeline end to end in a cached session (default: on the bundled sample)",
    "simulate": "write a simulated intersection recording (detections + ground-truth labels)",
    "ingest": "read MCAP, ROS 1/2 bags, track tables or video into a detections table",
    "evaluate": "train and test on simulated intersections; Table I and accuracy",
    "classify": "replay a log through the online classifier (per-frame table, final decision per track)",
    "audit": "audit logs or sessions: per-topic counts, durations, intervals, drops, clusters, outliers, calibration",
    "view": "write (and optionally open) the Rerun recording of a session or a model",
    "predict": "replay a log through the trajectory predictor (modes, weights, mean and covariance per horizon)",
}

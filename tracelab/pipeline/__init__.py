"""The pipeline: inputs, cached stages in a session, replay of logs, report, audit."""

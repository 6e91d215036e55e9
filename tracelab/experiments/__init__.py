"""Experiments: the paper's set-up reproduced."""

"""Sinks: where the stages' results are written for people to look at."""

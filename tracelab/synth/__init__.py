"""Synthetic data for tests and demos: simulators and log writers."""

"""Rerun recordings of a session."""

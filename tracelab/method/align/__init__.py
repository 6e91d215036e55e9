"""Alignment of tracks to the model grid: along time (the paper) or along arc length."""

"""tracelab: probabilistic intersection traffic models from logs and video."""

__version__ = "0.1.0"

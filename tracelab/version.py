"""The package version (lowest layer, so that every layer can record it without importing
the root package)."""

__version__ = "0.1.0"

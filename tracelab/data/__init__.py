"""Value types every layer shares: detections, tracks, grids (numpy and errors only)."""

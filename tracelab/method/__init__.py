"""The numeric core, arrays in and arrays out: GP reconstruction, alignment, clustering,
the traffic model, online classification."""

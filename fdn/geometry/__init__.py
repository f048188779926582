"""Geometry of the method: camera models, camera batches, poses, view synthesis (no data, no networks)."""

"""Training and evaluation samples from the sources: snippets, frames, preprocessing (crop, resize, jitter)."""

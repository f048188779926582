"""The training objective: per-pixel losses (losses) and Eq. (13) over images, distances and poses (objective)."""

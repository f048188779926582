"""Rendered ground-truth worlds for FisheyeDistanceNet (scene side: world, textures, scene, trajectory)."""

from synth.world import CATEGORIES, MovingObject, Surface, World

__all__ = ["CATEGORIES", "MovingObject", "Surface", "World"]

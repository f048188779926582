"""Readers of the on-disk formats: WoodScape-schema sequences, the WoodScape release, raw KITTI drives."""

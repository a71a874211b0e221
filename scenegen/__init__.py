"""Randomized Blender rooms that render keypoint datasets and multi-camera recordings."""
__version__ = "0.1.1"  # 0.1.1: tipping drawn once per item (tables were tipped 3-4x too often)

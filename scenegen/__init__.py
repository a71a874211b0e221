"""Randomized Blender rooms that render keypoint datasets and multi-camera recordings."""
__version__ = "0.1.0"

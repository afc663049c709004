"""colmap-hartley: focal lengths and a two-view start for COLMAP from images of unknown origin."""

__version__ = "0.1.0"

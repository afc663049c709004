"""COLMAP's conventions that the stages share (no pycolmap import: the solver and calibration use them too)."""

from __future__ import annotations

__all__ = ["RADIAL_MODELS", "default_focal"]

#: Camera models whose parameters hold the radial term k1 right after f, cx, cy.
RADIAL_MODELS = ("SIMPLE_RADIAL", "RADIAL")


def default_focal(width: int, height: int) -> float:
    """COLMAP's starting focal length for a camera without EXIF."""
    return 1.2 * max(width, height)

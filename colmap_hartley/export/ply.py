"""The reconstruction's coloured points as a binary PLY file (numpy; no open3d in the parent)."""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from colmap_hartley import files

if TYPE_CHECKING:  # the rendering child process must not pay for importing pycolmap
    import pycolmap

__all__ = ["points_and_colours", "write_ply", "write_points"]

logger = logging.getLogger(__name__)

_PLY_HEADER = (
    "ply\nformat binary_little_endian 1.0\nelement vertex {n}\n"
    "property double x\nproperty double y\nproperty double z\n"
    "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
)


def points_and_colours(reconstruction: pycolmap.Reconstruction) -> tuple[np.ndarray, np.ndarray]:
    """World points (N, 3) float64 and their colours (N, 3) uint8 RGB, ordered by point id."""
    ids = sorted(reconstruction.points3D.keys())
    xyz = np.array([reconstruction.points3D[i].xyz for i in ids], float).reshape(-1, 3)
    rgb = np.array([reconstruction.points3D[i].color for i in ids], np.uint8).reshape(-1, 3)
    return xyz, rgb


def write_points(xyz: np.ndarray, rgb: np.ndarray, path: Path) -> None:
    """Write points with uint8 colours as a binary PLY (the layout open3d writes and reads).

    Written with numpy, in float64 and point-id order: open3d's import and pycolmap's float32
    ``export_PLY`` both cost more (docs/measurements.md, "Export")."""
    vertex = np.empty(len(xyz), dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8"),
                                       ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    for i, k in enumerate("xyz"):
        vertex[k] = xyz[:, i]
    for i, k in enumerate(("red", "green", "blue")):
        vertex[k] = rgb[:, i]
    files.make_dirs(path.parent, what="the point cloud's folder")
    with files.atomic_file(path, what="the point cloud") as fh:
        fh.write(_PLY_HEADER.format(n=len(xyz)).encode("ascii"))
        fh.write(vertex.tobytes())


def write_ply(reconstruction: pycolmap.Reconstruction, path: str | os.PathLike) -> int:
    """Write the reconstruction's 3D points with their colours as a binary PLY file.

    Args:
        reconstruction: The model; each point's ``xyz`` and ``color`` (uint8 RGB) are written.
        path: Output file (parent directories are created).

    Returns:
        The number of points written.

    Raises:
        files.WriteFailed: If the file cannot be written (nothing partial is left).
    """
    path = Path(path)
    xyz, rgb = points_and_colours(reconstruction)
    if len(xyz) == 0:  # legitimate (e.g. a failed run), but worth saying
        logger.warning("Reconstruction has no 3D points; writing an empty PLY to %s", path)
    write_points(xyz, rgb, path)
    logger.info("Wrote %d points to %s", len(xyz), path)
    return len(xyz)

"""COLMAP models on disk and in the report: the sizes their files must have, writing, reading, the summary.

``Reconstruction.write`` ignores write errors: on a full disk it returns normally, leaving files
cut off (reading them back raised IndexError or hung). Every model written here, by us or by
COLMAP's mappers, is therefore checked against the sizes its binary format implies
(:func:`model_file_sizes`); ours are written into a temporary folder renamed into place.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pycolmap

from colmap_hartley import files

__all__ = ["ModelSummary", "RegisteredImage", "check_written", "model_file_sizes", "model_summary", "read_model",
           "write_reconstruction"]


def model_file_sizes(rec: pycolmap.Reconstruction) -> dict[str, int]:
    """The sizes in bytes of the five files ``Reconstruction.write`` writes for ``rec`` (COLMAP 4.2's
    binary format, reconstruction_io_binary.cc: counts uint64, ids uint32, poses 7 doubles, names
    NUL-terminated UTF-8; images.bin holds the registered images, frames.bin the frames with a pose)."""
    rigs = 8
    for rig in rec.rigs.values():
        rigs += 8 + (8 if rig.num_sensors() > 0 else 0)
        rigs += sum(9 + (56 if pose is not None else 0) for pose in rig.non_ref_sensors.values())
    cameras = 8 + sum(24 + 8 * len(c.params) for c in rec.cameras.values())
    frames = 8 + sum(68 + 16 * len(f.data_ids) for f in rec.frames.values() if f.has_pose())
    images = 8 + sum(73 + len(rec.images[i].name.encode("utf-8")) + 24 * rec.images[i].num_points2D()
                     for i in rec.reg_image_ids())
    points = 8 + sum(51 + 8 * p.track.length() for p in rec.points3D.values())
    return {"rigs.bin": rigs, "cameras.bin": cameras, "frames.bin": frames, "images.bin": images,
            "points3D.bin": points}


def check_model_files(rec: pycolmap.Reconstruction, folder: Path, path: Path) -> None:
    """WriteFailed unless `folder` holds the whole of `rec`, to be found at `path`."""
    short = []
    for name, size in model_file_sizes(rec).items():
        f = folder / name
        actual = f.stat().st_size if f.exists() else 0
        if actual != size:
            short.append(f"{name} {actual} of {size} bytes")
    if short:
        limit = files.size_limit()
        why = "disk full or quota?" if limit is None else f"disk full, quota or the file size limit ({limit} bytes)?"
        raise files.WriteFailed(f"could not write the model {path}: COLMAP wrote incomplete files "
                                f"({', '.join(short)}): {why}", path)


def write_reconstruction(rec: pycolmap.Reconstruction, path: str | os.PathLike[str]) -> Path:
    """Write ``rec`` in COLMAP's binary format to the directory ``path``, replacing it; return it.

    Written into a temporary folder and checked (:func:`model_file_sizes`) before it is renamed into
    place: a failure leaves ``path`` as it was and raises :class:`files.WriteFailed`."""
    p = Path(path)
    sizes = model_file_sizes(rec)
    files.check_room(p, sum(sizes.values()), largest=max(sizes.values()), what="the model")
    with files.atomic_dir(p, what="the model") as tmp:
        rec.write(str(tmp))
        check_model_files(rec, tmp, p)
    return p


def check_written(models: Mapping[int, pycolmap.Reconstruction], folder_of: Callable[[int], Path]) -> None:
    """Models COLMAP's mappers wrote themselves: a cut-off one is removed and is a WriteFailed."""
    for idx, rec in models.items():
        try:
            check_model_files(rec, folder_of(idx), folder_of(idx))
        except files.WriteFailed:
            shutil.rmtree(folder_of(idx), ignore_errors=True)
            raise


def read_model(path: str | os.PathLike[str]) -> pycolmap.Reconstruction:
    """A COLMAP model folder (binary or text) as a Reconstruction."""
    return pycolmap.Reconstruction(str(path))


@dataclass(frozen=True)
class RegisteredImage:
    """An image of a model as the report gives it: its camera's focal length (pixels; mean of fx, fy),
    principal point, first distortion parameter (None without one) and camera id."""

    focal: float
    pp: tuple[float, float]
    k1: float | None
    camera_id: int


@dataclass(frozen=True)
class ModelSummary:
    """What the report needs of a model: counts, mean reprojection error (None without points), and its
    registered images by name."""

    num_reg_images: int
    num_points3D: int
    mean_reprojection_error: float | None
    images: dict[str, RegisteredImage] = field(repr=False)

    def totals(self) -> dict:
        """The summary without its images: the model's entry in report.json's ``models``."""
        return {"num_reg_images": self.num_reg_images, "num_points3D": self.num_points3D,
                "mean_reprojection_error": self.mean_reprojection_error}


def model_summary(rec: pycolmap.Reconstruction) -> ModelSummary:
    """The :class:`ModelSummary` of `rec`."""
    images = {}
    for image in rec.images.values():
        if not image.has_pose:
            continue
        cam = rec.cameras[image.camera_id]
        extra = list(cam.extra_params_idxs())
        images[image.name] = RegisteredImage(
            focal=float(np.mean([cam.params[i] for i in cam.focal_length_idxs()])),
            pp=(float(cam.principal_point_x), float(cam.principal_point_y)),
            k1=float(cam.params[extra[0]]) if extra else None, camera_id=int(image.camera_id))
    return ModelSummary(
        num_reg_images=int(rec.num_reg_images()), num_points3D=int(rec.num_points3D()),
        mean_reprojection_error=float(rec.compute_mean_reprojection_error()) if rec.num_points3D() else None,
        images=images)

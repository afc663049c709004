"""The records read from the database (keyed by image name) and COLMAP's conventions for them.

Blob layouts (COLMAP 4.2.1): ``cameras.params`` float64[num_params]; ``keypoints.data``
float32[rows, cols] with cols in {2, 4, 6} and x, y first (centre of the top-left pixel at
(0.5, 0.5)); ``matches.data`` and ``two_view_geometries.data`` uint32[rows, 2], column 0 indexing
the keypoints of the image with the smaller id; ``two_view_geometries.F`` float64[3, 3] row-major
with x2^T F x1 = 0 for (image_id1 < image_id2).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pycolmap

from colmap_hartley.colmap.database.errors import DatabaseError

__all__ = ["ImageRecord", "PairMatches", "Snapshot", "TwoViewConfig", "focal_length", "image_pair_to_pair_id",
           "pair_id_to_image_pair", "principal_point"]

#: COLMAP's pair-id base (``kMaxNumImages`` in COLMAP 4.2.1).
_MAX_NUM_IMAGES = 2147483647


class TwoViewConfig:
    """``TwoViewGeometry.config`` values of COLMAP 4.2.1 (``pycolmap.TwoViewGeometryConfiguration``)."""

    UNDEFINED = 0
    DEGENERATE = 1
    CALIBRATED = 2
    UNCALIBRATED = 3
    PLANAR = 4
    PANORAMIC = 5
    PLANAR_OR_PANORAMIC = 6
    WATERMARK = 7
    MULTIPLE = 8
    CALIBRATED_RIG = 9


# The pybind enum is the source of truth; fail loudly at import if a new pycolmap renumbers it.
for _name, _value in vars(TwoViewConfig).items():
    if _name.isupper():
        assert int(getattr(pycolmap.TwoViewGeometryConfiguration, _name).value) == _value, _name


@dataclass(frozen=True)
class ImageRecord:
    """One image row joined with its camera row.

    ``model`` is COLMAP's model name (e.g. ``"SIMPLE_RADIAL"``); ``params`` is the camera's
    parameter vector in COLMAP's order for that model (see :func:`focal_length`,
    :func:`principal_point`). ``has_prior_focal_length`` is the camera's
    ``prior_focal_length`` flag: True means the focal came from EXIF or the user.
    """

    name: str
    image_id: int
    camera_id: int
    width: int
    height: int
    model: str
    params: tuple[float, ...]
    has_prior_focal_length: bool


@dataclass(frozen=True, eq=False)
class PairMatches:
    """Correspondences of one image pair, ordered so that ``name1 < name2``.

    ``matches`` is int64 [M, 2]: column 0 indexes the keypoints of ``name1``, column 1 those of
    ``name2`` (rows of :func:`read_keypoints`). ``verified_config`` is a :class:`TwoViewConfig`
    value (``UNDEFINED`` for raw, unverified matches); ``num_inliers`` is ``len(matches)``.
    ``F`` is COLMAP's fundamental matrix with ``x2^T F x1 = 0`` (x1 in ``name1``, x2 in ``name2``,
    homogeneous COLMAP pixel coordinates), or None when COLMAP stored none.
    """

    name1: str
    name2: str
    matches: np.ndarray = field(repr=False)
    verified_config: int
    num_inliers: int
    F: np.ndarray | None = field(default=None, repr=False)



@dataclass(frozen=True, eq=False)
class Snapshot:
    """What the stages after matching read of the database, read once: images (with their cameras),
    keypoint positions and the verified pairs (see the readers for the conventions)."""

    path: Path
    images: dict[str, ImageRecord]
    keypoints: dict[str, np.ndarray] = field(repr=False)
    pairs: list[PairMatches] = field(repr=False)

    def subset(self, names: Iterable[str]) -> Snapshot:
        """The part of the snapshot about the images `names` (one scene): their records, keypoints and
        the pairs between them."""
        keep = set(names)
        return Snapshot(self.path, {n: r for n, r in self.images.items() if n in keep},
                        {n: k for n, k in self.keypoints.items() if n in keep},
                        [p for p in self.pairs if p.name1 in keep and p.name2 in keep])



def pair_id_to_image_pair(pair_id: int) -> tuple[int, int]:
    """COLMAP's pair id -> (image_id1, image_id2) with image_id1 < image_id2."""
    image_id2 = pair_id % _MAX_NUM_IMAGES
    return (pair_id - image_id2) // _MAX_NUM_IMAGES, image_id2


def image_pair_to_pair_id(image_id1: int, image_id2: int) -> int:
    """COLMAP's pair id of an unordered image pair."""
    a, b = sorted((int(image_id1), int(image_id2)))
    return a * _MAX_NUM_IMAGES + b



def model_name(model_id: int) -> str:
    try:
        return pycolmap.CameraModelId(int(model_id)).name
    except (ValueError, TypeError) as exc:
        raise DatabaseError(f"unknown COLMAP camera model id {model_id} (database from a newer COLMAP?)") from exc



def param_idxs(model: str) -> tuple[list[int], list[int]]:
    """(focal indices, principal-point indices) of ``model``'s params, from pycolmap itself."""
    cam = pycolmap.Camera(model=model, width=2, height=2)
    return list(cam.focal_length_idxs()), list(cam.principal_point_idxs())


def focal_length(record: ImageRecord) -> float:
    """The camera's focal length in pixels; for fx/fy models (PINHOLE, OPENCV, ...) their mean.

    Index layout comes from pycolmap (SIMPLE_PINHOLE/SIMPLE_RADIAL/RADIAL: params[0]; PINHOLE/
    OPENCV/FULL_OPENCV/...: params[0], params[1]).
    """
    fidx, _ = param_idxs(record.model)
    return float(np.mean([record.params[i] for i in fidx]))


def principal_point(record: ImageRecord) -> tuple[float, float]:
    """(cx, cy) in COLMAP pixel coordinates (image centre = (width/2, height/2))."""
    _, pidx = param_idxs(record.model)
    return float(record.params[pidx[0]]), float(record.params[pidx[1]])


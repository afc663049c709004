"""Photos of a bench collection: the scene ray-cast through a pinhole (the demo's renderer), then, as a
camera and an editor would, through its lens, cropped, resized and saved as JPEG.

The order and the bookkeeping of K are those of ../shared/tools/web_set.py (COLMAP's pixel convention):
the lens maps a normalised point x to x (1 + k1 |x|^2) about the true principal point; a crop moves the
principal point by its offset; a resize by s scales f and the principal point by s. The pinhole source
is rendered with a margin, so that a barrel lens shows no border.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scenes import Surface

from colmap_hartley import demo


@dataclass(frozen=True)
class Photo:
    """What a view of the collection becomes, with its exact intrinsics."""

    width: int
    height: int
    focal: float
    pp: tuple[float, float]
    k1: float
    R: np.ndarray
    t: np.ndarray


def textured(rng: np.random.Generator, surfaces: list[Surface], max_texels: int = 6_000_000) -> list[demo.Face]:
    """The demo's random textures on the scene's rectangles (texel density lowered for large scenes)."""
    area = sum(s.area for s in surfaces)
    scale = min(1.0, np.sqrt(max_texels / (area * 200.0**2)))
    faces = []
    for s in surfaces:
        lu, lv = np.linalg.norm(s.u), np.linalg.norm(s.v)
        faces.append(demo.Face(s.origin, s.u, s.v, demo.make_texture(rng, lu * scale, lv * scale)))
    return faces


def _undistort(y: np.ndarray, k1: float) -> np.ndarray:
    """Normalised distorted points [n, 2] to pinhole ones: Newton on the radius (as the shared tools)."""
    rd = np.linalg.norm(y, axis=1)
    ru = rd.copy()
    for _ in range(20):
        ru -= (ru * (1 + k1 * ru**2) - rd) / (1 + 3 * k1 * ru**2)
    with np.errstate(invalid="ignore", divide="ignore"):
        scale = np.where(rd > 0, ru / rd, 1.0)
    return y * scale[:, None]


def photograph(faces: list[demo.Face], R: np.ndarray, t: np.ndarray, size: tuple[int, int], focal: float,
               pp: np.ndarray, k1: float, crop: tuple[int, int, int, int] | None,
               resize: float) -> tuple[np.ndarray, Photo]:
    """The photo (RGB uint8) of a camera of full frame `size`, focal and principal point `pp` (pixels),
    lens `k1`, then cut to `crop` = (x0, y0, w, h) and resized by `resize`; and its truth."""
    w, h = size
    # Where the lens takes the frame's corners and edge midpoints: the pinhole source must cover them.
    edge = np.array([[0, 0], [w, 0], [0, h], [w, h], [w / 2, 0], [w / 2, h], [0, h / 2], [w, h / 2]], float)
    src = _undistort((edge - pp) / focal, k1) * focal + pp
    # (capped: where a strong barrel lens folds, no radius maps to the corner and Newton runs off; seeds
    # 5112 and 5131 asked for 170-million-pixel sources and the bench's worker was killed for memory)
    over = np.nan_to_num(max(0.0, -src.min(), (src - [w, h]).max()), nan=np.inf)
    margin = int(np.ceil(min(over, max(w, h)))) + 4
    cam = demo.CameraTruth("src", w + 2 * margin, h + 2 * margin, focal, (pp[0] + margin, pp[1] + margin), R, t)
    pinhole = demo.render(faces, cam)
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    y = (np.stack([u.ravel(), v.ravel()], 1) - pp) / focal
    s = _undistort(y, k1) * focal + pp + margin - 0.5  # cv2.remap addresses pixel centres at integers
    map_x = s[:, 0].reshape(h, w).astype(np.float32)
    map_y = s[:, 1].reshape(h, w).astype(np.float32)
    image = cv2.remap(pinhole, map_x, map_y, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
    pp_out = np.asarray(pp, float).copy()
    if crop is not None:
        x0, y0, cw, ch = crop
        image = image[y0:y0 + ch, x0:x0 + cw]
        pp_out -= (x0, y0)
    if resize != 1.0:
        nw, nh = int(round(image.shape[1] * resize)), int(round(image.shape[0] * resize))
        sx, sy = nw / image.shape[1], nh / image.shape[0]
        image = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA)
        pp_out *= (sx, sy)
        focal = focal * (sx + sy) / 2
    return image, Photo(image.shape[1], image.shape[0], float(focal), (float(pp_out[0]), float(pp_out[1])), k1, R, t)

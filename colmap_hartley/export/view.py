"""Where the picture is taken from: the cameras' records, their frusta, and a viewpoint that frames
points and cameras (pure numpy; shared by both rendering back ends).

Camera conventions are COLMAP's: ``cam_from_world`` (R, t), pixels with the top-left pixel's centre at
(0.5, 0.5). World coordinates are the reconstruction's.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # the rendering child process must not pay for importing pycolmap
    import pycolmap

__all__ = ["Framing", "View", "camera_records", "choose_view", "drawable_points", "frustum_lines"]

_VERTICAL_FOV_DEG = 45.0
# The view looks down on the scene from this far above the horizon (a floor plan shows the layout).
_ELEVATION_DEG = 45.0
_MARGIN = 1.08  # room around the framed things
_POINT_QUANTILE = 98.0  # the points' robust extent: 2 % may fall outside each edge of the picture
# Cameras are framed with the points while the points still fill a third of the picture (a ring of
# cameras 2.5 radii out needs 2.3); photos taken from far off (an internet collection: 4.6 and more)
# would shrink the points to a speck: they are counted, not drawn (docs/measurements.md, "Export").
_MAX_ZOOM_OUT = 3.0


@dataclass(frozen=True)
class View:
    """A virtual camera looking at ``target`` from ``eye``."""

    eye: np.ndarray
    target: np.ndarray
    up: np.ndarray
    vertical_fov_deg: float
    near: float
    far: float


def camera_records(reconstruction: pycolmap.Reconstruction) -> list[dict]:
    """Name, K, cam_from_world and size of every registered image, for the child process."""
    records = []
    for image_id in sorted(reconstruction.reg_image_ids()):
        image = reconstruction.images[image_id]
        cam = image.camera
        pose = image.cam_from_world()
        records.append(
            {
                "name": image.name,
                "width": int(cam.width),
                "height": int(cam.height),
                "K": np.asarray(cam.calibration_matrix(), float).tolist(),
                "R": np.asarray(pose.rotation.matrix(), float).tolist(),
                "t": np.asarray(pose.translation, float).tolist(),
            }
        )
    return records


def _robust_centre_radius(xyz: np.ndarray) -> tuple[np.ndarray, float]:
    """Component-wise median and the 90th-percentile distance from it (outliers barely move either)."""
    centre = np.median(xyz, axis=0)
    radius = float(np.percentile(np.linalg.norm(xyz - centre, axis=1), 90))
    return centre, radius


def frustum_lines(cameras: list[dict], depth: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (5 per camera: centre, 4 image corners at ``depth``) and line indices of all frusta."""
    vertices, lines = [], []
    for cam in cameras:
        K, R, t = (np.asarray(cam[k], float) for k in ("K", "R", "t"))
        w, h = cam["width"], cam["height"]
        corners_px = np.array([[0, 0, 1], [w, 0, 1], [w, h, 1], [0, h, 1]], float)
        corners_cam = depth * corners_px @ np.linalg.inv(K).T
        corners_cam /= corners_cam[:, 2:3] / depth  # exactly at z = depth
        centre = -R.T @ t
        corners_world = (corners_cam - t) @ R  # R^T (x - t), row-wise
        base = len(vertices)
        vertices += [centre, *corners_world]
        lines += [[base, base + k] for k in range(1, 5)]
        lines += [[base + k, base + 1 + k % 4] for k in range(1, 5)]
    return np.array(vertices, float).reshape(-1, 3), np.array(lines, int).reshape(-1, 2)


def _view_axes(centres: np.ndarray, axes: np.ndarray, ups: np.ndarray, target: np.ndarray,
               extent: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The unit directions (to the eye, screen right, screen up) of a view from behind and above the
    cameras (their centres, viewing directions and image-up directions in the world)."""
    up = ups.mean(axis=0) if len(ups) else np.array([0.0, 0.0, 1.0])
    if np.linalg.norm(up) < 1e-6:
        up = np.array([0.0, 0.0, 1.0])
    up /= np.linalg.norm(up)
    # "Behind the cameras": from the points towards the cameras' median centre; for a ring of cameras that
    # median sits at the points, so use the reversed mean viewing direction, and failing that anything.
    back = np.median(centres, axis=0) - target if len(centres) else np.zeros(3)  # far-off cameras barely move it
    if np.linalg.norm(back) < 0.1 * extent and len(axes):
        back = -axes.mean(axis=0)
    back = back - (back @ up) * up  # horizontal part; the elevation is added below
    if np.linalg.norm(back) < 1e-6:
        back = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    back /= np.linalg.norm(back)
    to_eye = np.cos(np.radians(_ELEVATION_DEG)) * back + np.sin(np.radians(_ELEVATION_DEG)) * up
    forward = -to_eye
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    return to_eye, right, np.cross(right, forward)


@dataclass(frozen=True)
class Framing:
    """`choose_view`'s answer: the view, the frustum depth to draw, and which cameras the picture holds."""

    view: View
    frustum_depth: float
    shown: list[int]  # indices (into the cameras given) of the cameras inside the picture, drawn
    hidden: int  # cameras outside it (far from the points), counted in the legend

    def pixels_per_unit(self, height: int) -> float:
        """Picture pixels per world unit at the target's depth (the scale bar's)."""
        distance = float(np.linalg.norm(self.view.eye - self.view.target))
        return (height / 2) / (np.tan(np.radians(self.view.vertical_fov_deg) / 2) * max(distance, 1e-12))


def choose_view(points: np.ndarray, cameras: list[dict], aspect: float, reserve: float = 0.0) -> Framing:
    """A viewpoint behind and above the cameras looking at the points, framing their robust extent
    (2-98 % on screen) and the cameras that fit without shrinking the points below 1 / `_MAX_ZOOM_OUT`
    of the picture (the nearest first); the other cameras are counted, not drawn. `reserve`: the fraction of the height
    kept free at the top and at the bottom (for the legend and the caption)."""
    centres = np.array([-np.asarray(c["R"]).T @ np.asarray(c["t"]) for c in cameras]).reshape(-1, 3)
    axes = np.array([np.asarray(c["R"])[2] for c in cameras]).reshape(-1, 3)  # viewing directions
    ups = np.array([-np.asarray(c["R"])[1] for c in cameras]).reshape(-1, 3)  # image up, in the world

    if len(points):
        target, radius = _robust_centre_radius(points)
    elif len(centres):
        target, radius = centres.mean(axis=0), 1.0
    else:
        target, radius = np.zeros(3), 1.0
    spread = float(np.median(np.linalg.norm(centres - target, axis=1))) if len(centres) else 0.0
    extent = max(radius, spread, 1e-6)
    frustum_depth = 0.08 * extent
    to_eye, right, screen_up = _view_axes(centres, axes, ups, target, extent)
    fill = max(1.0 - 2.0 * reserve, 0.2)
    tan_y = np.tan(np.radians(_VERTICAL_FOV_DEG) / 2) * fill
    screen, tans = (right, screen_up), (tan_y * aspect, tan_y)
    corners, _ = frustum_lines(cameras, frustum_depth)
    corners = corners.reshape(len(cameras), 5, 3) - target
    chosen = _cameras_that_fit(points - target, corners, to_eye, screen, tans, extent)
    groups = []  # (offsets (N, 3), quantile): points may leave a few out, cameras may not
    if len(points):
        groups.append((points - target, _POINT_QUANTILE))
    if len(chosen):
        groups.append((corners[chosen].reshape(-1, 3), 100.0))
    distance, shift = _frame(groups, to_eye, screen, aspect, extent, fill)
    centre = target + shift[0] * right + shift[1] * screen_up
    farthest = float(np.max(np.linalg.norm(centres - centre, axis=1), initial=extent))
    view = View(eye=centre + distance * to_eye, target=centre, up=screen_up, vertical_fov_deg=_VERTICAL_FOV_DEG,
                near=distance * 1e-3, far=distance * 10 + 10 * farthest)
    shown = sorted(set(chosen.tolist()) | {i for i in range(len(cameras))
                                           if _inside(view, corners[i] + target, aspect, fill)})
    return Framing(view, frustum_depth, shown, len(cameras) - len(shown))


def _screen_extremes(q: np.ndarray, to_eye: np.ndarray, axis: np.ndarray, tan: float) -> np.ndarray:
    """Per offset (the rows of `q`) the two values c +- a / tan (c along `to_eye`, a along the screen
    `axis`) whose maxima give the framing distance (`_frame`), in a last axis of 2."""
    c, a = q @ to_eye, _MARGIN * (q @ axis)
    return np.stack([c + a / tan, c - a / tan], axis=-1)


def _cameras_that_fit(points: np.ndarray, corners: np.ndarray, to_eye: np.ndarray, screen: tuple, tans: tuple,
                      extent: float) -> np.ndarray:
    """Indices of the cameras (their frusta's `corners`, [n, 5, 3]) framed with the points: those that
    need the least room first, as many as keep the eye within `_MAX_ZOOM_OUT` of the points' own
    framing distance (all of them when there are no points)."""
    if len(corners) == 0 or len(points) == 0:
        return np.arange(len(corners))
    # [2 screen axes, 2 sides]: the points' largest c +- a / tan at their quantile; [n, 2, 2]: each camera's
    pts = np.stack([np.percentile(_screen_extremes(points, to_eye, ax, t), _POINT_QUANTILE, axis=0)
                    for ax, t in zip(screen, tans)])
    cams = np.stack([_screen_extremes(corners, to_eye, ax, t).max(axis=1) for ax, t in zip(screen, tans)], axis=1)

    def distance(ext: np.ndarray) -> np.ndarray:  # `_frame`'s closed form
        return np.maximum(ext.sum(axis=-1).max(axis=-1) / 2, 1e-6 * extent)

    order = np.argsort(distance(np.maximum(cams, pts)), kind="stable")
    prefix = np.maximum.accumulate(np.maximum(cams[order], pts), axis=0)  # the points with the first k cameras
    fits = distance(prefix) <= _MAX_ZOOM_OUT * distance(pts)
    return np.sort(order[:int(fits.sum())])  # `fits` is True, then False: the prefixes only grow


def _inside(view: View, vertices: np.ndarray, aspect: float, fill: float = 1.0) -> bool:
    """Whether every one of `vertices` is in front of the view and within its field of view (the
    middle `fill` of its height)."""
    forward = view.target - view.eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, view.up)
    q = vertices - view.eye
    z = q @ forward
    tan_y = np.tan(np.radians(view.vertical_fov_deg) / 2) * fill
    slack = 1.0 + 1e-6
    return bool(np.all(z > 0) and np.all(np.abs(q @ view.up) <= slack * tan_y * z)
                and np.all(np.abs(q @ right) <= slack * tan_y * aspect * z))


def _frame(groups: list[tuple[np.ndarray, float]], to_eye: np.ndarray, screen: tuple[np.ndarray, np.ndarray],
           aspect: float, extent: float, fill: float = 1.0) -> tuple[float, list[float]]:
    """The eye's distance along `to_eye` and its shift along the screen axes (right, up) that frame
    every group of offsets from the target in the middle `fill` of the picture's height, centred."""
    # Frame with the view direction fixed: an eye at target + s_x right + s_y up + D to_eye sees a point
    # at offset (a, b, c) (right, screen-up, to-eye) iff |a - s_x| <= (D - c) tan_x, and likewise for b.
    # The smallest D and its shift (s_x, s_y) have a closed form in the extreme values of c +- a / tan_x.
    tan_y = np.tan(np.radians(_VERTICAL_FOV_DEG) / 2) * fill
    tan_x = tan_y * aspect
    right, screen_up = screen

    def extremes(axis: np.ndarray, tan: float) -> tuple[float, float]:
        plus, minus = -np.inf, -np.inf
        for q, quantile in groups:
            c, a = q @ to_eye, _MARGIN * (q @ axis)
            plus = max(plus, float(np.percentile(c + a / tan, quantile)))
            minus = max(minus, float(np.percentile(c - a / tan, quantile)))
        return plus, minus

    (ax, bx), (ay, by) = extremes(right, tan_x), extremes(screen_up, tan_y)
    distance = max((ax + bx) / 2, (ay + by) / 2, 1e-6 * extent)
    # At that distance the looser direction has room to spare; centre the picture in it (near and far
    # things move differently on screen as the eye shifts, hence a search rather than a formula).
    shift = [tan_x * (ax - bx) / 2, tan_y * (ay - by) / 2]
    for k, axis in enumerate((right, screen_up)):
        shift[k] = _centring_shift(groups, to_eye, axis, distance, shift[k], extent)
    return distance, shift


def _centring_shift(
    groups: list[tuple[np.ndarray, float]],
    to_eye: np.ndarray,
    axis: np.ndarray,
    distance: float,
    start: float,
    extent: float,
) -> float:
    """Eye shift along ``axis`` that centres the framed offsets on screen, at a fixed distance."""
    depth = [(distance - q @ to_eye, q @ axis, quantile) for q, quantile in groups]

    def imbalance(shift: float) -> float:
        # (highest + lowest) screen coordinate; zero when centred, decreasing in the shift.
        hi = max(float(np.percentile((a - shift) / d, quantile)) for d, a, quantile in depth)
        lo = min(float(np.percentile((a - shift) / d, 100 - quantile)) for d, a, quantile in depth)
        return hi + lo

    lo, hi = start - extent, start + extent
    if imbalance(lo) < 0 or imbalance(hi) > 0:
        return start  # no sign change (degenerate framing): keep the closed-form shift
    for _ in range(50):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if imbalance(mid) > 0 else (lo, mid)
    return (lo + hi) / 2


def drawable_points(points: np.ndarray, colours: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop far outliers (beyond 5x the robust radius): they would only be specks at the border."""
    if len(points) == 0:
        return points, colours
    centre, radius = _robust_centre_radius(points)
    keep = np.linalg.norm(points - centre, axis=1) <= 5 * max(radius, 1e-9)
    return points[keep], colours[keep]

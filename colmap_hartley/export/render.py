"""Export a reconstruction: a coloured PLY point cloud and an offscreen PNG of points and cameras.

Rendering runs in a child process (``python -m colmap_hartley.export.render POINTS.ply CAMERAS.json OUT.png``)
because open3d's Filament renderer aborts the whole process (SIGABRT) when it finds no usable Vulkan
driver, instead of raising. The parent tries Filament first (thick lines, round points) and falls back to
the legacy ``Visualizer(visible=False)``, which uses Mesa's EGL by itself; if both fail the caller gets a
logged warning and no PNG.

Camera conventions are COLMAP's: ``cam_from_world`` (R, t), pixels with the top-left pixel's centre at
(0.5, 0.5). World coordinates are the reconstruction's.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from colmap_hartley import files
from colmap_hartley.solver import geometry
from colmap_hartley.validation import check_fields

if TYPE_CHECKING:  # the rendering child process must not pay for importing pycolmap
    import pycolmap

logger = logging.getLogger(__name__)

BACKENDS = ("filament", "legacy")
# Generous: a Filament start on a software Vulkan device takes ~2 s; a hung GL driver must not hang us.
_RENDER_TIMEOUT_S = 120.0
_BACKGROUND = (1.0, 1.0, 1.0)
_FRUSTUM_COLOUR = (0.85, 0.1, 0.1)
_VERTICAL_FOV_DEG = 45.0
# The view looks down on the scene from this far above the horizon (a floor plan shows the layout).
_ELEVATION_DEG = 45.0


@dataclass(kw_only=True)
class ExportOptions:
    render: bool = True  # points.png; the PLY is always written
    width: int = 1280
    height: int = 960

    def __post_init__(self):
        check_fields(self, positive=("width", "height"))


# --------------------------------------------------------------------------------------------------
# PLY


def _points_and_colours(reconstruction: pycolmap.Reconstruction) -> tuple[np.ndarray, np.ndarray]:
    """World points (N, 3) float64 and their colours (N, 3) uint8 RGB, ordered by point id."""
    ids = sorted(reconstruction.points3D.keys())
    xyz = np.array([reconstruction.points3D[i].xyz for i in ids], float).reshape(-1, 3)
    rgb = np.array([reconstruction.points3D[i].color for i in ids], np.uint8).reshape(-1, 3)
    return xyz, rgb


_PLY_HEADER = (
    "ply\nformat binary_little_endian 1.0\nelement vertex {n}\n"
    "property double x\nproperty double y\nproperty double z\n"
    "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
)


def _write_points(xyz: np.ndarray, rgb: np.ndarray, path: Path) -> None:
    """Write points with uint8 colours as a binary PLY (the layout open3d writes and reads).

    Written with numpy: importing open3d costs ~0.5 s, more than the rest of the export.
    pycolmap's ``Reconstruction.export_PLY`` is faster still (0.6 ms against 24 ms for 4.3k points)
    but writes float32 coordinates (centimetres at 1e5 m from the origin) in its own point order."""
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
    xyz, rgb = _points_and_colours(reconstruction)
    if len(xyz) == 0:  # legitimate (e.g. a failed run), but worth saying
        logger.warning("Reconstruction has no 3D points; writing an empty PLY to %s", path)
    _write_points(xyz, rgb, path)
    logger.info("Wrote %d points to %s", len(xyz), path)
    return len(xyz)


# --------------------------------------------------------------------------------------------------
# View and frustum geometry (pure numpy; shared by both rendering back ends)


@dataclass(frozen=True)
class _View:
    """A virtual camera looking at ``target`` from ``eye``."""

    eye: np.ndarray
    target: np.ndarray
    up: np.ndarray
    vertical_fov_deg: float
    near: float
    far: float


def _camera_records(reconstruction: pycolmap.Reconstruction) -> list[dict]:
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


def _frustum_lines(cameras: list[dict], depth: float) -> tuple[np.ndarray, np.ndarray]:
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


def _choose_view(points: np.ndarray, cameras: list[dict], aspect: float) -> tuple[_View, float]:
    """A viewpoint behind and above the cameras looking at the points' robust centre, framing them.

    Returns the view and the frustum depth to draw (a fraction of the scene's size).
    """
    centres = np.array([-np.asarray(c["R"]).T @ np.asarray(c["t"]) for c in cameras]).reshape(-1, 3)
    axes = np.array([np.asarray(c["R"])[2] for c in cameras]).reshape(-1, 3)  # viewing directions
    ups = np.array([-np.asarray(c["R"])[1] for c in cameras]).reshape(-1, 3)  # image up, in the world

    if len(points):
        target, radius = _robust_centre_radius(points)
    elif len(centres):
        target, radius = centres.mean(axis=0), 1.0
    else:
        target, radius = np.zeros(3), 1.0
    # Scene size: the robust point cloud and the cameras together.
    extent = max(radius, float(np.max(np.linalg.norm(centres - target, axis=1), initial=0.0)), 1e-6)
    frustum_depth = 0.08 * extent

    up = ups.mean(axis=0) if len(ups) else np.array([0.0, 0.0, 1.0])
    if np.linalg.norm(up) < 1e-6:
        up = np.array([0.0, 0.0, 1.0])
    up /= np.linalg.norm(up)
    # "Behind the cameras": from the points towards the cameras' mean centre; for a ring of cameras that
    # mean sits at the points, so use the reversed mean viewing direction, and failing that anything.
    back = centres.mean(axis=0) - target if len(centres) else np.zeros(3)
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
    screen_up = np.cross(right, forward)

    # Frame with the view direction fixed: an eye at target + s_x right + s_y up + D to_eye sees a point
    # at offset (a, b, c) (right, screen-up, to-eye) iff |a - s_x| <= (D - c) tan_x, and likewise for b.
    # The smallest D and its shift (s_x, s_y) have a closed form in the extreme values of c +- a / tan_x.
    tan_y = np.tan(np.radians(_VERTICAL_FOV_DEG) / 2)
    tan_x = tan_y * aspect
    margin = 1.08
    groups = []  # (offsets (N, 3), quantile): points may leave a few out, cameras may not
    if len(points):
        groups.append((points - target, 97.5))
    if len(centres):
        corners, _ = _frustum_lines(cameras, frustum_depth)
        groups.append((corners - target, 100.0))

    def extremes(axis: np.ndarray, tan: float) -> tuple[float, float]:
        plus, minus = -np.inf, -np.inf
        for q, quantile in groups:
            c, a = q @ to_eye, margin * (q @ axis)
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
    target = target + shift[0] * right + shift[1] * screen_up
    eye = target + distance * to_eye
    view = _View(
        eye=eye,
        target=target,
        up=screen_up,
        vertical_fov_deg=_VERTICAL_FOV_DEG,
        near=distance * 1e-3,
        far=distance * 10 + 10 * extent,
    )
    return view, frustum_depth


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


def _drawable_points(points: np.ndarray, colours: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop far outliers (beyond 5x the robust radius): they would only be specks at the border."""
    if len(points) == 0:
        return points, colours
    centre, radius = _robust_centre_radius(points)
    keep = np.linalg.norm(points - centre, axis=1) <= 5 * max(radius, 1e-9)
    return points[keep], colours[keep]


# --------------------------------------------------------------------------------------------------
# Back ends (run in the child process)


class _Filament:
    """open3d's OffscreenRenderer (Filament), kept for several pictures of one size: its start and its
    first frame (shader compilation) cost about 1 s on a software Vulkan device, a later frame 0.3 s.
    May abort the process: child only."""

    def __init__(self, width: int, height: int):
        import open3d as o3d

        self.o3d, self.width, self.height = o3d, width, height
        self.renderer = o3d.visualization.rendering.OffscreenRenderer(width, height)

    def render(self, points: np.ndarray, colours: np.ndarray, cameras: list[dict]) -> np.ndarray:
        o3d, width, height = self.o3d, self.width, self.height
        rendering = o3d.visualization.rendering
        view, frustum_depth = _choose_view(points, cameras, width / height)
        points, colours = _drawable_points(points, colours)
        scene = self.renderer.scene
        scene.clear_geometry()
        scene.set_background([*_BACKGROUND, 1.0])
        # Post-processing (tone mapping) would turn the white background grey.
        scene.view.set_post_processing(False)
        if len(points):
            pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
            pcd.colors = o3d.utility.Vector3dVector(colours)
            material = rendering.MaterialRecord()
            material.shader = "defaultUnlit"
            material.point_size = max(2.0, 4.0 * width / 1280)
            scene.add_geometry("points", pcd, material)
        if cameras:
            vertices, lines = _frustum_lines(cameras, frustum_depth)
            line_set = o3d.geometry.LineSet(
                o3d.utility.Vector3dVector(vertices), o3d.utility.Vector2iVector(lines)
            )
            line_set.paint_uniform_color(_FRUSTUM_COLOUR)
            material = rendering.MaterialRecord()
            material.shader = "unlitLine"
            material.line_width = max(1.5, 2.5 * width / 1280)
            scene.add_geometry("cameras", line_set, material)
        camera = scene.camera
        camera.set_projection(
            view.vertical_fov_deg, width / height, view.near, view.far, rendering.Camera.FovType.Vertical
        )
        camera.look_at(view.target, view.eye, view.up)
        return np.asarray(self.renderer.render_to_image())[:, :, :3].copy()


def _render_filament(
    points: np.ndarray, colours: np.ndarray, cameras: list[dict], width: int, height: int
) -> np.ndarray:
    """Render with open3d's OffscreenRenderer (Filament). May abort the process: child only."""
    return _Filament(width, height).render(points, colours, cameras)


def _render_legacy(
    points: np.ndarray, colours: np.ndarray, cameras: list[dict], width: int, height: int
) -> np.ndarray:
    """Render with the legacy Visualizer in an invisible window (falls back to Mesa EGL by itself)."""
    import open3d as o3d

    view, frustum_depth = _choose_view(points, cameras, width / height)
    points, colours = _drawable_points(points, colours)
    vis = o3d.visualization.Visualizer()
    if not vis.create_window(width=width, height=height, visible=False):
        raise RuntimeError("open3d legacy Visualizer could not create a window")
    try:
        if len(points):
            pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
            pcd.colors = o3d.utility.Vector3dVector(colours)
            vis.add_geometry(pcd)
        if cameras:
            vertices, lines = _frustum_lines(cameras, frustum_depth)
            line_set = o3d.geometry.LineSet(
                o3d.utility.Vector3dVector(vertices), o3d.utility.Vector2iVector(lines)
            )
            line_set.paint_uniform_color(_FRUSTUM_COLOUR)
            vis.add_geometry(line_set)
        option = vis.get_render_option()
        option.background_color = np.array(_BACKGROUND)
        option.point_size = max(2.0, 4.0 * width / 1280)
        option.line_width = 2.0  # ignored by core-profile GL drivers; lines are then 1 px

        # The legacy view control accepts a pinhole camera only with the principal point at the centre.
        focal = (height / 2) / np.tan(np.radians(view.vertical_fov_deg) / 2)
        params = o3d.camera.PinholeCameraParameters()
        params.intrinsic = o3d.camera.PinholeCameraIntrinsic(
            width, height, focal, focal, width / 2 - 0.5, height / 2 - 0.5
        )
        R = geometry.look_at(view.eye, view.target, view.up)
        extrinsic = np.eye(4)
        extrinsic[:3, :3] = R
        extrinsic[:3, 3] = -R @ view.eye
        params.extrinsic = extrinsic
        control = vis.get_view_control()
        if not control.convert_from_pinhole_camera_parameters(params, allow_arbitrary=True):
            raise RuntimeError("open3d legacy view control rejected the camera")
        vis.poll_events()
        vis.update_renderer()
        buffer = np.asarray(vis.capture_screen_float_buffer(do_render=True))
    finally:
        vis.destroy_window()
    return (np.clip(buffer, 0, 1) * 255 + 0.5).astype(np.uint8)


def draw_caption(image: np.ndarray, lines: list[str]) -> np.ndarray:
    """`lines` of text on a light band at the bottom of the RGB `image` (same size; OpenCV's Hershey
    font knows ASCII only, other letters show as '?'; a line too long for the width is cut with '...')."""
    import cv2

    if not lines:
        return image
    h, w = image.shape[:2]
    scale = max(0.35, min(0.6, w / 2200))
    step = int(round(38 * scale))
    band = min(h, step * len(lines) + step // 2)
    out = image.copy()
    out[h - band:] = (0.25 * out[h - band:] + 0.75 * 255).astype(np.uint8)
    for k, line in enumerate(lines):
        text = line.encode("ascii", "replace").decode("ascii")
        while text and cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][0] > w - 20:
            text = text[:-4] + "..." if len(text) > 4 else ""
        cv2.putText(out, text, (10, h - band + step * (k + 1)), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 1,
                    cv2.LINE_AA)
    return out


def tile_pngs(paths: list[Path], out: Path, *, columns: int = 2, tile_width: int = 960) -> Path | None:
    """The PNGs `paths` side by side (`columns` per row, each scaled to `tile_width`) in one PNG at `out`:
    the overview of a collection's scenes. None (nothing written) when none of them reads."""
    import cv2

    tiles = [im for im in (cv2.imread(str(p)) for p in paths) if im is not None]
    if not tiles:
        return None
    tiles = [cv2.resize(t, (tile_width, int(round(t.shape[0] * tile_width / t.shape[1]))),
                        interpolation=cv2.INTER_AREA) for t in tiles]
    height = max(t.shape[0] for t in tiles)
    blank = np.full((height, tile_width, 3), 255, np.uint8)
    padded = [np.vstack([t, np.full((height - t.shape[0], tile_width, 3), 255, np.uint8)]) for t in tiles]
    padded += [blank] * (-len(padded) % columns)
    rows = [np.hstack(padded[i:i + columns]) for i in range(0, len(padded), columns)]
    ok, png = cv2.imencode(".png", np.vstack(rows))
    if not ok:
        return None
    return files.write_bytes(out, png.tobytes(), what="the scenes' overview")


def _render_files(
    points_path: Path, cameras_path: Path, png_path: Path, width: int, height: int, backend: str,
    caption: list[str] = (), renderer: _Filament | None = None,
) -> None:
    """Child-process body: read the exported files, render with ``backend`` (or the kept `renderer`),
    write the PNG."""
    import cv2
    import open3d as o3d

    pcd = o3d.io.read_point_cloud(str(points_path))
    points = np.asarray(pcd.points, float)
    colours = np.asarray(pcd.colors, float) if pcd.has_colors() else np.full((len(points), 3), 0.3)
    cameras = json.loads(Path(cameras_path).read_text())
    if renderer is not None:
        image = renderer.render(points, colours, cameras)
    else:
        image = {"filament": _render_filament, "legacy": _render_legacy}[backend](points, colours, cameras,
                                                                                  width, height)
    if image.shape[:2] != (height, width):
        raise RuntimeError(f"{backend} returned an image of shape {image.shape}, expected {(height, width)}")
    image = draw_caption(image, list(caption))
    # Encoded in memory: cv2.imwrite aborts the process (libpng) when the disk fills up.
    ok, png = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    Path(png_path).write_bytes(png.tobytes())


_REPLY = "@colmap-hartley-render "  # marks the worker's replies among open3d's own output on stdout


def _serve(width: int, height: int) -> None:
    """The render worker's body: start Filament and draw a first frame while the run does other
    work, then render every job (one JSON line on stdin) until stdin closes."""
    renderer = _Filament(width, height)
    renderer.render(np.random.default_rng(0).random((16, 3)), np.full((16, 3), 0.5), [])  # compiles the shaders
    print(_REPLY + json.dumps({"ready": True}), flush=True)
    for line in sys.stdin:
        job = json.loads(line)
        try:
            _render_files(Path(job["points"]), Path(job["cameras"]), Path(job["png"]), width, height, "filament",
                          job.get("caption", []), renderer=renderer)
            reply = {"ok": True}
        except Exception as exc:  # reported to the parent, which falls back to one-shot rendering
            reply = {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
        print(_REPLY + json.dumps(reply), flush=True)


class RenderWorker:
    """A rendering child process started early (``python -m colmap_hartley.export.render --serve``): open3d's
    import and Filament's start (about 1.5 s) overlap with extraction and matching instead of
    waiting at the end, and one renderer draws every scene of a collection. When it cannot render
    (no Vulkan driver: Filament aborts the child), `render_png` falls back to one-shot children."""

    def __init__(self, width: int, height: int):
        import queue
        import threading

        self.width, self.height = width, height
        self.replies: queue.Queue = queue.Queue()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "colmap_hartley.export.render", "--serve", "--width", str(width),
             "--height", str(height)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=_child_env())

        def read():
            for line in self.proc.stdout:
                if line.startswith(_REPLY):
                    self.replies.put(json.loads(line[len(_REPLY):]))
            self.replies.put(None)  # the child is gone

        threading.Thread(target=read, name="render-worker", daemon=True).start()

    def render(self, points: Path, cameras: Path, png: Path, caption: Path, timeout: float) -> bool:
        """True when the worker wrote `png`; False when it failed, died or timed out (it is then closed)."""
        import queue

        if self.proc.poll() is not None:
            return False
        job = {"points": str(points), "cameras": str(cameras), "png": str(png),
               "caption": json.loads(Path(caption).read_text())}
        try:
            self.proc.stdin.write(json.dumps(job) + "\n")
            self.proc.stdin.flush()
            deadline = time.monotonic() + timeout
            while True:
                reply = self.replies.get(timeout=max(0.0, deadline - time.monotonic()))
                if reply is None or "ok" in reply:
                    break
        except (OSError, queue.Empty):
            reply = None
        if reply is None:
            self.close()
            return False
        if not reply["ok"]:
            logger.warning("the render worker failed: %s", reply.get("error"))
        return bool(reply["ok"])

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self.proc.stdin.close()
                self.proc.wait(timeout=5)
            except (OSError, subprocess.TimeoutExpired):
                self.proc.kill()
                self.proc.wait()


def _child_env() -> dict:
    env = dict(os.environ)
    # The child must import this package even when it is not installed (e.g. run from a checkout).
    package_root = str(Path(__file__).resolve().parents[1])
    env["PYTHONPATH"] = os.pathsep.join(p for p in (package_root, env.get("PYTHONPATH")) if p)
    return env


# --------------------------------------------------------------------------------------------------
# Public entry point (parent side)


def _is_blank(png_path: Path) -> bool:
    """True if the PNG is missing, unreadable or a single colour (what a failed GL context gives)."""
    import cv2

    image = cv2.imread(str(png_path))
    return image is None or int(image.max()) == int(image.min())


def render_png(
    reconstruction: pycolmap.Reconstruction,
    path: str | os.PathLike,
    *,
    width: int = 1280,
    height: int = 960,
    backends: tuple[str, ...] = BACKENDS,
    caption: list[str] = (),
    worker: RenderWorker | None = None,
) -> None:
    """Render the coloured points and every registered camera's frustum to a PNG, offscreen.

    The view looks from behind and above the cameras at the points' robust centre and frames the points
    (ignoring the farthest 5 %) and all cameras; frusta are drawn at 8 % of the scene's size. Rendering
    happens in a child process, trying ``backends`` in order; if all fail, a warning is logged and no PNG
    is written. This function never raises because of rendering; a PNG that cannot be written is
    :class:`files.WriteFailed` (nothing partial is left).

    Args:
        reconstruction: The model to draw.
        path: Output PNG file (parent directories are created).
        width, height: Image size in pixels.
        backends: Rendering back ends to try, from ``("filament", "legacy")``.
        caption: Lines of text written at the bottom of the picture (`draw_caption`).
        worker: A started `RenderWorker` of this size, tried first (Filament).
    """
    unknown = [b for b in backends if b not in BACKENDS]
    if unknown:
        raise ValueError(f"Unknown rendering backend(s) {unknown}; choose from {BACKENDS}")
    path = Path(path)
    files.make_dirs(path.parent, what="the rendering's folder")
    t0 = time.perf_counter()
    xyz, rgb = _points_and_colours(reconstruction)
    cameras = _camera_records(reconstruction)
    if len(xyz) == 0 and not cameras:
        logger.warning("Nothing to render (no points, no registered images); no PNG written to %s", path)
        return

    env = _child_env()
    with tempfile.TemporaryDirectory(prefix="colmap_hartley_render_") as tmp:
        points_path, cameras_path = Path(tmp) / "points.ply", Path(tmp) / "cameras.json"
        _write_points(xyz, rgb, points_path)
        cameras_path.write_text(json.dumps(cameras))
        caption_path = Path(tmp) / "caption.json"
        caption_path.write_text(json.dumps(list(caption)))
        tmp_png = Path(tmp) / "render.png"
        tried_worker = False
        if worker is not None and "filament" in backends and (worker.width, worker.height) == (width, height):
            tried_worker = True
            if worker.render(points_path, cameras_path, tmp_png, caption_path, _RENDER_TIMEOUT_S) and \
                    not _is_blank(tmp_png):
                files.write_bytes(path, tmp_png.read_bytes(), what="the rendering")
                logger.info("Rendered %d points and %d cameras to %s (%.1f s)", len(xyz), len(cameras), path,
                            time.perf_counter() - t0)
                return
        for backend in backends:
            if tried_worker and backend == "filament" and worker.proc.poll() is not None:
                continue  # the worker died in Filament: a fresh child would die the same way
            command = [
                sys.executable, "-m", "colmap_hartley.export.render", str(points_path), str(cameras_path),
                str(tmp_png), "--width", str(width), "--height", str(height), "--backend", backend,
                "--caption", str(caption_path),
            ]  # fmt: skip
            try:
                result = subprocess.run(
                    command, capture_output=True, text=True, timeout=_RENDER_TIMEOUT_S, env=env
                )
            except subprocess.TimeoutExpired:
                logger.warning("Rendering with %s timed out after %.0f s", backend, _RENDER_TIMEOUT_S)
                continue
            logger.debug("%s renderer output:\n%s%s", backend, result.stdout, result.stderr)
            if result.returncode != 0:
                # A negative code is a signal: -6 is the SIGABRT of Filament without a Vulkan driver.
                lines = result.stderr.strip().splitlines()
                tail = " | ".join([ln.strip() for ln in lines if "reason" in ln.lower()][-2:] or lines[-3:])
                logger.warning(
                    "Rendering with %s failed (exit code %d): %s", backend, result.returncode, tail
                )
                continue
            if _is_blank(tmp_png):
                logger.warning("Rendering with %s gave a blank image; trying the next back end", backend)
                continue
            # Copied whole under a temporary name next to `path`: the temporary folder may be on another disk.
            files.write_bytes(path, tmp_png.read_bytes(), what="the rendering")
            logger.info(
                "Rendered %d points and %d cameras to %s with %s (%.1f s)",
                len(xyz), len(cameras), path, backend, time.perf_counter() - t0,
            )  # fmt: skip
            return
    logger.warning("Could not render %s with any of %s; no PNG written", path, list(backends))


def main(argv: list[str] | None = None) -> int:
    """Child-process entry point: ``python -m colmap_hartley.export.render POINTS CAMERAS PNG``."""
    parser = argparse.ArgumentParser(description="Render a PLY and camera frusta to a PNG (offscreen).")
    parser.add_argument("points", type=Path, nargs="?", help="PLY point cloud (with colours)")
    parser.add_argument("cameras", type=Path, nargs="?", help="JSON list of cameras: name, width, height, K, R, t")
    parser.add_argument("png", type=Path, nargs="?", help="output PNG")
    parser.add_argument("--width", type=int, default=1280)
    parser.add_argument("--height", type=int, default=960)
    parser.add_argument("--backend", choices=BACKENDS, default="filament")
    parser.add_argument("--caption", type=Path, help="JSON list of text lines written at the bottom")
    parser.add_argument("--serve", action="store_true", help="a render worker: jobs as JSON lines on stdin")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.serve:
        _serve(args.width, args.height)
        return 0
    if args.png is None:
        parser.error("POINTS, CAMERAS and PNG are needed (or --serve)")
    caption = json.loads(args.caption.read_text()) if args.caption else []
    _render_files(args.points, args.cameras, args.png, args.width, args.height, args.backend, caption)
    return 0


if __name__ == "__main__":
    sys.exit(main())

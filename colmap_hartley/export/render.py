"""Drawing points and camera frusta offscreen, in a child process: the Filament and legacy back ends,
captions, the scenes' overview, and the child's entry point.

The child (``python -m colmap_hartley.export.render POINTS.ply CAMERAS.json OUT.png``, or ``--serve``
for a render worker) is started by `colmap_hartley.export.worker`: open3d's Filament renderer aborts
the whole process (SIGABRT) when it finds no usable Vulkan driver, instead of raising. Filament draws
thick lines and round points; the legacy ``Visualizer(visible=False)`` uses Mesa's EGL by itself.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from colmap_hartley import files, workers
from colmap_hartley.export.view import Framing, choose_view, drawable_points, frustum_lines
from colmap_hartley.solver import geometry
from colmap_hartley.validation import check_fields

__all__ = ["BACKENDS", "REPLY_PREFIX", "ExportOptions", "child_main", "draw_caption", "draw_legend", "render_files",
           "tile_pngs"]

BACKENDS = ("filament", "legacy")
_BACKGROUND = (1.0, 1.0, 1.0)
_FRUSTUM_COLOUR = (0.85, 0.1, 0.1)
REPLY_PREFIX = "@colmap-hartley-render "  # marks the worker's replies among open3d's own output on stdout


@dataclass(kw_only=True)
class ExportOptions:
    """The export stage: points.ply always; points.png of this size when `render`."""

    render: bool = True  # points.png; the PLY is always written
    width: int = 1280
    height: int = 960

    def __post_init__(self):
        check_fields(self, positive=("width", "height"))


# --------------------------------------------------------------------------------------------------
# Back ends (run in the child process)


class Filament:
    """open3d's OffscreenRenderer (Filament), kept for several pictures of one size: its start and its
    first frame (shader compilation) cost more than a later frame (docs/measurements.md, "Export").
    May abort the process: child only."""

    def __init__(self, width: int, height: int):
        import open3d as o3d

        self.o3d, self.width, self.height = o3d, width, height
        self.renderer = o3d.visualization.rendering.OffscreenRenderer(width, height)

    def render(self, points: np.ndarray, colours: np.ndarray, cameras: list[dict],
               reserve: float = 0.0) -> tuple[np.ndarray, Framing]:
        o3d, width, height = self.o3d, self.width, self.height
        rendering = o3d.visualization.rendering
        framing = choose_view(points, cameras, width / height, reserve)
        view, frustum_depth = framing.view, framing.frustum_depth
        cameras = [cameras[i] for i in framing.shown]
        points, colours = drawable_points(points, colours)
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
            vertices, lines = frustum_lines(cameras, frustum_depth)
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
        return np.asarray(self.renderer.render_to_image())[:, :, :3].copy(), framing


def _render_filament(
    points: np.ndarray, colours: np.ndarray, cameras: list[dict], width: int, height: int, reserve: float = 0.0
) -> tuple[np.ndarray, Framing]:
    """Render with open3d's OffscreenRenderer (Filament). May abort the process: child only."""
    return Filament(width, height).render(points, colours, cameras, reserve)


def _render_legacy(
    points: np.ndarray, colours: np.ndarray, cameras: list[dict], width: int, height: int, reserve: float = 0.0
) -> tuple[np.ndarray, Framing]:
    """Render with the legacy Visualizer in an invisible window (falls back to Mesa EGL by itself)."""
    import open3d as o3d

    framing = choose_view(points, cameras, width / height, reserve)
    view, frustum_depth = framing.view, framing.frustum_depth
    cameras = [cameras[i] for i in framing.shown]
    points, colours = drawable_points(points, colours)
    vis = o3d.visualization.Visualizer()
    if not vis.create_window(width=width, height=height, visible=False):
        raise RuntimeError("open3d legacy Visualizer could not create a window")
    try:
        if len(points):
            pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
            pcd.colors = o3d.utility.Vector3dVector(colours)
            vis.add_geometry(pcd)
        if cameras:
            vertices, lines = frustum_lines(cameras, frustum_depth)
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
    return (np.clip(buffer, 0, 1) * 255 + 0.5).astype(np.uint8), framing


def _text_scale(width: int) -> tuple[float, int]:
    """The captions' and the legend's font scale and line step for a picture `width` pixels wide."""
    scale = max(0.35, min(0.6, width / 2200))
    return scale, int(round(38 * scale))


def _band(width: int, lines: int) -> int:
    """Pixels of a text band of `lines` lines."""
    step = _text_scale(width)[1]
    return step * lines + step // 2 if lines else 0


def _scale_bar(pixels_per_unit: float, width: int) -> tuple[float, int]:
    """A round length (1, 2 or 5 x 10^k model units) drawn about a sixth of the picture wide, and its pixels."""
    want = width / 6 / max(pixels_per_unit, 1e-12)
    units = max((m * 10.0 ** np.floor(np.log10(want)) for m in (1, 2, 5, 10)), key=lambda u: (u <= want, u))
    return float(units), int(round(units * pixels_per_unit))


def draw_legend(image: np.ndarray, framing: Framing, *, num_points: int) -> np.ndarray:
    """What the colours and frusta mean, how many cameras are drawn or beyond the picture, and a scale
    bar (at the depth of the picture's centre), on a light box at the top left of the RGB `image`."""
    import cv2

    h, w = image.shape[:2]
    scale, step = _text_scale(w)
    units, bar = _scale_bar(framing.pixels_per_unit(h), w)
    cams = f"camera (apex at its centre): {len(framing.shown)} drawn"
    if framing.hidden:
        cams += f", {framing.hidden} farther off not drawn"
    lines = [cams, f"3D point in its photo's colour: {num_points}",
             f"{units:g} model unit{'' if units == 1 else 's'} at the centre (COLMAP's scale is arbitrary)"]
    icon = int(round(2.2 * step))
    width = icon + 12 + max(cv2.getTextSize(t, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][0] for t in lines)
    width = max(width, min(bar, w // 3) + 12)
    out = image.copy()
    box = out[6:14 + step * len(lines) + step // 2, 6:min(w, 18 + width)]
    box[:] = (0.25 * box + 0.75 * 255).astype(np.uint8)
    red = tuple(int(255 * c) for c in _FRUSTUM_COLOUR)
    y = 10 + step
    x = 14
    apex, base = (x, y - step // 3), [(x + icon - 4, y - step // 2 - 3), (x + icon - 4, y + 1)]
    for p in base:
        cv2.line(out, apex, p, red, 1, cv2.LINE_AA)
    cv2.line(out, base[0], base[1], red, 1, cv2.LINE_AA)
    cv2.circle(out, (x + icon // 2, y + step - step // 3), max(2, step // 6), (120, 110, 90), -1, cv2.LINE_AA)
    y_bar = y + 2 * step - step // 3
    cv2.line(out, (x, y_bar), (x + min(bar, w // 3), y_bar), (0, 0, 0), 2, cv2.LINE_AA)
    for k, text in enumerate(lines):
        tx = x + icon + 8 if k < 2 else x + min(bar, w // 3) + 8
        cv2.putText(out, text, (tx, y + k * step), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 1, cv2.LINE_AA)
    return out


def draw_caption(image: np.ndarray, lines: list[str]) -> np.ndarray:
    """`lines` of text on a light band at the bottom of the RGB `image` (same size; OpenCV's Hershey
    font knows ASCII only, other letters show as '?'; a line too long for the width is cut with '...')."""
    import cv2

    if not lines:
        return image
    h, w = image.shape[:2]
    scale, step = _text_scale(w)
    band = min(h, _band(w, len(lines)))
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


def render_files(
    points_path: Path, cameras_path: Path, png_path: Path, width: int, height: int, backend: str,
    caption: list[str] = (), renderer: Filament | None = None,
) -> None:
    """Child-process body: read the exported files, render with ``backend`` (or the kept `renderer`),
    write the PNG."""
    import cv2
    import open3d as o3d

    pcd = o3d.io.read_point_cloud(str(points_path))
    points = np.asarray(pcd.points, float)
    colours = np.asarray(pcd.colors, float) if pcd.has_colors() else np.full((len(points), 3), 0.3)
    cameras = json.loads(Path(cameras_path).read_text())
    caption = list(caption)
    reserve = max(_band(width, 3) + 14, _band(width, len(caption))) / height  # the legend's and the caption's
    if renderer is not None:
        image, framing = renderer.render(points, colours, cameras, reserve)
    else:
        draw = {"filament": _render_filament, "legacy": _render_legacy}[backend]
        image, framing = draw(points, colours, cameras, width, height, reserve)
    if image.shape[:2] != (height, width):
        raise RuntimeError(f"{backend} returned an image of shape {image.shape}, expected {(height, width)}")
    image = draw_legend(draw_caption(image, caption), framing, num_points=len(points))
    # Encoded in memory: cv2.imwrite aborts the process (libpng) when the disk fills up.
    ok, png = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    Path(png_path).write_bytes(png.tobytes())


# --------------------------------------------------------------------------------------------------
# The child's entry points


def serve(width: int, height: int) -> None:
    """The render worker's body: start Filament and draw a first frame while the run does other
    work, then render every job (one JSON line on stdin) until stdin closes."""
    renderer = Filament(width, height)
    renderer.render(np.random.default_rng(0).random((16, 3)), np.full((16, 3), 0.5), [])  # compiles the shaders
    workers.send_line(sys.stdout, {"ready": True}, REPLY_PREFIX)
    for job in workers.read_lines(sys.stdin):
        try:
            render_files(Path(job["points"]), Path(job["cameras"]), Path(job["png"]), width, height, "filament",
                          job.get("caption", []), renderer=renderer)
            reply = {"ok": True}
        except Exception as exc:  # reported to the parent, which falls back to one-shot rendering
            reply = {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
        workers.send_line(sys.stdout, reply, REPLY_PREFIX)


def child_main(argv: list[str] | None = None) -> int:
    """Child-process entry point: ``python -m colmap_hartley.export.render POINTS CAMERAS PNG --width W
    --height H`` (one picture) or ``... --serve --width W --height H`` (a render worker)."""
    parser = argparse.ArgumentParser(description="Render a PLY and camera frusta to a PNG (offscreen).")
    parser.add_argument("points", type=Path, nargs="?", help="PLY point cloud (with colours)")
    parser.add_argument("cameras", type=Path, nargs="?", help="JSON list of cameras: name, width, height, K, R, t")
    parser.add_argument("png", type=Path, nargs="?", help="output PNG")
    parser.add_argument("--width", type=int, required=True)
    parser.add_argument("--height", type=int, required=True)
    parser.add_argument("--backend", choices=BACKENDS, default="filament")
    parser.add_argument("--caption", type=Path, help="JSON list of text lines written at the bottom")
    parser.add_argument("--serve", action="store_true", help="a render worker: jobs as JSON lines on stdin")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.serve:
        serve(args.width, args.height)
        return 0
    if args.png is None:
        parser.error("POINTS, CAMERAS and PNG are needed (or --serve)")
    caption = json.loads(args.caption.read_text()) if args.caption else []
    render_files(args.points, args.cameras, args.png, args.width, args.height, args.backend, caption)
    return 0


if __name__ == "__main__":
    sys.exit(child_main())

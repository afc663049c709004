"""The parent's side of rendering: the render worker started early (`RenderWorker`) and `render_png`,
which tries it and then one-shot children, each back end in turn.

Every picture is drawn in a child process (`colmap_hartley.export.render`) because open3d's Filament
renderer aborts the whole process (SIGABRT) when it finds no usable Vulkan driver, instead of
raising. If every back end fails the caller gets a logged warning and no PNG.
"""

from __future__ import annotations

import json
import logging
import os
import queue
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from colmap_hartley import files, workers
from colmap_hartley.export.ply import points_and_colours, write_points
from colmap_hartley.export.render import BACKENDS, REPLY_PREFIX
from colmap_hartley.export.view import camera_records

if TYPE_CHECKING:
    import pycolmap

__all__ = ["RenderWorker", "render_png"]

logger = logging.getLogger(__name__)

_CHILD = "colmap_hartley.export.render"
# Generous: Filament starts slowly on a software Vulkan device (docs "Export"); a hung GL driver must not hang us.
_RENDER_TIMEOUT_S = 120.0


def _child_env() -> dict[str, str]:
    return workers.child_env(os.environ.get("PYTHONPATH"))


class RenderWorker(workers.Child):
    """A rendering child process started early (``python -m colmap_hartley.export.render --serve``):
    open3d's import and Filament's start overlap with extraction and matching instead of waiting at
    the end (docs/measurements.md, "Export"), and one renderer draws every scene of a collection. When
    it cannot render (no Vulkan driver: Filament aborts the child), `render_png` falls back to one-shot
    children."""

    def __init__(self, width: int, height: int):
        self.width, self.height = width, height
        self.replies: queue.Queue = queue.Queue()
        super().__init__(_CHILD, "--serve", "--width", str(width), "--height", str(height), env=_child_env(),
                         text=True, stderr=subprocess.DEVNULL)

        def read():
            for reply in workers.read_lines(self.proc.stdout, REPLY_PREFIX):
                self.replies.put(reply)
            self.replies.put(None)  # the child is gone

        threading.Thread(target=read, name="render-worker", daemon=True).start()

    def render(self, points: Path, cameras: Path, png: Path, caption: Path, timeout: float) -> bool:
        """True when the worker wrote `png`; False when it failed, died or timed out (it is then closed)."""
        if not self.alive():
            return False
        job = {"points": str(points), "cameras": str(cameras), "png": str(png),
               "caption": json.loads(Path(caption).read_text())}
        try:
            workers.send_line(self.proc.stdin, job)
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


@dataclass(frozen=True)
class _Job:
    """The files a child reads (points, cameras, caption) and the PNG it writes, in a temporary folder."""

    points: Path
    cameras: Path
    caption: Path
    png: Path

    @classmethod
    def write(cls, folder: Path, xyz: np.ndarray, rgb: np.ndarray, cameras: list[dict], caption: list[str]) -> _Job:
        job = cls(folder / "points.ply", folder / "cameras.json", folder / "caption.json", folder / "render.png")
        write_points(xyz, rgb, job.points)
        job.cameras.write_text(json.dumps(cameras))
        job.caption.write_text(json.dumps(list(caption)))
        return job


def _is_blank(png_path: Path) -> bool:
    """True if the PNG is missing, unreadable or a single colour (what a failed GL context gives)."""
    import cv2

    image = cv2.imread(str(png_path))
    return image is None or int(image.max()) == int(image.min())


def _render_once(job: _Job, width: int, height: int, backend: str) -> bool:
    """One one-shot child with `backend`; True when it wrote a picture that is not blank."""
    command = [
        sys.executable, "-m", _CHILD, str(job.points), str(job.cameras), str(job.png),
        "--width", str(width), "--height", str(height), "--backend", backend, "--caption", str(job.caption),
    ]  # fmt: skip
    try:
        result = subprocess.run(command, capture_output=True, text=True, timeout=_RENDER_TIMEOUT_S, env=_child_env())
    except subprocess.TimeoutExpired:
        logger.warning("Rendering with %s timed out after %.0f s", backend, _RENDER_TIMEOUT_S)
        return False
    logger.debug("%s renderer output:\n%s%s", backend, result.stdout, result.stderr)
    if result.returncode != 0:
        # A negative code is a signal: -6 is the SIGABRT of Filament without a Vulkan driver.
        lines = result.stderr.strip().splitlines()
        tail = " | ".join([ln.strip() for ln in lines if "reason" in ln.lower()][-2:] or lines[-3:])
        logger.warning("Rendering with %s failed (exit code %d): %s", backend, result.returncode, tail)
        return False
    if _is_blank(job.png):
        logger.warning("Rendering with %s gave a blank image; trying the next back end", backend)
        return False
    return True


def _render_job(job: _Job, width: int, height: int, backends: tuple[str, ...],
                worker: RenderWorker | None) -> str | None:
    """The worker (when it fits), then a one-shot child per back end, until one draws `job`: None if
    none did, else "" for the worker or the back end's name."""
    tried_worker = False
    if worker is not None and "filament" in backends and (worker.width, worker.height) == (width, height):
        tried_worker = True
        if worker.render(job.points, job.cameras, job.png, job.caption, _RENDER_TIMEOUT_S) and \
                not _is_blank(job.png):
            return ""
    for backend in backends:
        if tried_worker and backend == "filament" and not worker.alive():
            continue  # the worker died in Filament: a fresh child would die the same way
        if _render_once(job, width, height, backend):
            return backend
    return None


def render_png(
    reconstruction: pycolmap.Reconstruction,
    path: str | os.PathLike,
    *,
    width: int,
    height: int,
    backends: tuple[str, ...] = BACKENDS,
    caption: list[str] = (),
    worker: RenderWorker | None = None,
) -> None:
    """Render the coloured points and every registered camera's frustum to a PNG, offscreen.

    The view looks from behind and above the cameras at the points and frames their robust extent (2 %
    may fall outside each edge) with the cameras that keep the points at a third of the picture or more; the
    others are counted in the legend (what the colours and frusta mean, a scale bar), not drawn (`view`). Rendering
    happens in a child process, trying ``backends`` in order; if all fail, a warning is logged and no PNG
    is written. This function never raises because of rendering; a PNG that cannot be written is
    :class:`files.WriteFailed` (nothing partial is left).

    Args:
        reconstruction: The model to draw.
        path: Output PNG file (parent directories are created).
        width, height: Image size in pixels (`render.ExportOptions`).
        backends: Rendering back ends to try, from ``("filament", "legacy")``.
        caption: Lines of text written at the bottom of the picture (`render.draw_caption`).
        worker: A started `RenderWorker` of this size, tried first (Filament).
    """
    unknown = [b for b in backends if b not in BACKENDS]
    if unknown:
        raise ValueError(f"Unknown rendering backend(s) {unknown}; choose from {BACKENDS}")
    path = Path(path)
    files.make_dirs(path.parent, what="the rendering's folder")
    t0 = time.perf_counter()
    xyz, rgb = points_and_colours(reconstruction)
    cameras = camera_records(reconstruction)
    if len(xyz) == 0 and not cameras:
        logger.warning("Nothing to render (no points, no registered images); no PNG written to %s", path)
        return
    with tempfile.TemporaryDirectory(prefix="colmap_hartley_render_") as tmp:
        job = _Job.write(Path(tmp), xyz, rgb, cameras, caption)
        backend = _render_job(job, width, height, backends, worker)
        if backend is not None:
            # Copied whole under a temporary name next to `path`: the temporary folder may be on another disk.
            files.write_bytes(path, job.png.read_bytes(), what="the rendering")
            logger.info("Rendered %d points and %d cameras to %s%s (%.1f s)", len(xyz), len(cameras), path,
                        f" with {backend}" if backend else "", time.perf_counter() - t0)
            return
    logger.warning("Could not render %s with any of %s; no PNG written", path, list(backends))

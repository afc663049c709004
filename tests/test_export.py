"""Exports: PLY round trip through open3d, offscreen PNG rendering and its fallbacks."""

from __future__ import annotations

import logging

import cv2
import numpy as np
import pycolmap
import pytest

from colmap_hartley.export.ply import points_and_colours, write_ply
from colmap_hartley.export.view import camera_records, choose_view
from colmap_hartley.export.worker import RenderWorker, render_png

o3d = pytest.importorskip("open3d")


def _reconstruction_with_points(
    n: int, seed: int = 0
) -> tuple[pycolmap.Reconstruction, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    rec = pycolmap.Reconstruction()
    xyz = rng.normal(size=(n, 3))
    rgb = rng.integers(0, 256, (n, 3)).astype(np.uint8)
    for p, c in zip(xyz, rgb):
        rec.add_point3D(p, pycolmap.Track(), c)
    return rec, xyz, rgb


@pytest.fixture(scope="module")
def synthetic_model() -> pycolmap.Reconstruction:
    """Eight cameras around a ball of 500 points, coloured by position, and a few far outliers."""
    pycolmap.set_random_seed(0)
    options = pycolmap.SyntheticDatasetOptions(
        num_rigs=8,
        num_frames_per_rig=1,
        num_points3D=500,
        camera_model_id=pycolmap.CameraModelId.PINHOLE,
        camera_params=[600.0, 600.0, 512.0, 384.0],
    )
    rec = pycolmap.synthesize_dataset(options)
    for point in rec.points3D.values():
        point.color = np.clip((point.xyz * 0.5 + 0.5) * 255, 0, 255).astype(np.uint8)
    for k in range(5):
        rec.add_point3D(np.full(3, 500.0 * (k + 1)), pycolmap.Track(), np.array([0, 0, 0], np.uint8))
    return rec


def test_write_ply_round_trip(tmp_path) -> None:
    rec, xyz, rgb = _reconstruction_with_points(257)
    path = tmp_path / "sub" / "points.ply"
    assert write_ply(rec, path) == 257
    pcd = o3d.io.read_point_cloud(str(path))
    assert len(pcd.points) == 257
    # Points are written in point-id order, which is insertion order here.
    np.testing.assert_allclose(np.asarray(pcd.points), xyz, rtol=0, atol=1e-12)
    assert pcd.has_colors()
    np.testing.assert_array_equal(np.round(np.asarray(pcd.colors) * 255).astype(np.uint8), rgb)


def test_write_ply_empty(tmp_path, caplog: pytest.LogCaptureFixture) -> None:
    path = tmp_path / "empty.ply"
    with caplog.at_level(logging.WARNING):
        assert write_ply(pycolmap.Reconstruction(), path) == 0
    assert "no 3D points" in caplog.text
    assert len(o3d.io.read_point_cloud(str(path)).points) == 0


def _render_or_skip(rec, path, caplog, **kwargs) -> np.ndarray:
    with caplog.at_level(logging.WARNING):
        render_png(rec, path, **kwargs)
    if not path.exists():
        pytest.skip(f"offscreen rendering is not possible on this machine: {caplog.text.strip()}")
    image = cv2.imread(str(path))
    assert image is not None
    return image


def _check_picture(image: np.ndarray, width: int, height: int) -> None:
    assert image.shape == (height, width, 3)
    assert image.min() != image.max()
    b, g, r = (image[..., k].astype(int) for k in range(3))
    white = (b > 245) & (g > 245) & (r > 245)
    frustum_red = (r > 150) & (g < 90) & (b < 90)
    # Mostly white background, some frustum lines, some points (neither white nor frustum red).
    assert 0.5 < white.mean() < 0.995
    assert frustum_red.sum() > 100
    assert (~white & ~frustum_red).sum() > 200


def test_render_png(synthetic_model, tmp_path, caplog) -> None:
    path = tmp_path / "out" / "model.png"
    image = _render_or_skip(synthetic_model, path, caplog, width=480, height=360)
    _check_picture(image, 480, 360)


def test_render_png_falls_back_when_filament_aborts(synthetic_model, tmp_path, caplog, monkeypatch) -> None:
    # Without a Vulkan driver, Filament aborts its process (SIGABRT); the legacy renderer must take over
    # and the caller must live on.
    monkeypatch.setenv("VK_ICD_FILENAMES", str(tmp_path / "no_such_icd.json"))
    monkeypatch.setenv("VK_DRIVER_FILES", str(tmp_path / "no_such_icd.json"))
    path = tmp_path / "fallback.png"
    image = _render_or_skip(synthetic_model, path, caplog, width=320, height=240)
    _check_picture(image, 320, 240)
    assert "filament failed" in caplog.text


def test_render_png_failure_is_a_warning(synthetic_model, tmp_path, caplog, monkeypatch) -> None:
    monkeypatch.setenv("VK_ICD_FILENAMES", str(tmp_path / "no_such_icd.json"))
    monkeypatch.setenv("VK_DRIVER_FILES", str(tmp_path / "no_such_icd.json"))
    path = tmp_path / "never.png"
    with caplog.at_level(logging.WARNING):
        render_png(synthetic_model, path, width=160, height=120, backends=("filament",))
    assert not path.exists()
    assert "no PNG written" in caplog.text


@pytest.mark.slow
def test_render_worker_draws_what_a_one_shot_child_draws(synthetic_model, tmp_path, caplog) -> None:
    """The worker started early gives the same picture (and caption) as a fresh child, renders
    several pictures with one renderer, and a dead worker leaves the job to the one-shot children."""
    caption = ["scene 0 of 2: 8 of 8 photos registered", "photos: a.jpg, b.jpg"]
    one_shot = tmp_path / "one.png"
    expected = _render_or_skip(synthetic_model, one_shot, caplog, width=320, height=240)
    render_png(synthetic_model, one_shot, width=320, height=240, caption=caption)
    expected = cv2.imread(str(one_shot))
    worker = RenderWorker(320, 240)
    try:
        for i in range(2):
            path = tmp_path / f"worker{i}.png"
            render_png(synthetic_model, path, width=320, height=240, caption=caption, worker=worker)
            image = cv2.imread(str(path))
            assert image.shape == expected.shape
            assert np.mean(np.abs(image.astype(int) - expected.astype(int)) > 8) < 0.01
            assert worker.proc.poll() is None
        worker.proc.kill()
        worker.proc.wait()
        render_png(synthetic_model, tmp_path / "after.png", width=320, height=240, worker=worker)
        after = cv2.imread(str(tmp_path / "after.png"))
        assert after.shape == (240, 320, 3) and after.min() != after.max()
    finally:
        worker.close()
    # the caption is on the picture: dark text on the light band at the bottom
    band = expected[-30:]
    assert (band.min(axis=2) < 100).sum() > 200


def test_render_png_rejects_unknown_backend(synthetic_model, tmp_path) -> None:
    with pytest.raises(ValueError, match="Unknown rendering backend"):
        render_png(synthetic_model, tmp_path / "x.png", width=160, height=120, backends=("vulkan",))


def test_view_frames_cameras_and_ignores_outliers(synthetic_model) -> None:
    xyz, _ = points_and_colours(synthetic_model)
    cameras = camera_records(synthetic_model)
    view, depth = choose_view(xyz, cameras, 4 / 3)
    assert len(cameras) == 8 and depth > 0
    # The outliers at 500-2500 units do not push the eye away: it stays at the cameras' scale (~5).
    assert np.linalg.norm(view.eye - view.target) < 50
    # Every camera centre projects inside the view.
    forward = (view.target - view.eye) / np.linalg.norm(view.target - view.eye)
    right = np.cross(forward, view.up)
    tan_y = np.tan(np.radians(view.vertical_fov_deg) / 2)
    for cam in cameras:
        q = -np.asarray(cam["R"]).T @ np.asarray(cam["t"]) - view.eye
        z = q @ forward
        assert z > 0
        assert abs(q @ view.up) / z <= tan_y and abs(q @ right) / z <= tan_y * 4 / 3

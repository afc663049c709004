"""Exports: PLY round trip through open3d, offscreen PNG rendering and its fallbacks."""

from __future__ import annotations

import logging

import cv2
import numpy as np
import pycolmap
import pytest

from colmap_hartley.export.focals import STATUS_COLOURS, FocalRow, draw_focals, focal_chart
from colmap_hartley.export.ply import points_and_colours, write_ply
from colmap_hartley.export.render import draw_legend
from colmap_hartley.export.view import Framing, View, camera_records, choose_view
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


def _on_screen(view: View, xyz: np.ndarray, aspect: float) -> np.ndarray:
    """Points in the picture's coordinates: (-1, -1) to (1, 1) is the picture; NaN behind the eye."""
    forward = (view.target - view.eye) / np.linalg.norm(view.target - view.eye)
    right = np.cross(forward, view.up)
    q = xyz - view.eye
    z = q @ forward
    tan_y = np.tan(np.radians(view.vertical_fov_deg) / 2)
    out = np.stack([(q @ right) / (z * tan_y * aspect), (q @ view.up) / (z * tan_y)], axis=1)
    out[z <= 0] = np.nan
    return out


def _moved_cameras(factor: float, num: int, num_rigs: int = 10) -> pycolmap.Reconstruction:
    """A synthetic model (points on the unit sphere, cameras 5 units out looking at it) with the
    centres of its first `num` cameras moved `factor` times as far out."""
    pycolmap.set_random_seed(0)
    options = pycolmap.SyntheticDatasetOptions(num_rigs=num_rigs, num_frames_per_rig=1, num_points3D=500,
                                               camera_model_id=pycolmap.CameraModelId.PINHOLE,
                                               camera_params=[600.0, 600.0, 512.0, 384.0])
    rec = pycolmap.synthesize_dataset(options)
    for frame_id in sorted(rec.frames)[:num]:
        frame = rec.frames[frame_id]
        pose = frame.rig_from_world
        frame.rig_from_world = pycolmap.Rigid3d(pose.rotation, pose.translation * factor)  # c = -R^T t scales
    return rec


def _fill(framing: Framing, xyz: np.ndarray, aspect: float) -> float:
    """How much of the picture the points' 2-98 % extent spans, in its fuller direction (1: all of it)."""
    s = _on_screen(framing.view, xyz, aspect)
    return float(np.max(np.diff(np.nanpercentile(s, [2, 98], axis=0), axis=0)) / 2)


def test_view_frames_the_points_not_far_off_cameras() -> None:
    """Three of ten cameras 200 units out (points of radius 1): the points still fill the picture, the
    far cameras are counted, not drawn (framing every camera, the points spanned 0.5 % of it)."""
    rec = _moved_cameras(40.0, 3)
    xyz, _ = points_and_colours(rec)
    cameras = camera_records(rec)
    framing = choose_view(xyz, cameras, 4 / 3)
    assert _fill(framing, xyz, 4 / 3) > 0.3  # at least a third (view._MAX_ZOOM_OUT)
    far = [i for i, c in enumerate(cameras) if np.linalg.norm(np.asarray(c["t"])) > 100]
    assert len(far) == 3 and not set(far) & set(framing.shown)
    assert framing.hidden == len(cameras) - len(framing.shown) >= 3
    for i in framing.shown:  # what is drawn is inside the picture, in front of the eye
        centre = -np.asarray(cameras[i]["R"]).T @ np.asarray(cameras[i]["t"])
        assert np.all(np.abs(_on_screen(framing.view, centre[None], 4 / 3)) <= 1)


def test_view_shows_every_camera_near_the_points() -> None:
    rec = _moved_cameras(0.5, 10)  # every camera 2.5 units out
    xyz, _ = points_and_colours(rec)
    cameras = camera_records(rec)
    framing = choose_view(xyz, cameras, 4 / 3)
    assert framing.shown == list(range(10)) and framing.hidden == 0
    assert _fill(framing, xyz, 4 / 3) > 0.3
    for cam in cameras:
        centre = -np.asarray(cam["R"]).T @ np.asarray(cam["t"])
        assert np.all(np.abs(_on_screen(framing.view, centre[None], 4 / 3)) <= 1)


def test_view_keeps_the_reserved_bands_free() -> None:
    rec = _moved_cameras(0.5, 10)
    xyz, _ = points_and_colours(rec)
    framing = choose_view(xyz, camera_records(rec), 4 / 3, reserve=0.15)
    y = _on_screen(framing.view, xyz, 4 / 3)[:, 1]
    assert np.nanpercentile(np.abs(y), 98) <= 0.70 + 1e-6  # 1 - 2 x 0.15


def test_view_ignores_outlier_points(synthetic_model) -> None:
    xyz, _ = points_and_colours(synthetic_model)
    framing = choose_view(xyz, camera_records(synthetic_model), 4 / 3)
    assert framing.frustum_depth > 0
    # The outliers at 500-2500 units do not push the eye away: it stays at the cameras' scale (~5).
    assert np.linalg.norm(framing.view.eye - framing.view.target) < 50
    assert _fill(framing, xyz[:-5], 4 / 3) > 0.3


def test_legend_names_the_hidden_cameras_and_draws_a_scale_bar() -> None:
    view = View(eye=np.array([0.0, 0.0, 10.0]), target=np.zeros(3), up=np.array([0.0, 1.0, 0.0]),
                vertical_fov_deg=45.0, near=0.01, far=100.0)
    framing = Framing(view, 0.1, shown=[0, 1], hidden=3)
    image = draw_legend(np.full((480, 640, 3), 255, np.uint8), framing, num_points=1234)
    box = image[:90, :400]
    assert (box.min(axis=2) < 80).sum() > 300  # text and the scale bar
    red = (box[..., 0] > 150) & (box[..., 1] < 120) & (box[..., 2] < 120)
    assert red.sum() > 10  # the frustum icon
    assert np.array_equal(image[120:], np.full((360, 640, 3), 255, np.uint8))  # the rest untouched
    # The bar: 1, 2 or 5 x 10^k units, about a sixth of the width at the centre's depth.
    ppu = framing.pixels_per_unit(480)
    assert ppu == pytest.approx(240 / (np.tan(np.radians(22.5)) * 10))
    row = int(np.argmax((box[:, :150].min(axis=2) < 60).sum(axis=1)))
    length = int((box[row].min(axis=1) < 60).sum())
    assert 640 / 15 < length < 640 / 3


def _row_pixels(chart: np.ndarray, colour) -> np.ndarray:
    """(y, x) of the pixels of `colour` (BGR, within a few levels)."""
    return np.argwhere(np.all(np.abs(chart.astype(int) - np.array(colour)) <= 6, axis=2))


def test_focal_chart_bars_on_a_log_axis() -> None:
    """The 1 sigma bar is half as long as the 2 sigma line on a log axis, both centred on focal_init;
    each image's colour is its status's; an image the pairs could not tell is a ring at COLMAP's guess."""
    rows = [FocalRow("a.jpg", "ok", 1000.0, 0.2, 1200.0, focal_final=1000.0),
            FocalRow("b.jpg", "weak", 2000.0, 0.4, 1200.0),
            FocalRow("c.jpg", "unidentifiable", None, None, 1200.0, focal_final=900.0)]
    chart = focal_chart(rows)
    assert chart.shape[1] == 1100 and chart.shape[0] < 300
    green, orange, grey = (_row_pixels(chart, STATUS_COLOURS[k]) for k in ("ok", "weak", "unidentifiable"))
    green, orange, grey = (p[p[:, 1] > 250] for p in (green, orange, grey))  # the plot, not the legend
    ya, yb = int(np.median(green[:, 0])), int(np.median(orange[:, 0]))
    assert yb > ya  # one row per image, by name

    def extent(pixels, dy):
        xs = pixels[np.abs(pixels[:, 0] - (ya if pixels is green else yb)) == dy][:, 1]
        return xs.min(), xs.max()

    (thin_lo, thin_hi), (thick_lo, thick_hi) = extent(green, 0), extent(green, 2)
    assert (thin_hi - thin_lo) / (thick_hi - thick_lo) == pytest.approx(2.0, rel=0.08)
    assert (thin_hi + thin_lo) / 2 == pytest.approx((thick_hi + thick_lo) / 2, abs=3)
    # The weak image's 1 sigma bar spans twice the log range of the ok one's (sigma 0.4 against 0.2).
    b_lo, b_hi = extent(orange, 2)
    assert (b_hi - b_lo) / (thick_hi - thick_lo) == pytest.approx(2.0, rel=0.08)
    assert len(grey) > 10  # the ring of c.jpg
    black = np.argwhere(chart.max(axis=2) < 40)
    black = black[black[:, 1] > 250]
    assert len(black[black[:, 0] > yb + 5]) > 10  # c.jpg's focal after mapping
    # a.jpg's focal after mapping, equal to its focal before, sits on the bars' centre
    diamond = black[np.abs(black[:, 0] - ya) <= 1][:, 1]
    assert np.median(diamond) == pytest.approx((thin_hi + thin_lo) / 2, abs=2)


def test_focal_chart_of_many_images_stays_bounded(tmp_path) -> None:
    rows = [FocalRow(f"img{i:04d}.jpg", "ok" if i % 3 else "unidentifiable", 900.0 + i, 0.05, 1200.0, 950.0 + i)
            for i in range(1500)]
    path = draw_focals(rows, tmp_path / "focals.png")
    image = cv2.imread(str(path))
    assert image is not None and image.shape[0] <= 3200
    assert draw_focals([], tmp_path / "none.png") is None and not (tmp_path / "none.png").exists()

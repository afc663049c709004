"""The built-in demo scene: determinism, consistency of its truth with its pixels, SIFT on it."""

from __future__ import annotations

import itertools
import json

import cv2
import numpy as np
import pytest

from colmap_hartley import demo


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> demo.DemoScene:
    return demo.make_demo_scene(tmp_path_factory.mktemp("demo"), seed=0, num_images=3)


def _fundamental(cam1: demo.CameraTruth, cam2: demo.CameraTruth) -> np.ndarray:
    R = cam2.R @ cam1.R.T
    t = cam2.t - R @ cam1.t
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    return np.linalg.inv(cam2.K).T @ tx @ R @ np.linalg.inv(cam1.K)


def test_files_and_truth(scene: demo.DemoScene) -> None:
    assert scene.image_dir == scene.root / "images"
    assert sorted(p.name for p in scene.image_dir.iterdir()) == sorted(scene.cameras)
    loaded = demo.load_truth(scene.truth_path)
    assert list(loaded) == list(scene.cameras)
    raw = json.loads(scene.truth_path.read_text())["images"]
    for name, cam in scene.cameras.items():
        image = cv2.imread(str(scene.image_dir / name))
        assert image.shape == (cam.height, cam.width, 3)
        assert (cam.width, cam.height) == (640, 480)
        assert cam.principal_point == (320.0, 240.0)
        np.testing.assert_allclose(loaded[name].K, cam.K)
        np.testing.assert_allclose(loaded[name].R, cam.R)
        np.testing.assert_allclose(loaded[name].t, cam.t)
        np.testing.assert_allclose(cam.R @ cam.R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(cam.R) == pytest.approx(1.0)
        np.testing.assert_allclose(raw[name]["center"], -cam.R.T @ cam.t)
        # The scene centre is in front of every camera.
        assert (cam.R @ demo._SCENE_CENTRE + cam.t)[2] > 0
    focals = sorted(c.focal for c in scene.cameras.values())
    np.testing.assert_allclose(focals, np.linspace(0.8, 2.0, 3) * 640)


@pytest.mark.slow
def test_deterministic_for_a_seed(scene: demo.DemoScene, tmp_path) -> None:
    again = demo.make_demo_scene(tmp_path / "a", seed=0, num_images=3)
    other = demo.make_demo_scene(tmp_path / "b", seed=1, num_images=3)
    assert again.truth_path.read_text() == scene.truth_path.read_text()
    for name in scene.cameras:
        first = cv2.imread(str(scene.image_dir / name))
        np.testing.assert_array_equal(cv2.imread(str(again.image_dir / name)), first)
        assert not np.array_equal(cv2.imread(str(other.image_dir / name)), first)


def test_truth_projects_where_the_renderer_draws(scene: demo.DemoScene) -> None:
    # A black face with one smooth bright blob at a known 3D point, rendered with each true camera: the
    # blob's centroid must be the point's projection under the truth, in COLMAP's pixel convention (a
    # half-pixel slip would show as 0.5 px here).
    cols = rows = 200
    yy, xx = np.mgrid[0:rows, 0:cols] + 0.5  # texel centres at k + 0.5
    u0, v0 = 97.3, 111.8
    texture = np.exp(-((xx - u0) ** 2 + (yy - v0) ** 2) / (2 * 4.0**2))[..., None].repeat(3, axis=2)
    texture = texture.astype(np.float32)
    origin = demo._SCENE_CENTRE + np.array([-0.5, -0.6, 0.5])
    for cam in scene.cameras.values():
        # Fronto-parallel (camera x, y axes) and tilted by 45 deg.
        for axis_u, axis_v in [(cam.R[0], cam.R[1]), (np.array([1.0, 0, 0]), np.array([0, 0.7, -0.7]))]:
            image = demo.render([demo.Face(origin, axis_u, axis_v, texture)], cam).astype(float)
            # The same face without its blob: the difference is the blob alone.
            blank = demo.render([demo.Face(origin, axis_u, axis_v, 0 * texture)], cam).astype(float)
            weight = (image - blank).sum(axis=2)
            ys, xs = np.mgrid[0 : cam.height, 0 : cam.width] + 0.5
            centroid = np.array([(xs * weight).sum(), (ys * weight).sum()]) / weight.sum()
            point = origin + u0 / cols * axis_u + v0 / rows * axis_v
            np.testing.assert_allclose(centroid, cam.project(point[None])[0], atol=0.06)


def test_not_degenerate_and_degenerate_variant(scene: demo.DemoScene) -> None:
    cams = list(scene.cameras.values())
    for a, b in itertools.combinations(cams, 2):
        assert demo.principal_point_epipolar_distance(a, b) > 10.0
    # The cameras alone (no rendering needed) of the same scene without the perturbation.
    exact = demo._place_cameras(np.random.default_rng(0), 3, 640, 480, (0.8, 2.0), (0.0, 0.0))
    for a, b in itertools.combinations(exact, 2):
        # All optical axes meet at the scene centre: focal lengths from F are undefined.
        assert demo.principal_point_epipolar_distance(a, b) < 1e-6


@pytest.mark.slow
def test_sift_matches_agree_with_truth(scene: demo.DemoScene, tmp_path) -> None:
    pycolmap = pytest.importorskip("pycolmap")
    db_path = tmp_path / "database.db"
    pycolmap.extract_features(
        db_path,
        scene.image_dir,
        camera_mode=pycolmap.CameraMode.PER_IMAGE,
        extraction_options=pycolmap.FeatureExtractionOptions(num_threads=2),
        device=pycolmap.Device.cpu,
    )
    pycolmap.match_exhaustive(db_path)
    with pycolmap.Database.open(db_path) as db:
        images = {im.name: im.image_id for im in db.read_all_images()}
        keypoints = {name: db.read_keypoints(i)[:, :2] for name, i in images.items()}
        assert all(len(k) > 2000 for k in keypoints.values())
        for n1, n2 in itertools.combinations(sorted(images), 2):
            inliers = db.read_two_view_geometry(images[n1], images[n2]).inlier_matches
            # The three-image scene's widest pair (35 deg apart, focal 512 against 1280) has ~100.
            assert len(inliers) > 80
            p1 = np.c_[keypoints[n1][inliers[:, 0]], np.ones(len(inliers))]
            p2 = np.c_[keypoints[n2][inliers[:, 1]], np.ones(len(inliers))]
            lines = p1 @ _fundamental(scene.cameras[n1], scene.cameras[n2]).T
            err = np.abs(np.sum(lines * p2, axis=1)) / np.hypot(lines[:, 0], lines[:, 1])
            # Keypoints in COLMAP's convention and the truth agree to a fraction of a pixel.
            assert np.median(err) < 0.3


def test_names_sort_along_the_arc_beyond_100_views() -> None:
    # Names carry as many digits as the largest index, so that name order is arc order at any size.
    cams = demo._place_cameras(np.random.default_rng(0), 101, 64, 48, (0.8, 1.6), (0.0, 0.0))
    names = [c.name for c in cams]
    assert names[0] == "view_000.png" and names[-1] == "view_100.png"
    assert sorted(names) == names
    assert len(set(names)) == 101

"""Shared fixtures: the built-in demo scene, and the real image sets of ../shared/datasets."""

import json
import os
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
# CI clones the repository next to a copy of shared/; COLMAP_HARTLEY_DATASETS points elsewhere.
DATASETS = Path(os.environ.get("COLMAP_HARTLEY_DATASETS", REPO.parent / "shared" / "datasets"))


def dataset(name: str) -> Path:
    """The folder of a real image set, or a skip with the reason."""
    path = DATASETS / name
    if not (path / "gt.json").exists():
        pytest.skip(f"real image set {name!r} not found at {path} (set COLMAP_HARTLEY_DATASETS to "
                    "the datasets folder of the workplace's shared/ to run this test)")
    return path


def true_focals(path: Path) -> dict[str, float]:
    images = json.loads((path / "gt.json").read_text())["images"]
    return {n: v["K"][0][0] for n, v in images.items() if v is not None}


@pytest.fixture(scope="session")
def demo_scene(tmp_path_factory):
    from colmap_hartley import demo

    return demo.make_demo_scene(tmp_path_factory.mktemp("demo"), seed=0, num_images=6)


def make_scene(tmp_path: Path, *, num_images: int = 5, num_points: int = 200, seed: int = 1,
               tilt_deg: float = 4.0, noise_px: float = 0.0, focal: float | None = None,
               kind: str = "general"):
    """A synthetic COLMAP database whose keypoints are exact projections of a known scene.

    ``synthesize_dataset`` puts every camera on a sphere looking exactly at the origin (the
    degenerate configuration for focal-from-F), all with one focal. Here each camera gets its own
    focal (0.8-1.3 x 1280 px, or ``focal`` for all) and is turned by ``tilt_deg`` about its centre;
    ``kind`` "pure_rotation" moves every camera to the first one's centre, "planar" flattens the
    points onto the plane z = 0. The keypoints of triangulated points are re-projected (keypoint
    indices, matches and two-view geometries stay valid); the database cameras keep the 1280 px
    guess. Returns (database path, ground-truth reconstruction with the database's ids).
    """
    import pycolmap

    pycolmap.set_random_seed(seed)
    options = pycolmap.SyntheticDatasetOptions(
        num_rigs=num_images, num_cameras_per_rig=1, num_frames_per_rig=1, num_points3D=num_points,
        camera_model_id=pycolmap.CameraModelId.SIMPLE_RADIAL, camera_params=[1280.0, 512.0, 384.0, 0.0],
    )
    db_path = tmp_path / "scene.db"
    rng = np.random.default_rng(seed)
    with pycolmap.Database.open(str(db_path)) as db:
        truth = pycolmap.synthesize_dataset(options, db)
        for cam_id in sorted(truth.cameras):
            truth.cameras[cam_id].focal_length = focal or 1280.0 * rng.uniform(0.8, 1.3)
        first = None
        for frame_id in sorted(truth.frames):
            frame = truth.frames[frame_id]
            axis = rng.normal(size=3)
            axis *= np.deg2rad(tilt_deg) / np.linalg.norm(axis)
            turn = pycolmap.Rigid3d(pycolmap.Rotation3d(axis), np.zeros(3))
            if kind == "pure_rotation":  # every camera at the first one's place, turned a little
                first = frame.rig_from_world if first is None else first
                frame.rig_from_world = turn * first
            else:
                frame.rig_from_world = turn * frame.rig_from_world
        if kind == "planar":
            for pid in truth.points3D:
                xyz = truth.points3D[pid].xyz.copy()
                xyz[2] = 0.0
                truth.points3D[pid].xyz = xyz
        for image_id in sorted(truth.images):
            image = truth.images[image_id]
            camera = truth.cameras[image.camera_id]
            kp = db.read_keypoints(image_id)
            for j, p2 in enumerate(image.points2D):
                if p2.has_point3D():
                    xy = camera.img_from_cam(image.cam_from_world() * truth.points3D[p2.point3D_id].xyz)
                    if xy is None:  # behind the moved camera: the keypoint becomes an outlier
                        xy = rng.uniform(0, 1024, 2)
                    xy = xy + rng.normal(scale=noise_px, size=2) if noise_px else xy
                    kp[j, :2] = xy
                    p2.xy = xy
            db.update_keypoints(image_id, kp)
    (tmp_path / "images").mkdir()
    return db_path, truth


def ctrl_c_default() -> None:
    """In a child before exec: Ctrl-C as at a terminal. A suite started in the background (`cmd &` in a
    script) has SIGINT ignored, which children inherit, and Python then installs no handler for it."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_DFL)

"""The reconstruction boundary: two-view model + BA, continuing COLMAP's mappers from it."""

from __future__ import annotations

import inspect
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pycolmap
import pytest
from conftest import make_scene

from colmap_hartley.colmap import database as dbm
from colmap_hartley.colmap import mapping, two_view
from colmap_hartley.colmap.models import ModelSummary, RegisteredImage, model_summary, write_reconstruction


def two_view_input(truth: pycolmap.Reconstruction, name1: str, name2: str):
    """Exact (R, t, points3D in the camera-1 frame, idx1, idx2) of a pair from the ground truth."""
    im1, im2 = truth.find_image_with_name(name1), truth.find_image_with_name(name2)
    cam1_from_world = im1.cam_from_world()
    cam2_from_cam1 = im2.cam_from_world() * cam1_from_world.inverse()
    pts, idx1, idx2 = [], [], []
    for pid in sorted(truth.points3D):
        point = truth.points3D[pid]
        obs = {el.image_id: el.point2D_idx for el in point.track.elements}
        if im1.image_id in obs and im2.image_id in obs:
            pts.append(cam1_from_world * point.xyz)
            idx1.append(obs[im1.image_id])
            idx2.append(obs[im2.image_id])
    return (cam2_from_cam1.rotation.matrix(), cam2_from_cam1.translation,
            np.array(pts), np.array(idx1), np.array(idx2))


@pytest.fixture
def scene(tmp_path: Path):
    db_path, truth = make_scene(tmp_path)
    names = sorted(im.name for im in truth.images.values())
    return db_path, truth, names


def build_two_view(db_path: Path, *seed, refine_focal: bool = True) -> pycolmap.Reconstruction:
    """The two-view model of `seed` (the fields of `two_view.TwoViewSeed`) with the default options."""
    return two_view.build_two_view_reconstruction(db_path, two_view.TwoViewSeed(*seed), mapping.MappingOptions(),
                                                  refine_focal=refine_focal, num_threads=1, lock_timeout=30.0)


def true_focal(truth: pycolmap.Reconstruction, name: str) -> float:
    return truth.cameras[truth.find_image_with_name(name).camera_id].focal_length


def test_two_view_ba_recovers_perturbed_focals(scene) -> None:
    db_path, truth, names = scene
    n1, n2 = names[0], names[1]
    R, t, pts, idx1, idx2 = two_view_input(truth, n1, n2)
    f1, f2 = true_focal(truth, n1), true_focal(truth, n2)
    rec = build_two_view(db_path, n1, n2, 1.05 * f1, 0.95 * f2, R, t, pts, idx1, idx2)

    recs = dbm.read_images(db_path)
    im1, im2 = rec.find_image_with_name(n1), rec.find_image_with_name(n2)
    # Database ids, so that COLMAP can continue from this model.
    assert (im1.image_id, im1.camera_id) == (recs[n1].image_id, recs[n1].camera_id)
    assert (im2.image_id, im2.camera_id) == (recs[n2].image_id, recs[n2].camera_id)
    assert im1.num_points2D() == len(dbm.read_keypoints(db_path, [n1])[n1])
    assert rec.num_reg_images() == 2 and rec.num_points3D() == len(pts)
    # Camera 1 stays the world frame.
    np.testing.assert_allclose(im1.cam_from_world().matrix(), np.eye(3, 4), atol=1e-12)
    # Focal lengths back to within 0.5 % of the truth, principal points untouched.
    assert rec.cameras[im1.camera_id].focal_length == pytest.approx(f1, rel=5e-3)
    assert rec.cameras[im2.camera_id].focal_length == pytest.approx(f2, rel=5e-3)
    for im, name in ((im1, n1), (im2, n2)):
        cam = rec.cameras[im.camera_id]
        assert (cam.principal_point_x, cam.principal_point_y) == dbm.principal_point(recs[name])
    assert rec.compute_mean_reprojection_error() < 1e-3
    # The relative pose stays the true one (scale fixed by camera 2's translation).
    cam2_from_cam1 = im2.cam_from_world() * im1.cam_from_world().inverse()
    np.testing.assert_allclose(cam2_from_cam1.rotation.matrix(), R, atol=1e-4)
    np.testing.assert_allclose(cam2_from_cam1.translation, t, rtol=1e-3, atol=1e-3)


def test_two_view_without_focal_refinement_keeps_focals(scene) -> None:
    db_path, truth, names = scene
    n1, n2 = names[1], names[3]
    R, t, pts, idx1, idx2 = two_view_input(truth, n1, n2)
    f1, f2 = 1.05 * true_focal(truth, n1), 0.95 * true_focal(truth, n2)
    rec = build_two_view(db_path, n1, n2, f1, f2, R, t, pts, idx1, idx2, refine_focal=False)
    assert rec.cameras[rec.find_image_with_name(n1).camera_id].focal_length == f1
    assert rec.cameras[rec.find_image_with_name(n2).camera_id].focal_length == f2


def test_two_view_rejects_bad_input(scene) -> None:
    db_path, truth, names = scene
    R, t, pts, idx1, idx2 = two_view_input(truth, names[0], names[1])
    with pytest.raises(ValueError, match="rotation"):
        build_two_view(db_path, names[0], names[1], 1e3, 1e3, 2 * R, t, pts, idx1, idx2)
    with pytest.raises(ValueError, match="out of range"):
        build_two_view(db_path, names[0], names[1], 1e3, 1e3, R, t, pts, idx1 + 10_000, idx2)
    with pytest.raises(dbm.DatabaseError):
        build_two_view(db_path, names[0], "missing.png", 1e3, 1e3, R, t, pts, idx1, idx2)


def test_continue_incremental_registers_all_images(scene, tmp_path: Path) -> None:
    db_path, truth, names = scene
    n1, n2 = names[0], names[1]
    R, t, pts, idx1, idx2 = two_view_input(truth, n1, n2)
    rec = build_two_view(db_path, n1, n2, true_focal(truth, n1), true_focal(truth, n2), R, t, pts, idx1, idx2)
    init = write_reconstruction(rec, tmp_path / "init")
    registered: list[int] = []
    options = mapping.incremental_options(mapping.MappingOptions(min_model_size=3, abs_pose_min_num_inliers=15),
                                          num_threads=1, seed=0)
    models = mapping.continue_incremental(
        db_path, tmp_path / "images", init, tmp_path / "sparse", options,
        on_image_registered=lambda: registered.append(1), lock_timeout=30.0,
    )
    assert set(models) == {0}
    model = models[0]
    assert model.num_reg_images() == len(names)
    assert len(registered) == len(names) - 2
    assert (tmp_path / "sparse" / "0" / "images.bin").exists()
    reread = pycolmap.Reconstruction(str(tmp_path / "sparse" / "0"))
    assert reread.num_reg_images() == len(names)
    for image in model.images.values():
        assert model.cameras[image.camera_id].focal_length == pytest.approx(
            truth.cameras[image.camera_id].focal_length, rel=1e-3)
    with pytest.raises(mapping.MappingError, match="not empty"):
        mapping.continue_incremental(db_path, tmp_path / "images", init, tmp_path / "sparse", options,
                                     lock_timeout=30.0)


def test_global_mapping_from_database_focals(scene, tmp_path: Path) -> None:
    db_path, truth, names = scene
    focals = {cam_id: cam.focal_length for cam_id, cam in truth.cameras.items()}
    dbm.write_focal_lengths(db_path, focals, set_prior=True, timeout=10.0)
    models = mapping.global_mapping(db_path, tmp_path / "images", tmp_path / "global", None, num_threads=1, seed=0,
                                    lock_timeout=30.0)
    assert models
    best = max(models.values(), key=lambda r: r.num_reg_images())
    assert best.num_reg_images() == len(names)
    assert (tmp_path / "global" / "0" / "images.bin").exists()
    for image in best.images.values():
        assert best.cameras[image.camera_id].focal_length == pytest.approx(focals[image.camera_id], rel=1e-2)


def test_shared_camera_then_incremental_mapping(tmp_path: Path) -> None:
    # One physical camera (one true focal), extracted with one database camera per image.
    db_path, truth = make_scene(tmp_path, seed=3, focal=1500.0)
    names = sorted(im.name for im in truth.images.values())
    before = dbm.read_images(db_path)
    cam_id = dbm.share_camera(db_path, names, focal=1400.0, timeout=10.0)
    assert cam_id == before[names[0]].camera_id
    after = dbm.read_images(db_path)
    assert {r.camera_id for r in after.values()} == {cam_id}
    assert dbm.focal_length(after[names[0]]) == 1400.0
    with pycolmap.Database.open(str(db_path)) as db:  # pycolmap still reads a consistent database
        assert db.num_cameras() == 1 and db.num_rigs() == 1 and db.num_frames() == len(names)
        assert all(f.rig_id == db.read_all_rigs()[0].rig_id for f in db.read_all_frames())
    R, t, pts, idx1, idx2 = two_view_input(truth, names[0], names[1])
    rec = build_two_view(db_path, names[0], names[1], 1400.0, 1400.0, R, t, pts, idx1, idx2)
    assert rec.num_cameras() == 1
    assert rec.cameras[cam_id].focal_length == pytest.approx(1500.0, rel=5e-3)
    init = write_reconstruction(rec, tmp_path / "init")
    options = mapping.incremental_options(mapping.MappingOptions(min_model_size=3, abs_pose_min_num_inliers=30),
                                          num_threads=1, seed=0)
    models = mapping.continue_incremental(db_path, tmp_path / "images", init, tmp_path / "sparse", options,
                                          lock_timeout=30.0)
    assert models[0].num_reg_images() == len(names) and models[0].num_cameras() == 1
    assert models[0].cameras[cam_id].focal_length == pytest.approx(1500.0, rel=1e-3)


def test_share_camera_rolls_back_on_unknown_name(scene) -> None:
    db_path, truth, names = scene
    before = dbm.read_images(db_path)
    with pytest.raises(dbm.DatabaseError):
        dbm.share_camera(db_path, [*names, "zzz_missing.png"], timeout=10.0)
    assert dbm.read_images(db_path) == before


def test_two_view_point_filter_uses_the_options(scene) -> None:
    db_path, truth, names = scene
    seed = (names[0], names[1], *(true_focal(truth, n) for n in names[:2]), *two_view_input(truth, names[0], names[1]))
    kept = build_two_view(db_path, *seed)
    strict = two_view.build_two_view_reconstruction(
        db_path, two_view.TwoViewSeed(*seed), mapping.MappingOptions(two_view_max_point_error=1e-12),
        refine_focal=True, num_threads=1, lock_timeout=30.0)
    assert kept.num_points3D() == len(seed[6])
    assert strict.num_points3D() < kept.num_points3D()
    assert all(p.error <= 1e-12 for p in strict.points3D.values())


def test_model_summary_is_typed_and_its_totals_are_the_report_entry(scene) -> None:
    db_path, truth, names = scene
    R, t, pts, idx1, idx2 = two_view_input(truth, names[0], names[1])
    rec = build_two_view(db_path, names[0], names[1], 1400.0, 1300.0, R, t, pts, idx1, idx2)
    summary = model_summary(rec)
    assert isinstance(summary, ModelSummary)
    assert (summary.num_reg_images, summary.num_points3D) == (2, rec.num_points3D())
    assert summary.mean_reprojection_error == pytest.approx(rec.compute_mean_reprojection_error())
    assert list(summary.totals()) == ["num_reg_images", "num_points3D", "mean_reprojection_error"]
    assert summary.totals()["num_reg_images"] == 2
    assert sorted(summary.images) == names[:2]
    for name, image in summary.images.items():
        cam = rec.cameras[rec.find_image_with_name(name).camera_id]
        assert isinstance(image, RegisteredImage)
        assert image.camera_id == cam.camera_id and image.focal == cam.focal_length
        assert image.pp == (cam.principal_point_x, cam.principal_point_y) and image.k1 == cam.params[3]
    assert model_summary(pycolmap.Reconstruction()).mean_reprojection_error is None


@pytest.mark.parametrize("function", [mapping.continue_incremental, mapping.incremental_from_scratch,
                                      mapping.global_mapping, mapping.run_mapping,
                                      two_view.build_two_view_reconstruction])
def test_lock_timeout_comes_from_the_caller(function) -> None:
    """No default: the one default is `InitOptions.lock_timeout`."""
    parameter = inspect.signature(function).parameters["lock_timeout"]
    assert parameter.kind is inspect.Parameter.KEYWORD_ONLY and parameter.default is inspect.Parameter.empty


@pytest.mark.parametrize("mapper, images, expect", [
    ("auto", 199, mapping.Mapper.INCREMENTAL), ("auto", 200, mapping.Mapper.GLOBAL),
    ("incremental", 500, mapping.Mapper.INCREMENTAL), ("global", 3, mapping.Mapper.GLOBAL)])
def test_the_mapper_rule(mapper, images, expect) -> None:
    assert mapping.chosen_mapper(mapping.MappingOptions(mapper=mapping.Mapper(mapper)), images) is expect
    assert mapping.MappingOptions().mapper is mapping.Mapper.AUTO


@pytest.mark.parametrize("mapper", ["auto", "global"])
def test_auto_maps_incrementally_when_the_global_mapper_gives_no_model(mapper, tmp_path: Path, monkeypatch) -> None:
    """"auto" falls back to the incremental mapper (from our seed) when the global one gives no model;
    a global mapper the user asked for reports the failure instead."""
    calls = []

    class Model:
        cameras: dict = {}  # none bogus

        def num_reg_images(self):
            return 3

        def compute_mean_reprojection_error(self):
            return 0.5

    def global_mapping(*args, **kwargs):
        calls.append("global")
        return {}

    def continue_incremental(*args, **kwargs):
        calls.append("incremental")
        return {0: Model()}

    monkeypatch.setattr(mapping, "global_mapping", global_mapping)
    monkeypatch.setattr(mapping, "continue_incremental", continue_incremental)
    options = mapping.MappingOptions(mapper=mapping.Mapper(mapper), global_min_images=3)
    images = {f"{i}.png": SimpleNamespace(camera_id=1, has_prior_focal_length=False) for i in range(3)}
    result = mapping.run_mapping(tmp_path / "db", tmp_path, tmp_path / "out", object(), images, options,
                                 num_threads=1, seed=0, lock_timeout=1.0)
    if mapper == "auto":
        assert calls == ["global", "incremental"] and result.best is not None
    else:
        assert calls == ["global"] and result.best is None


def test_the_map_line_names_the_global_mapper() -> None:
    from colmap_hartley.stage_notes import note_map

    model = SimpleNamespace(num_reg_images=lambda: 3, num_points3D=lambda: 10)
    assert note_map(mapping.MappingResult({0: model}, [("global mapper", 3)]), 3).endswith(", COLMAP's global mapper")
    assert "global" not in note_map(mapping.MappingResult({0: model}, [("seed", 3)]), 3)


def test_an_image_whose_camera_bundle_adjustment_left_bogus_is_taken_out_of_the_model(tmp_path):
    """On a fresh draw of cropped photos COLMAP's last bundle adjustment left one camera at 49 million px
    (k1 -1e8), registered; by COLMAP's own rule (focal 0.1-10x the size, extra parameters within 1) it is
    bogus. Its image is de-registered and the model written again; a model left with one image goes."""
    from test_selection import synthetic

    good, bad = synthetic([1100.0, 1200.0, 1300.0, 1150.0], shared=False), synthetic([900.0, 1000.0], shared=False)
    good.cameras[3].focal_length = 4.9e7
    bad.cameras[2].params = [1000.0, 512.0, 384.0, -3.0]
    for i, rec in ((0, good), (1, bad)):
        write_reconstruction(rec, tmp_path / str(i))
    models = {0: good, 1: bad}
    assert mapping.drop_bogus_cameras(models, tmp_path) == ["0002.png", "0001.png"]
    assert sorted(models) == [0] and not (tmp_path / "1").exists()
    assert good.num_reg_images() == 3 and not any(good.images[i].camera_id == 3 for i in good.reg_image_ids())
    assert pycolmap.Reconstruction(tmp_path / "0").num_reg_images() == 3

"""`colmap-hartley init` end to end: the built-in rendered scene (every run) and the CLI."""

import json
import math
import shutil
import sqlite3

import numpy as np
import pycolmap
import pytest

from colmap_hartley import cli, pipeline
from colmap_hartley.calibrate.calibration_options import CalibrationOptions
from colmap_hartley.colmap import database, features
from colmap_hartley.options import load_options


def fast_options(**over):
    over = {"export": {"render": False}, **over}
    return load_options(None, over)


@pytest.fixture(scope="module")
def demo_run(demo_scene, tmp_path_factory):
    root = tmp_path_factory.mktemp("demo_run")
    db = root / "database.db"
    report = pipeline.init(db, image_path=demo_scene.image_dir, output=root / "out",
                           options=load_options(), progress=False).to_json()
    return root, db, report


def test_demo_recovers_every_focal_and_registers_every_image(demo_scene, demo_run):
    root, db, report = demo_run
    truth = {n: c.focal for n, c in demo_scene.cameras.items()}
    assert report["registered_images"] == len(truth) == 6
    for name, im in report["images"].items():
        # Before mapping the principal point is known to about 1 % of the side, which leaves some of these
        # pairs' focal lengths uncertain by 4-7 %: "weak" there, "ok" only within the claim bound.
        assert im["focal_status"] in ("ok", "weak"), (name, im)
        assert (im["focal_status"] == "ok") == (im["focal_sigma"] <= CalibrationOptions().max_claim_sigma)
        assert abs(im["focal_init"] / truth[name] - 1) < min(0.02, 2 * im["focal_sigma"]), (name, im, truth[name])
        # After mapping: within 1 %, and within 3 of the model's own sigma for it.
        assert abs(im["focal_final"] / truth[name] - 1) < 0.01, (name, im, truth[name])
        assert 0 < im["focal_final_sigma"] < 0.02  # measured 0.6-1.4 %: mostly the centre's own 1 % uncertainty
        assert abs(math.log(im["focal_final"] / truth[name])) < 3 * im["focal_final_sigma"], (name, im)
    # Six different focal lengths: the images must not have been merged into one camera.
    assert not report["camera_groups"]
    assert report["mean_reprojection_error"] < 1.0


def test_demo_outputs_open_in_pycolmap_and_open3d(demo_run):
    import open3d as o3d

    root, db, report = demo_run
    rec = pycolmap.Reconstruction(str(root / "out" / "sparse" / "0"))
    assert rec.num_reg_images() == 6
    init = pycolmap.Reconstruction(str(root / "out" / "init"))
    assert init.num_reg_images() == 2
    cloud = o3d.io.read_point_cloud(str(root / "out" / "points.ply"))
    assert len(cloud.points) == rec.num_points3D() > 100 and cloud.has_colors()
    assert (root / "out" / "points.png").stat().st_size > 10_000
    saved = json.loads((root / "out" / "report.json").read_text())
    for key in ("summary", "images", "initial_pair", "timings_s", "registered_images", "options"):
        assert key in saved
    pair = json.loads((root / "out" / "pairs.json").read_text())["pairs"][0]
    assert {"inliers", "conditioning", "status", "f1", "f2"} <= set(pair)


def test_demo_focal_lengths_written_to_the_database(demo_scene, demo_run):
    root, db, report = demo_run
    records = database.read_images(db)
    for name, rec in records.items():
        assert abs(database.focal_length(rec) / report["images"][name]["focal_init"] - 1) < 1e-6  # report: 3 decimals
        assert not rec.has_prior_focal_length
    with sqlite3.connect(db) as conn:
        assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"


def test_two_images_give_a_model(demo_scene, tmp_path):
    """COLMAP returns no model for most two-image collections; we return the two-view model."""
    names = ["view_03.png", "view_04.png"]  # a well-conditioned pair of different focal lengths
    images = tmp_path / "images"
    images.mkdir()
    for n in names:
        shutil.copy(demo_scene.image_dir / n, images / n)
    report = pipeline.init(tmp_path / "db.db", image_path=images, output=tmp_path / "out",
                           options=fast_options(), progress=False).to_json()
    assert report["registered_images"] == 2
    rec = pycolmap.Reconstruction(str(tmp_path / "out" / "sparse" / "0"))
    assert rec.num_reg_images() == 2 and rec.num_points3D() > 100
    cams = {demo_scene.cameras[n].name: demo_scene.cameras[n] for n in names}
    for n in names:
        assert abs(report["images"][n]["focal_init"] / cams[n].focal - 1) < 0.02
    # Relative rotation against the truth.
    by_name = {im.name: im for im in rec.images.values()}
    R1, R2 = (by_name[n].cam_from_world().rotation.matrix() for n in names)
    T1, T2 = (cams[n].R for n in names)
    R_est, R_true = R2 @ R1.T, T2 @ T1.T
    angle = np.degrees(np.arccos(np.clip((np.trace(R_est.T @ R_true) - 1) / 2, -1, 1)))
    assert angle < 1.0


@pytest.mark.slow
def test_rerun_on_the_same_database_is_idempotent(demo_scene, tmp_path):
    db, out = tmp_path / "db.db", tmp_path / "out"
    first = pipeline.init(db, image_path=demo_scene.image_dir, output=out, options=fast_options(),
                          progress=False).to_json()
    with sqlite3.connect(db) as conn:
        counts = [conn.execute(f"SELECT COUNT(*) FROM {t}").fetchone()[0] for t in ("cameras", "images")]
    second = pipeline.init(db, image_path=demo_scene.image_dir, output=out, options=fast_options(),
                           progress=False).to_json()
    with sqlite3.connect(db) as conn:
        again = [conn.execute(f"SELECT COUNT(*) FROM {t}").fetchone()[0] for t in ("cameras", "images")]
    assert counts == again
    for name in first["images"]:
        assert first["images"][name]["focal_init"] == second["images"][name]["focal_init"]
    assert first["registered_images"] == second["registered_images"]


@pytest.mark.slow
def test_cli_demo_runs_and_prints_a_summary(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert cli.main(["init", "--demo", "--quiet", "--no_render"]) == 0
    out = capsys.readouterr().out
    assert "model: 6 of 6 images registered" in out and "focal_init" in out
    assert (tmp_path / "hartley-demo" / "report.json").exists()


def test_cli_help_explains_the_options(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["init", "--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    for word in ("--db", "--image_path", "--output", "--config", "--mapper", "hartley-backup"):
        assert word in text


@pytest.mark.parametrize("setup, message", [
    (lambda p: [], "does not exist; pass --image_path"),
    (lambda p: (p / "project.db").write_text("not a database"), "not"),
])
def test_cli_bad_input_is_one_line_and_exit_1(tmp_path, capsys, setup, message):
    setup(tmp_path)
    code = cli.main(["init", "--db", str(tmp_path / "project.db"), "--output", str(tmp_path / "o"), "-q"])
    err = capsys.readouterr().err
    assert code == 1
    assert message in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


def test_cli_rejects_unknown_config_keys(tmp_path, capsys):
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[calibration]\nshareing = 'auto'\n")
    code = cli.main(["init", "--db", str(tmp_path / "x.db"), "--config", str(cfg), "-q"])
    assert code == 1
    assert "unknown key 'shareing'" in capsys.readouterr().err


def test_output_folder_with_other_content_is_not_overwritten(demo_run, tmp_path):
    root, db, _ = demo_run
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    with pytest.raises(pipeline.InitError, match="not empty"):
        pipeline.init(db, output=out, options=fast_options(), progress=False)
    assert (out / "notes.txt").read_text() == "keep me"


def test_presets_load_and_default_toml_is_the_defaults():
    import tomllib
    from pathlib import Path

    from colmap_hartley.options import InitOptions, as_dict

    configs = Path(__file__).resolve().parents[1] / "colmap_hartley" / "configs"
    assert as_dict(load_options(configs / "default.toml")) == as_dict(InitOptions())
    # Every key written out, none missing: the file IS the defaults.
    assert tomllib.loads((configs / "default.toml").read_text()) == as_dict(InitOptions())
    for preset in configs.glob("*.toml"):
        load_options(preset)


def test_sift_settings_follow_each_image():
    """"auto": each image by its own size (a folder may mix sizes), few images upsampled whatever
    their size; an explicit first octave is kept."""
    fo = load_options().features
    big, small = fo.upsample_max_side + 1, fo.upsample_max_side
    assert features.feature_settings(fo, num_images=2, max_side=big) == (-1, fo.few_images_max_num_features)
    assert features.feature_settings(fo, num_images=50, max_side=big) == (0, fo.max_num_features)
    assert features.feature_settings(fo, num_images=50, max_side=small) == (-1, fo.max_num_features)
    assert features.feature_settings(fo, num_images=50, max_side=None) == (-1, fo.max_num_features)
    fo.first_octave = 0
    assert features.feature_settings(fo, num_images=2, max_side=small) == (0, fo.max_num_features)


@pytest.mark.slow
def test_folder_of_two_sizes_extracts_each_as_it_needs(tmp_path, demo_scene):
    """Half the images enlarged past `upsample_max_side`: those extracted at octave 0, the rest at -1."""
    import cv2

    folder = tmp_path / "mixed"
    folder.mkdir()
    names = sorted(p.name for p in demo_scene.image_dir.iterdir())[:4]
    for i, name in enumerate(names):
        im = cv2.imread(str(demo_scene.image_dir / name))
        if i % 2:
            im = cv2.resize(im, None, fx=1400 / max(im.shape[:2]), fy=1400 / max(im.shape[:2]))
        cv2.imwrite(str(folder / name), im)
    fo = load_options().features
    result = features.extract(tmp_path / "db.db", folder, fo, num_threads=1, lock_timeout=30.0)
    assert result.settings == {(-1, fo.max_num_features): names[0::2], (0, fo.max_num_features): names[1::2]}
    assert result.extracted == names


@pytest.mark.slow
def test_calibrate_writes_focal_lengths_and_stops(demo_scene, tmp_path, capsys):
    """`calibrate`: focal lengths into the database and the report, no model (another mapper continues)."""
    db, out = tmp_path / "db.db", tmp_path / "out"
    code = cli.main(["calibrate", "--db", str(db), "--image_path", str(demo_scene.image_dir), "--output", str(out),
                     "-q"])
    assert code == 0, capsys.readouterr().err
    report = json.loads((out / "report.json").read_text())
    assert report["registered_images"] == 0 and report["models"] == {} and not (out / "sparse").exists()
    truth = {n: c.focal for n, c in demo_scene.cameras.items()}
    records = database.read_images(db)
    assert any(im["focal_status"] == "ok" for im in report["images"].values())
    for name, im in report["images"].items():
        assert im["focal_status"] in ("ok", "weak"), im  # weak: sigma above the claim bound, still written
        assert abs(im["focal_init"] / truth[name] - 1) < max(0.02, 3 * im["focal_sigma"]), im
        assert abs(database.focal_length(records[name]) / im["focal_init"] - 1) < 1e-6
    # COLMAP's own mapper continues from the calibrated database.
    models = pycolmap.incremental_mapping(str(db), str(demo_scene.image_dir), str(tmp_path / "sparse"))
    best = max(models.values(), key=lambda m: m.num_reg_images())
    assert best.num_reg_images() == 6

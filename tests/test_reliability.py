"""Bad input, the user's database, interrupts, degenerate geometry."""

import hashlib
import os
import shutil
import signal
import sqlite3
import subprocess
import sys

import cv2
import numpy as np
import pycolmap
import pytest
from conftest import REPO, ctrl_c_default, make_scene

from colmap_hartley import cli, pipeline
from colmap_hartley.colmap import database
from colmap_hartley.options import load_options


def fast_options(**over):
    return load_options(None, {"export": {"render": False}, **over})


def run_cli(*args) -> int:
    return cli.main(["init", *map(str, args), "--quiet"])


def integrity(db) -> str:
    with sqlite3.connect(db) as conn:
        return conn.execute("PRAGMA integrity_check").fetchone()[0]


def table_digest(db, table: str) -> str:
    with sqlite3.connect(db) as conn:
        rows = conn.execute(f"SELECT * FROM {table} ORDER BY 1, 2").fetchall()
    return hashlib.sha256(repr(rows).encode()).hexdigest()


def copy_images(scene, dest, names=None):
    dest.mkdir(parents=True, exist_ok=True)
    for name in names or sorted(scene.cameras):
        shutil.copy(scene.image_dir / name, dest / name)
    return dest


# ------------------------------------------------------------------------------------ bad input


def case_missing_folder(tmp_path, scene):  # (a database's missing folder is made: test_console)
    return ["--db", tmp_path / "x.db", "--image_path", tmp_path / "nowhere"], "image folder"


def case_sqlite_not_colmap(tmp_path, scene):
    db = tmp_path / "other.db"
    with sqlite3.connect(db) as conn:
        conn.execute("CREATE TABLE t (x)")
    return ["--db", db], "not a COLMAP database"


def case_old_schema(tmp_path, scene):
    db = tmp_path / "old.db"
    with sqlite3.connect(db) as conn:
        for t in ("cameras", "images", "keypoints", "descriptors", "matches", "two_view_geometries"):
            conn.execute(f"CREATE TABLE {t} (x)")
    return ["--db", db], "older schema"


def case_newer_schema(tmp_path, scene):
    db = tmp_path / "newer.db"
    pycolmap.Database.open(str(db)).close()
    with sqlite3.connect(db) as conn:
        conn.execute("PRAGMA user_version = 4030000")  # COLMAP 4.3
    return ["--db", db], "newer COLMAP"


def case_no_images(tmp_path, scene):
    db = tmp_path / "empty.db"
    pycolmap.Database.open(str(db)).close()
    return ["--db", db], "holds no images"


def case_one_image(tmp_path, scene):
    return ["--db", tmp_path / "one.db", "--image_path", copy_images(scene, tmp_path / "im", ["view_00.png"])], \
        "one image only"


def case_no_keypoints(tmp_path, scene):
    db = tmp_path / "imported.db"
    pycolmap.Database.open(str(db)).close()
    pycolmap.import_images(str(db), str(scene.image_dir))
    return ["--db", db], "no keypoints"


def case_no_verified_pairs(tmp_path, scene):
    rng = np.random.default_rng(0)
    im = tmp_path / "noise"
    im.mkdir()
    for k in range(2):  # unrelated textures: keypoints, but no geometry between them
        cv2.imwrite(str(im / f"n{k}.png"), cv2.GaussianBlur(rng.integers(0, 255, (480, 640), np.uint8), (0, 0), 1.5))
    return ["--db", tmp_path / "n.db", "--image_path", im], "no verified image pairs"


def case_nothing_readable(tmp_path, scene):
    im = tmp_path / "texts"
    im.mkdir()
    (im / "readme.txt").write_text("no pictures here")
    return ["--db", tmp_path / "t.db", "--image_path", im], "no images in"


@pytest.mark.parametrize("case", [case_missing_folder, case_sqlite_not_colmap, case_old_schema, case_newer_schema,
                                  case_no_images,
                                  case_one_image, case_no_keypoints, case_no_verified_pairs,
                                  case_nothing_readable])
@pytest.mark.slow
def test_bad_input_gets_one_line_and_exit_1(demo_scene, tmp_path, capsys, case):
    args, message = case(tmp_path, demo_scene)
    code = run_cli(*args, "--output", tmp_path / "out")
    err = capsys.readouterr().err
    assert code == 1, err
    lines = [line for line in err.strip().splitlines() if line.startswith("colmap-hartley")]
    assert len(lines) == 1 and message in lines[0], err
    assert "Traceback" not in err


def test_verbose_shows_the_traceback(tmp_path):
    db = tmp_path / "x.db"
    db.write_text("not a database")
    with pytest.raises(database.DatabaseError):
        cli.main(["init", "--db", str(db), "--verbose"])


@pytest.mark.slow
def test_corrupt_images_are_skipped_with_a_warning(demo_scene, tmp_path, caplog):
    images = copy_images(demo_scene, tmp_path / "images")
    (images / "garbage.jpg").write_bytes(os.urandom(5000))
    ok, jpeg = cv2.imencode(".jpg", cv2.imread(str(images / "view_00.png")))
    (images / "cut.jpg").write_bytes(jpeg.tobytes()[: len(jpeg) // 2])
    report = pipeline.init(tmp_path / "db.db", image_path=images, output=tmp_path / "out",
                           options=fast_options(), progress=False).to_json()
    assert report["registered_images"] == 6
    assert "cut.jpg" in caplog.text and "garbage.jpg" in caplog.text
    assert report["summary"]["skipped"] == {
        "cut.jpg": "truncated: a JPEG without its end-of-image marker (cut off)",
        "garbage.jpg": "not an image: no JPEG, PNG, TIFF, BMP, PNM or WebP header"}


# --------------------------------------------------------------------------------- the database


@pytest.mark.slow
def test_backup_before_writing_and_only_cameras_change(demo_scene, tmp_path):
    db = tmp_path / "db.db"
    pipeline.init(db, image_path=demo_scene.image_dir, output=tmp_path / "a", options=fast_options(),
                  progress=False).to_json()
    before = {t: table_digest(db, t) for t in ("keypoints", "descriptors", "matches", "two_view_geometries")}
    cams_before = table_digest(db, "cameras")
    report = pipeline.init(db, output=tmp_path / "b", options=fast_options(), progress=False).to_json()
    backup = tmp_path / "db.db.hartley-backup"
    assert report["backup"] == str(backup) and backup.exists() and integrity(backup) == "ok"
    for t, digest in before.items():
        assert table_digest(db, t) == digest, f"{t} was modified"
    assert table_digest(db, "cameras") == cams_before  # a rerun writes the same values


@pytest.mark.slow
def test_user_prior_focal_is_respected(demo_scene, tmp_path):
    db = tmp_path / "db.db"
    pipeline.init(db, image_path=demo_scene.image_dir, output=tmp_path / "a", options=fast_options(),
                  progress=False).to_json()
    rec = database.read_images(db)["view_02.png"]
    params = np.array(rec.params)
    params[0] = 700.0  # the user's own value, flagged as a prior
    with sqlite3.connect(db) as conn:
        conn.execute("UPDATE cameras SET params = ?, prior_focal_length = 1 WHERE camera_id = ?",
                     (params.astype(np.float64).tobytes(), rec.camera_id))
    report = pipeline.init(db, output=tmp_path / "b", options=fast_options(), progress=False).to_json()
    assert report["images"]["view_02.png"]["focal_status"] == "prior"
    assert database.focal_length(database.read_images(db)["view_02.png"]) == 700.0


@pytest.mark.slow
@pytest.mark.parametrize("sig, stage", [(signal.SIGINT, "extract"), (signal.SIGTERM, "match"),
                                        (signal.SIGINT, "calibrate"), (signal.SIGKILL, "write"),
                                        (signal.SIGINT, "map")])
def test_interrupt_leaves_the_database_sound(demo_scene, tmp_path, sig, stage):
    """The run is stopped where a stage starts (pipeline's test hook), never after a guessed delay."""
    db, images = tmp_path / "db.db", copy_images(demo_scene, tmp_path / "images")
    cmd = [sys.executable, "-m", "colmap_hartley.cli", "init", "--db", str(db), "--image_path", str(images),
           "--output", str(tmp_path / "out"), "--quiet", "--no_render"]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(cmd, env={**env, pipeline.PAUSE_AT_ENV: stage}, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=ctrl_c_default)
    try:
        for line in proc.stderr:
            if line.startswith(f"colmap-hartley: paused at stage {stage}"):
                break
        else:
            raise AssertionError(f"the run never reached stage {stage} (exit {proc.wait()})")
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=120)
    except BaseException:
        proc.kill()
        raise
    assert proc.returncode == (-signal.SIGKILL if sig == signal.SIGKILL else 130), err[-2000:]
    if db.exists():
        assert integrity(db) == "ok"
    # The run can be resumed to completion.
    again = subprocess.run(cmd, env=env, capture_output=True, timeout=300)
    assert again.returncode == 0, again.stderr.decode()[-2000:]
    assert integrity(db) == "ok"


# ---------------------------------------------------------------------------- degenerate geometry


@pytest.mark.parametrize("kind, tilt", [("general", 0.0), ("pure_rotation", 4.0), ("planar", 4.0)])
def test_degenerate_geometry_completes_and_claims_no_focal(tmp_path, kind, tilt):
    """Axes meeting (tilt 0: every camera looks at the origin), pure rotation, a plane."""
    db, _ = make_scene(tmp_path, kind=kind, tilt_deg=tilt, noise_px=0.5, num_images=6)
    result = pipeline.init(db, output=tmp_path / "out", options=fast_options(), progress=False)
    report, pairs = result.to_json(), result.pairs_json()["pairs"]
    assert report["registered_images"] >= 2
    assert pairs and all(p["status"] != "ok" for p in pairs)
    assert any(p["status"] in ("degenerate", "planar", "ill_conditioned") for p in pairs)
    for im in report["images"].values():
        assert im["focal_init"] is None and im["focal_status"] == "unidentifiable"
    assert integrity(db) == "ok"


@pytest.mark.slow
def test_cli_no_focal_is_a_warning_or_with_require_focal_exit_2(tmp_path, capsys):
    db, _ = make_scene(tmp_path, kind="planar", noise_px=0.5, num_images=6)
    code = run_cli("--db", db, "--output", tmp_path / "out", "--no_render")
    assert code == 0  # a model was written
    assert "no focal length could be recovered" in capsys.readouterr().err
    code = run_cli("--db", db, "--output", tmp_path / "out", "--no_render", "--require_focal")
    assert code == 2
    assert "no focal length could be recovered" in capsys.readouterr().err


def test_general_synthetic_scene_recovers_focal_lengths(tmp_path):
    db, truth = make_scene(tmp_path, noise_px=0.5, num_images=6)
    report = pipeline.init(db, output=tmp_path / "out", options=fast_options(), progress=False).to_json()
    true = {im.name: truth.cameras[im.camera_id].focal_length for im in truth.images.values()}
    errs = [abs(im["focal_init"] / true[n] - 1) for n, im in report["images"].items()]
    assert report["registered_images"] == 6 and max(errs) < 0.03

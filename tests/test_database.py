"""The COLMAP database boundary: checks, backup, readers keyed by name, the focal writer."""

from __future__ import annotations

import inspect
import sqlite3
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from colmap_hartley.colmap import database as dbm
from colmap_hartley.colmap.database import DatabaseError, backup, errors, integrity, locks, read, records, schema
from colmap_hartley.colmap.database import write as dbw


def _synthetic_db(path: Path, *, num_images: int = 4, num_points: int = 60, seed: int = 0,
                  prior: bool = False) -> pycolmap.Reconstruction:
    """A small database with one camera per image (synthesize_dataset, fixed seed)."""
    pycolmap.set_random_seed(seed)
    options = pycolmap.SyntheticDatasetOptions(
        num_rigs=num_images, num_cameras_per_rig=1, num_frames_per_rig=1,
        num_points3D=num_points, camera_has_prior_focal_length=prior,
    )
    with pycolmap.Database.open(str(path)) as db:
        rec = pycolmap.synthesize_dataset(options, db)
    return rec


@pytest.fixture
def syn_db(tmp_path: Path) -> Path:
    path = tmp_path / "project.db"
    _synthetic_db(path)
    return path


def _dump(path: Path) -> list:
    conn = sqlite3.connect(path)
    try:
        return conn.execute("SELECT camera_id, model, width, height, params, prior_focal_length "
                            "FROM cameras ORDER BY camera_id").fetchall()
    finally:
        conn.close()


def _integrity(path: Path) -> str:
    conn = sqlite3.connect(path)
    try:
        return conn.execute("PRAGMA integrity_check").fetchone()[0]
    finally:
        conn.close()


# ---------------------------------------------------------------------------- check_database


def test_check_accepts_pycolmap_databases(tmp_path: Path, syn_db: Path) -> None:
    dbm.check_database(syn_db, timeout=10.0)
    empty = tmp_path / "empty.db"
    pycolmap.Database.open(str(empty)).close()
    dbm.check_database(empty, timeout=10.0)


def test_check_rejects_missing_path_without_creating_it(tmp_path: Path) -> None:
    missing = tmp_path / "nope.db"
    with pytest.raises(DatabaseError, match="not found"):
        dbm.check_database(missing, timeout=10.0)
    assert not missing.exists()


def test_check_rejects_text_file(tmp_path: Path) -> None:
    text = tmp_path / "db.db"
    text.write_text("this is not a database\n")
    with pytest.raises(DatabaseError, match="not an SQLite file"):
        dbm.check_database(text, timeout=10.0)
    assert text.read_text() == "this is not a database\n"


def test_check_rejects_zero_byte_and_empty_sqlite(tmp_path: Path) -> None:
    zero = tmp_path / "zero.db"
    zero.touch()
    with pytest.raises(DatabaseError, match="empty"):
        dbm.check_database(zero, timeout=10.0)
    empty_sqlite = tmp_path / "empty_sqlite.db"
    conn = sqlite3.connect(empty_sqlite)
    conn.execute("CREATE TABLE something (x INTEGER)")
    conn.commit()
    conn.close()
    before = empty_sqlite.read_bytes()
    with pytest.raises(DatabaseError, match="not a COLMAP database"):
        dbm.check_database(empty_sqlite, timeout=10.0)
    assert empty_sqlite.read_bytes() == before  # not "repaired" by creating COLMAP's tables


def test_check_rejects_directory(tmp_path: Path) -> None:
    with pytest.raises(DatabaseError, match="not a file"):
        dbm.check_database(tmp_path, timeout=10.0)


def test_check_rejects_old_schema(tmp_path: Path, syn_db: Path) -> None:
    old = tmp_path / "old.db"
    src, dst = sqlite3.connect(syn_db), sqlite3.connect(old)
    src.backup(dst)
    src.close()
    dst.execute("DROP TABLE frame_data")
    dst.execute("DROP TABLE frames")
    dst.commit()
    dst.close()
    with pytest.raises(DatabaseError, match="older schema"):
        dbm.check_database(old, timeout=10.0)
    backup = dbm.upgrade_database(old)  # pycolmap migrates it in place
    dbm.check_database(old, timeout=10.0)
    assert backup.exists()


def test_check_rejects_missing_column(tmp_path: Path, syn_db: Path) -> None:
    bad = tmp_path / "bad.db"
    conn = sqlite3.connect(bad)
    for (sql,) in sqlite3.connect(syn_db).execute("SELECT sql FROM sqlite_master WHERE type='table' "
                                                  "AND name NOT LIKE 'sqlite_%'"):
        conn.execute(sql)
    conn.execute("ALTER TABLE descriptors DROP COLUMN type")
    conn.commit()
    conn.close()
    with pytest.raises(DatabaseError, match="lacks column"):
        dbm.check_database(bad, timeout=10.0)


# ---------------------------------------------------------------------------- backup


def test_backup_keeps_the_first_copy(syn_db: Path) -> None:
    original = _dump(syn_db)
    backup = dbm.backup_database(syn_db)
    assert backup == syn_db.with_name("project.db.hartley-backup")
    dbm.check_database(backup, timeout=10.0)
    assert _dump(backup) == original
    cam_id = original[0][0]
    dbm.write_focal_lengths(syn_db, {cam_id: 999.0}, set_prior=True, timeout=10.0)
    again = dbm.backup_database(syn_db)
    assert again == backup
    assert _dump(backup) == original  # never overwritten with the modified database


# ---------------------------------------------------------------------------- readers


def test_read_images_keyed_by_name(syn_db: Path) -> None:
    recs = dbm.read_images(syn_db)
    with pycolmap.Database.open(str(syn_db)) as db:
        images = db.read_all_images()
        cameras = {c.camera_id: c for c in db.read_all_cameras()}
    assert set(recs) == {im.name for im in images}
    for im in images:
        r = recs[im.name]
        cam = cameras[im.camera_id]
        assert (r.image_id, r.camera_id, r.width, r.height) == (im.image_id, im.camera_id, cam.width, cam.height)
        assert r.model == cam.model.name
        np.testing.assert_array_equal(r.params, cam.params)
        assert r.has_prior_focal_length is False
        assert dbm.focal_length(r) == cam.focal_length
        assert dbm.principal_point(r) == (cam.principal_point_x, cam.principal_point_y)


def test_read_keypoints_matches_pycolmap(syn_db: Path) -> None:
    recs = dbm.read_images(syn_db)
    names = sorted(recs)[:2]
    kps = dbm.read_keypoints(syn_db, names)
    with pycolmap.Database.open(str(syn_db)) as db:
        for name in names:
            ref = db.read_keypoints(recs[name].image_id)[:, :2].astype(np.float64)
            assert kps[name].dtype == np.float64 and kps[name].shape == ref.shape
            np.testing.assert_array_equal(kps[name], ref)
    with pytest.raises(DatabaseError):
        dbm.read_keypoints(syn_db, ["no_such_image.png"])


def test_read_verified_pairs(syn_db: Path) -> None:
    recs = dbm.read_images(syn_db)
    pairs = dbm.read_verified_pairs(syn_db, min_inliers=10)
    n = len(recs)
    assert len(pairs) == n * (n - 1) // 2
    kps = dbm.read_keypoints(syn_db, recs)
    with pycolmap.Database.open(str(syn_db)) as db:
        for pm in pairs:
            assert pm.name1 < pm.name2
            assert pm.verified_config == dbm.TwoViewConfig.UNCALIBRATED
            assert pm.matches.shape == (pm.num_inliers, 2)
            ref = db.read_two_view_geometry(recs[pm.name1].image_id, recs[pm.name2].image_id)
            np.testing.assert_array_equal(pm.matches, ref.inlier_matches)
            assert pm.matches[:, 0].max() < len(kps[pm.name1])
            assert pm.matches[:, 1].max() < len(kps[pm.name2])
    assert dbm.read_verified_pairs(syn_db, min_inliers=10_000) == []


def test_read_pairs_falls_back_to_raw_matches(syn_db: Path) -> None:
    conn = sqlite3.connect(syn_db)
    conn.execute("DELETE FROM two_view_geometries")
    conn.commit()
    conn.close()
    pairs = dbm.read_verified_pairs(syn_db, min_inliers=1)
    assert pairs and all(p.verified_config == dbm.TwoViewConfig.UNDEFINED for p in pairs)
    recs = dbm.read_images(syn_db)
    with pycolmap.Database.open(str(syn_db)) as db:
        p = pairs[0]
        theirs = db.read_matches(recs[p.name1].image_id, recs[p.name2].image_id)
        # Same matches; ours are sorted (RANSAC must not depend on the storage order).
        np.testing.assert_array_equal(p.matches, theirs[np.lexsort((theirs[:, 1], theirs[:, 0]))])


def test_pair_id_round_trip() -> None:
    for a, b in [(1, 2), (7, 3), (1, 2147483646)]:
        pid = dbm.image_pair_to_pair_id(a, b)
        assert pid == pycolmap.image_pair_to_pair_id(min(a, b), max(a, b))
        assert dbm.pair_id_to_image_pair(pid) == (min(a, b), max(a, b))


@pytest.mark.parametrize(
    ("model", "params", "f", "pp"),
    [
        ("SIMPLE_PINHOLE", (100.0, 10.0, 20.0), 100.0, (10.0, 20.0)),
        ("PINHOLE", (100.0, 110.0, 10.0, 20.0), 105.0, (10.0, 20.0)),
        ("SIMPLE_RADIAL", (100.0, 10.0, 20.0, 0.1), 100.0, (10.0, 20.0)),
        ("RADIAL", (100.0, 10.0, 20.0, 0.1, 0.2), 100.0, (10.0, 20.0)),
        ("OPENCV", (100.0, 100.0, 10.0, 20.0, 0, 0, 0, 0), 100.0, (10.0, 20.0)),
    ],
)
def test_camera_model_helpers(model: str, params: tuple, f: float, pp: tuple) -> None:
    r = dbm.ImageRecord("a.jpg", 1, 1, 40, 30, model, tuple(float(x) for x in params), False)
    assert dbm.focal_length(r) == pytest.approx(f)
    assert dbm.principal_point(r) == pp


# ---------------------------------------------------------------------------- writer


def test_write_focal_lengths_round_trip(syn_db: Path) -> None:
    recs = dbm.read_images(syn_db)
    cams = sorted({r.camera_id for r in recs.values()})
    focals = {c: 1000.0 + 10 * c for c in cams[:2]}
    assert dbm.write_focal_lengths(syn_db, focals, set_prior=False, timeout=10.0) == []
    after = {r.camera_id: r for r in dbm.read_images(syn_db).values()}
    for c in cams:
        before = next(r for r in recs.values() if r.camera_id == c)
        if c in focals:
            assert dbm.focal_length(after[c]) == focals[c]
            assert dbm.principal_point(after[c]) == dbm.principal_point(before)
            assert after[c].params[3:] == before.params[3:]  # distortion kept
            assert after[c].has_prior_focal_length is False
        else:
            assert after[c] == before
    dbm.write_focal_lengths(syn_db, {cams[0]: 1234.5}, set_prior=True, timeout=10.0)
    with pycolmap.Database.open(str(syn_db)) as db:  # pycolmap reads what we wrote
        cam = db.read_camera(cams[0])
    assert cam.focal_length == 1234.5 and cam.has_prior_focal_length
    assert _integrity(syn_db) == "ok"


def test_write_pinhole_sets_fx_and_fy(syn_db: Path) -> None:
    cam_id = next(iter(dbm.read_images(syn_db).values())).camera_id
    conn = sqlite3.connect(syn_db)
    params = np.array([800.0, 820.0, 512.0, 384.0], dtype="<f8").tobytes()
    conn.execute("UPDATE cameras SET model = 1, params = ? WHERE camera_id = ?", (params, cam_id))
    conn.commit()
    conn.close()
    dbm.write_focal_lengths(syn_db, {cam_id: 900.0}, set_prior=False, timeout=10.0)
    r = next(r for r in dbm.read_images(syn_db).values() if r.camera_id == cam_id)
    assert r.model == "PINHOLE" and r.params == (900.0, 900.0, 512.0, 384.0)


def test_write_respects_user_priors(tmp_path: Path) -> None:
    path = tmp_path / "prior.db"
    _synthetic_db(path, prior=True)
    before = _dump(path)
    cams = [row[0] for row in before]
    assert dbm.write_focal_lengths(path, {c: 777.0 for c in cams}, set_prior=True, timeout=10.0) == cams
    assert _dump(path) == before
    assert dbm.write_focal_lengths(path, {cams[0]: 777.0}, set_prior=True, overwrite_priors=True, timeout=10.0) == []
    assert dbm.focal_length(next(r for r in dbm.read_images(path).values() if r.camera_id == cams[0])) == 777.0


def test_write_rejects_bad_focal(syn_db: Path) -> None:
    before = _dump(syn_db)
    cam = before[0][0]
    for bad in (0.0, -5.0, float("nan"), float("inf")):
        with pytest.raises(ValueError):
            dbm.write_focal_lengths(syn_db, {cam: bad}, set_prior=False, timeout=10.0)
    assert _dump(syn_db) == before


def test_write_rolls_back_on_unknown_camera(syn_db: Path) -> None:
    before = _dump(syn_db)
    cams = [row[0] for row in before]
    # The unknown id sorts last, so the known cameras were already updated when it fails.
    with pytest.raises(DatabaseError, match="not in database"):
        dbm.write_focal_lengths(syn_db, {**{c: 555.0 for c in cams}, 10_000: 555.0}, set_prior=True, timeout=10.0)
    assert _dump(syn_db) == before
    assert _integrity(syn_db) == "ok"


@pytest.mark.parametrize("exc", [KeyboardInterrupt, RuntimeError])
def test_write_rolls_back_on_interrupt_mid_write(syn_db: Path, monkeypatch: pytest.MonkeyPatch,
                                                 exc: type[BaseException]) -> None:
    before = _dump(syn_db)
    cams = [row[0] for row in before]
    real = dbw._encode_params
    calls = {"n": 0}

    def flaky(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:  # two cameras already UPDATEd inside the transaction
            raise exc()
        return real(*args, **kwargs)

    monkeypatch.setattr(dbw, "_encode_params", flaky)
    with pytest.raises(exc):
        dbm.write_focal_lengths(syn_db, {c: 555.0 for c in cams}, set_prior=True, timeout=10.0)
    assert calls["n"] == 3
    assert _dump(syn_db) == before
    assert _integrity(syn_db) == "ok"
    monkeypatch.setattr(dbw, "_encode_params", real)
    dbm.write_focal_lengths(syn_db, {cams[0]: 555.0}, set_prior=True, timeout=10.0)  # not left locked


def test_write_waits_for_and_reports_a_locked_database(syn_db: Path) -> None:
    other = sqlite3.connect(syn_db, isolation_level=None)
    other.execute("BEGIN IMMEDIATE")
    try:
        with pytest.raises(DatabaseError, match=r"is locked by another program \(waited 0.2 s\)"):
            dbm.write_focal_lengths(syn_db, {1: 555.0}, set_prior=False, timeout=0.2)
    finally:
        other.execute("ROLLBACK")
        other.close()


def test_pycolmap_transaction_commits_on_exception(syn_db: Path) -> None:
    """Why write_focal_lengths does not use pycolmap.DatabaseTransaction: it has no rollback."""
    with pycolmap.Database.open(str(syn_db)) as db:
        cam = db.read_all_cameras()[0]
        with pytest.raises(RuntimeError):
            with pycolmap.DatabaseTransaction(db):
                cam.focal_length = 4321.0
                db.update_camera(cam)
                raise RuntimeError("boom")
    changed = {r.camera_id: r for r in dbm.read_images(syn_db).values()}[cam.camera_id]
    assert dbm.focal_length(changed) == 4321.0


def test_split_camera_undoes_share_camera(tmp_path: Path) -> None:
    path = tmp_path / "s.db"
    _synthetic_db(path)
    before = dbm.read_images(path)
    names = sorted(before)
    target = dbm.share_camera(path, names, timeout=10.0)
    ids = dbm.split_camera(path, names, timeout=10.0)
    assert ids[names[0]] == target and len(set(ids.values())) == len(names)
    after = dbm.read_images(path)
    for n in names:
        assert after[n].camera_id == ids[n]
        assert (after[n].model, after[n].width, after[n].height, after[n].params) == \
            (after[names[0]].model, after[names[0]].width, after[names[0]].height, after[names[0]].params)
    with pycolmap.Database.open(str(path)) as db:  # pycolmap reads a consistent database: one rig per camera
        assert db.num_cameras() == len(names) == db.num_rigs()
        for im in db.read_all_images():
            frame = db.read_frame(im.frame_id)
            assert db.read_rig(frame.rig_id).ref_sensor_id.id == im.camera_id
    assert _integrity(path) == "ok"
    with pytest.raises(DatabaseError, match="do not share"):
        dbm.split_camera(path, names, timeout=10.0)


@pytest.mark.parametrize("function", [dbm.check_database, dbm.write_focal_lengths, dbm.share_camera,
                                      dbm.split_camera, dbm.write_calibration])
def test_timeout_comes_from_the_caller(function) -> None:
    """No default: the one default is `InitOptions.lock_timeout`."""
    parameter = inspect.signature(function).parameters["timeout"]
    assert parameter.kind is inspect.Parameter.KEYWORD_ONLY and parameter.default is inspect.Parameter.empty


def test_the_package_exports_the_public_names_of_its_modules() -> None:
    for module in (backup, errors, integrity, locks, read, records, schema, dbw):
        for name in module.__all__:
            assert getattr(dbm, name) is getattr(module, name), (module.__name__, name)
            assert name in dbm.__all__
    assert sorted(dbm.__all__) == sorted(set(dbm.__all__))


def test_a_sound_database_passes_the_integrity_checks_and_a_bad_camera_does_not(syn_db: Path) -> None:
    assert dbm.check_integrity(syn_db) == []
    dbm.require_intact(syn_db)
    conn = sqlite3.connect(syn_db, isolation_level=None)
    try:
        conn.execute("UPDATE cameras SET params = ? WHERE camera_id = (SELECT MIN(camera_id) FROM cameras)",
                     (b"\0" * 12,))
    finally:
        conn.close()
    problems = dbm.check_integrity(syn_db)
    assert len(problems) == 1 and "12 bytes of parameters where its model has" in problems[0]
    with pytest.raises(dbm.DatabaseDamaged, match="is damaged"):
        dbm.require_intact(syn_db)

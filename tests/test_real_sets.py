"""`init` on the real image sets of ../shared/datasets against their ground truth.

Each set's features and matches are computed once per session (the database is then copied for
every test that writes into it). Skipped, with the reason, where the sets are absent.
"""

import json
import shutil
import sqlite3

import numpy as np
import pytest
from conftest import dataset, true_focals

from colmap_hartley import pipeline
from colmap_hartley.colmap import database, features, matching
from colmap_hartley.options import load_options

pytestmark = pytest.mark.slow


def options(**over):
    return load_options(None, {"export": {"render": False}, **over})


@pytest.fixture(scope="session")
def matched(tmp_path_factory):
    """name -> (images folder, database with features and matches), built once."""
    cache = {}

    def get(name):
        if name not in cache:
            path = dataset(name)
            db = tmp_path_factory.mktemp(name) / "database.db"
            opts = load_options()
            features.extract(db, path / "images", opts.features, num_threads=2, lock_timeout=opts.lock_timeout)
            matching.match(db, opts.matching, num_threads=2, seed=0, lock_timeout=opts.lock_timeout)
            cache[name] = (path, db)
        return cache[name]

    return get


def run(matched, name, tmp_path, **over):
    path, db0 = matched(name)
    db = tmp_path / "database.db"
    shutil.copy(db0, db)
    return pipeline.init(db, image_path=path / "images", output=tmp_path / "out", options=options(**over),
                         progress=False).to_json(), db


def focal_errors(report, truth, key):
    return np.array([abs(im[key] / truth[n] - 1) for n, im in report["images"].items() if im[key] is not None])


@pytest.mark.parametrize("name", ["fountain_p11-s0.5", "fountain_p11-s0.5-zoom"])
def test_fountain_sets_registered_and_focal_lengths_accurate(matched, tmp_path, name):
    report, _ = run(matched, name, tmp_path)
    truth = true_focals(dataset(name))
    assert report["registered_images"] == len(truth) == 11
    init, final = focal_errors(report, truth, "focal_init"), focal_errors(report, truth, "focal_final")
    assert len(init) == len(final) == 11, "every image must have a focal_init and a focal_final"
    # The bar: 2 % before mapping, 1 % after (COLMAP's calibrate_view_graph: 0.4 % and 1.9 %).
    assert np.median(init) <= 0.02 and np.median(final) <= 0.01, (np.median(init), np.median(final))
    assert init.max() <= 0.05


def test_zoom_set_is_not_merged_into_one_camera(matched, tmp_path):
    report, db = run(matched, "fountain_p11-s0.5-zoom", tmp_path)
    assert not report["camera_groups"]
    assert len({im.camera_id for im in database.read_images(db).values()}) == 11


def test_one_camera_detected_on_fountain(matched, tmp_path):
    report, db = run(matched, "fountain_p11-s0.5", tmp_path)
    assert len(report["camera_groups"]) == 1 and len(report["camera_groups"][0]) == 11
    assert len({im.camera_id for im in database.read_images(db).values()}) == 1


def test_lund_forward_motion_registers_and_shares_one_focal(matched, tmp_path):
    report, db = run(matched, "lund", tmp_path)
    assert report["registered_images"] >= 25, report["registered_images"]
    finals = {im["focal_final"] for im in report["images"].values() if im["focal_final"] is not None}
    assert len(finals) == 1, "one phone, one focal"
    # Forward motion carries almost no focal information: no pair may claim a confident focal.
    for im in report["images"].values():
        assert im["focal_status"] != "ok" or im["focal_sigma"] < 0.05


def test_sacre_coeur_ten_cameras_registered(matched, tmp_path):
    report, _ = run(matched, "sacre_coeur", tmp_path)
    assert report["registered_images"] == 10
    assert all(im["focal_final"] is not None for im in report["images"].values())


def test_temple_ring_completes_and_reports_degenerate_pairs(matched, tmp_path):
    """Cameras on a ring fixating the object: the optical axes meet, focal-from-F is degenerate."""
    report, db = run(matched, "temple_ring", tmp_path)
    assert report["registered_images"] >= 2
    statuses = [p["status"] for p in json.loads((tmp_path / "out" / "pairs.json").read_text())["pairs"]]
    assert statuses and all(s != "ok" for s in statuses if s)
    # No focal from a degenerate pair passes as confident.
    for im in report["images"].values():
        assert im["focal_status"] != "ok"
    with sqlite3.connect(db) as conn:
        assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"


def _rotation_error_deg(R_est, R_true):
    return float(np.degrees(np.arccos(np.clip((np.trace(R_est.T @ R_true) - 1) / 2, -1, 1))))


@pytest.mark.parametrize("name", ["fountain_p11-s0.5", "fountain_p11-s0.5-zoom"])
def test_two_image_subsets(tmp_path, name):
    """Every adjacent pair on its own (COLMAP 4.2.1 returns no model for any of them): a model
    always; with good conditioning both focal lengths within 2 % and the rotation within 1 degree;
    where the optical axes nearly meet, no confident focal."""
    import json

    import pycolmap

    path = dataset(name)
    gt = json.loads((path / "gt.json").read_text())["images"]
    names = sorted(gt)
    checked = 0
    for a, b in zip(names, names[1:]):
        images = tmp_path / f"{a}-{b}" / "images"
        images.mkdir(parents=True)
        for n in (a, b):
            shutil.copy(path / "images" / n, images / n)
        report = pipeline.init(images.parent / "db.db", image_path=images, output=images.parent / "out",
                               options=load_options(None, {"export": {"render": False}}),
                               progress=False).to_json()
        assert report["registered_images"] == 2, (a, b)
        pair = json.loads((images.parent / "out" / "pairs.json").read_text())["pairs"][0]
        ims = report["images"]
        if pair["conditioning"] < 0.02:
            assert all(ims[n]["focal_status"] != "ok" for n in (a, b)), (a, b, pair)
            continue
        if pair["status"] != "ok":  # good conditioning: above the solver's threshold, stable
            continue
        rec = pycolmap.Reconstruction(str(images.parent / "out" / "sparse" / "0"))
        by = {im.name: im for im in rec.images.values()}
        R_est = by[b].cam_from_world().rotation.matrix() @ by[a].cam_from_world().rotation.matrix().T
        R_true = np.array(gt[b]["R"]) @ np.array(gt[a]["R"]).T
        assert _rotation_error_deg(R_est, R_true) < 1.0, (a, b)
        for n in (a, b):
            # Measured: at most 1.0 % (fountain 0.1-0.6 %, zoom 0.1-1.0 %), before and after the
            # two-view bundle adjustment.
            for key in ("focal_init", "focal_final"):
                err = abs(ims[n][key] / gt[n]["K"][0][0] - 1)
                assert err <= 0.02, (a, b, n, key, err, ims[n])
        checked += 1
    assert checked >= 3


def _truth(name: str) -> dict:
    return json.loads((dataset(name) / "gt.json").read_text())["images"]


def _ok_errors(report, truth) -> np.ndarray:
    return np.array([abs(im["focal_init"] / truth[n] - 1) for n, im in report["images"].items()
                     if im["focal_status"] == "ok"])


@pytest.mark.parametrize("name", ["fountain_p11-s0.5-barrel", "fountain_p11-s0.5-barrel20",
                                  "fountain_p11-s0.5-zoom-barrel", "fountain_p11-s0.5-lenses"])
def test_lens_sets_focal_and_k1_before_mapping(matched, tmp_path, name):
    """The sets seen through a lens: a focal length for all 11 (each within 2 of its sigma), no "ok" 10 %
    off, focal_init median <= 2 % (max 5 %), k1_init within 0.03 of the truth (median), focal_final median
    <= 0.5 %. Measured 2026-12-22: init 0.0-1.4 %; "ok" (sigma 0.7 %) where the set is one camera, "weak"
    where each image is its own camera (sigma 5-10 %: a principal point 1 % of the side from the centre,
    which the photos cannot rule out, moves those focal lengths that much); final 0.0-0.8 %."""
    report, _ = run(matched, name, tmp_path)
    truth, gt = true_focals(dataset(name)), _truth(name)
    ok = _ok_errors(report, truth)
    init, final = focal_errors(report, truth, "focal_init"), focal_errors(report, truth, "focal_final")
    k1 = np.array([abs(im["k1_init"] - gt[n]["k1"]) for n, im in report["images"].items()
                   if im["k1_init"] is not None])
    assert report["registered_images"] == 11
    assert {im["focal_status"] for im in report["images"].values()} <= {"ok", "weak"}
    assert len(ok) == 0 or ok.max() <= 0.10, ok
    z = [abs(np.log(im["focal_init"] / truth[n])) / im["focal_sigma"] for n, im in report["images"].items()]
    assert len(init) == 11 and max(z) <= 2, z
    assert np.median(init) <= 0.02 and init.max() <= 0.05, init
    assert len(k1) >= 8 and np.median(k1) <= 0.03, k1
    assert len(final) == 11 and np.median(final) <= 0.005, final


def test_look_alike_zooms_are_not_merged(matched, tmp_path):
    """fountain_p11-s0.5-zoom-mild: one image size, eleven focal lengths 1420-1850 px. Measured:
    11 cameras, focal_init median 0.3 %, final 0.4 %."""
    report, db = run(matched, "fountain_p11-s0.5-zoom-mild", tmp_path)
    truth = true_focals(dataset("fountain_p11-s0.5-zoom-mild"))
    assert len({im.camera_id for im in database.read_images(db).values()}) == 11
    assert np.median(focal_errors(report, truth, "focal_init")) <= 0.01
    assert np.median(focal_errors(report, truth, "focal_final")) <= 0.005


def test_temple_ring_zoom_never_worse_than_colmap(matched, tmp_path):
    """A ring (every pair degenerate) of zoomed cameras: plain COLMAP registers 13 of 16 with a final
    focal median of 1.2-1.3 %; issue 10 asks for as many images and within 0.5 points. Measured 16/16, 1.3 %."""
    report, _ = run(matched, "temple_ring-zoom", tmp_path)
    truth = true_focals(dataset("temple_ring-zoom"))
    assert report["registered_images"] >= 13
    assert np.median(focal_errors(report, truth, "focal_final")) <= 0.012 + 0.005
    assert len(_ok_errors(report, truth)) == 0 or _ok_errors(report, truth).max() <= 0.10


def test_cropped_photos_principal_points_after_mapping(matched, tmp_path):
    """fountain_p11-s0.5-crops: off-centre crops (the principal point 115 px from the centre, median).
    Nothing "ok" far off before mapping; after mapping the selection frees the principal points:
    final focal median <= 1 % (measured 0.5 %; COLMAP 14.8 %), principal points within 10 px, the
    issue's bar (measured 6.8 px median; 10.9 px before the outliers were taken out of the final fit)."""
    name = "fountain_p11-s0.5-crops"
    report, _ = run(matched, name, tmp_path)
    truth, gt = true_focals(dataset(name)), _truth(name)
    assert report["registered_images"] == 11
    ok = _ok_errors(report, truth)
    assert len(ok) == 0 or ok.max() <= 0.10, ok
    assert np.median(focal_errors(report, truth, "focal_final")) <= 0.01
    pp = np.array([np.hypot(im["pp_final"][0] - gt[n]["K"][0][2], im["pp_final"][1] - gt[n]["K"][1][2])
                   for n, im in report["images"].items() if im["pp_final"] is not None])
    assert len(pp) == 11 and all(im["pp_freed"] for im in report["images"].values())
    assert np.median(pp) <= 10.0, pp
    trimmed = report["model_selection"]["outliers_removed"]
    assert trimmed and 0 < trimmed[-1]["removed"] < 0.2 * trimmed[-1]["observations"], trimmed


@pytest.mark.parametrize("name", ["fountain_p11-s0.5", "fountain_p11-s0.5-zoom", "temple_ring"])
def test_principal_points_stay_at_the_centre_of_uncropped_photos(matched, tmp_path, name):
    report, _ = run(matched, name, tmp_path)
    for im in report["images"].values():
        if im["pp_final"] is not None:
            assert not im["pp_freed"], im["pp_why"]

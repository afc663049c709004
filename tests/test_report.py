"""report.json (its summary first, statuses as codes, the pairs in pairs.json), focals.png and the
verdict printed at the end of a run, on synthetic scenes (seconds each)."""

from __future__ import annotations

import copy
import dataclasses
import json
import re

import cv2
import numpy as np
import pycolmap
import pytest
from conftest import make_scene

import colmap_hartley
from colmap_hartley import cli, pipeline
from colmap_hartley.calibrate.camera_sharing import SharingVerdict
from colmap_hartley.calibrate.distortion_pair import DistortionStatus
from colmap_hartley.calibrate.focal_lengths import FocalStatus
from colmap_hartley.calibrate.pair_focals import PairStatus
from colmap_hartley.calibrate.principal import PrincipalPointSource
from colmap_hartley.calibrate.stage import LensSharingVerdict
from colmap_hartley.initial_pair import Verdict
from colmap_hartley.options import load_options
from colmap_hartley.report import NOT_ESTIMATED
from colmap_hartley.statuses import status_code
from colmap_hartley.summary import TABLE_MAX_IMAGES, format_summary

CODE = re.compile(r"^[a-z][a-z0-9_]*$")
VOCABULARIES = (FocalStatus, PairStatus, PrincipalPointSource, DistortionStatus, SharingVerdict, LensSharingVerdict,
                Verdict)


def _options():
    # The report's wording, not the claim bound, is under test: "ok" up to a sigma of 10.7 % here.
    return load_options(None, {"export": {"render": False}, "calibration": {"claim_max_error": 0.3}})


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A synthetic scene of six cameras, each its own focal, through `init`."""
    root = tmp_path_factory.mktemp("report_run")
    db, _ = make_scene(root, noise_px=0.5, num_images=6)
    out = root / "out"
    report = pipeline.init(db, output=out, options=_options(), progress=False)
    return out, report, json.loads((out / "report.json").read_text()), json.loads((out / "pairs.json").read_text())


def test_status_codes_are_identifiers_one_per_member():
    for vocabulary in VOCABULARIES:
        codes = [status_code(m) for m in vocabulary]
        assert all(CODE.match(c) for c in codes), codes
        assert len(set(codes)) == len(codes)
    assert status_code(FocalStatus.UNIDENTIFIABLE) == "unidentifiable"
    assert status_code(PairStatus.PLANAR) == "planar"  # its sentence: "degenerate: planar scene or pure rotation"
    assert status_code(PrincipalPointSource.RESIZED_OR_CROPPED) == "resized_or_cropped"


def test_report_json_starts_with_a_summary(run):
    out, report, saved, pairs = run
    assert next(iter(saved)) == "summary"
    s = saved["summary"]
    assert s["colmap_hartley_version"] == colmap_hartley.__version__
    assert s["pycolmap_version"] == pycolmap.__version__
    assert (s["command"], s["options_file"], s["images"]) == ("init", None, 6)
    assert s["registered"] == saved["registered_images"] == 6
    assert s["points"] == saved["points3D"] > 0
    assert s["mean_reprojection_error"] == pytest.approx(saved["mean_reprojection_error"], abs=1e-4)
    assert s["mean_reprojection_error"] < 1.0
    assert s["model"] == str(out / "sparse" / "0") and pycolmap.Reconstruction(s["model"]).num_reg_images() == 6
    assert s["focal_status"] == {"ok": 6} and s["trusted_focal"] == 6
    assert sum(s["pair_status"].values()) == len(pairs["pairs"]) == 15
    assert s["skipped"] == {} and s["left_out"] == {}
    outputs = s["outputs"]
    for key in ("report", "pairs", "model", "points_ply", "focals_png", "database"):
        assert outputs[key] is not None and (out / outputs[key]).exists(), key
    assert outputs["points_png"] is None  # render off


def test_pairs_are_in_their_own_file(run):
    out, report, saved, pairs = run
    assert "pairs" not in saved and saved["pairs_file"] == "pairs.json"
    names = {m.name.lower() for m in PairStatus}
    for p in pairs["pairs"]:
        assert p["status"] in names and isinstance(p["detail"], str)
        assert {"image1", "image2", "inliers", "conditioning", "f1", "f2", "sigma1", "sigma2"} <= set(p)
        assert p["distortion_status"] in {m.name.lower() for m in DistortionStatus} | {NOT_ESTIMATED}
    # The scripts' keys stay where they were; every status is a code with its sentence beside it.
    for im in saved["images"].values():
        assert {"focal_init", "focal_sigma", "focal_final", "registered", "camera_id"} <= set(im)
        assert im["focal_status"] == "ok" and isinstance(im["focal_detail"], str)
        assert CODE.match(im["k1_status"]) and isinstance(im["k1_detail"], str)
        assert im["pp_source"] in {m.name.lower() for m in PrincipalPointSource} and im["pp_detail"]
    for c in saved["initial_pair_candidates"]:
        assert c["verdict"] in {m.name.lower() for m in Verdict}
    for d in saved["camera_sharing"]:
        assert d["verdict"] in {m.name.lower() for m in SharingVerdict} and d["detail"]


def test_focals_png_is_written_and_listed(run):
    out, report, saved, pairs = run
    image = cv2.imread(str(out / "focals.png"))
    assert image is not None and image.shape[1] == 1100 and image.shape[0] > 150
    assert "focals.png" in format_summary(report)


def test_verdict_of_a_small_run(run):
    out, report, saved, pairs = run
    text = format_summary(report)
    lines = text.splitlines()
    assert len(lines) == 1 + 6 + 5  # the table, then the verdict
    assert "focal lengths: 6 of 6 images trusted (6 ok)" in lines
    assert f"model: 6 of 6 images registered, {report.points3D} points" in text and str(out / "sparse" / "0") in text
    assert max(len(ln) for ln in lines) < 120 + len(str(out))
    verbose = format_summary(report, verbose=True)
    assert "initial pair:" in verbose and "pairs:" in verbose and "time: " in verbose


def test_large_collection_has_no_table_unless_verbose(run):
    out, report, saved, pairs = run
    big = copy.copy(report)
    big.images = {f"photo_{k:03d}_{n}": im for k in range(5) for n, im in report.images.items()}
    assert len(big.images) > TABLE_MAX_IMAGES
    lines = format_summary(big).splitlines()
    assert not any(ln.startswith("photo_") for ln in lines) and len(lines) <= 6
    assert sum(ln.startswith("photo_") for ln in format_summary(big, verbose=True).splitlines()) == len(big.images)


def test_verdict_explains_cropped_photos(run):
    """Weak because the principal point is unknown (cropped photos): said so, with what to read instead."""
    out, report, saved, pairs = run
    cropped = copy.copy(report)
    cropped.images = dict(report.images)
    for name in sorted(report.images)[:2]:
        im = report.images[name]
        pp = dataclasses.replace(im.principal_point, source=PrincipalPointSource.CROPPED)
        cropped.images[name] = dataclasses.replace(im, focal_status=FocalStatus.WEAK, principal_point=pp)
    text = format_summary(cropped)
    assert "focal lengths: 4 of 6 images trusted (4 ok); 2 weak" in text
    assert "2 cropped or resized: the principal point is unknown before mapping" in text
    assert "bundle adjustment settled their focal lengths (focal_final" in text


def test_verdict_of_a_ring_says_no_pair_can_tell(tmp_path):
    """Every camera aimed at one point (a turntable): no focal from any pair, said as expected, and
    the model's bundle adjustment decides."""
    db, _ = make_scene(tmp_path, tilt_deg=0.0, noise_px=0.5, num_images=6)
    report = pipeline.init(db, output=tmp_path / "out", options=_options(), progress=False)
    text = format_summary(report)
    assert "focal lengths: 0 of 6 images trusted; 6 unidentifiable" in text
    assert "6 with optical axes nearly in one plane (a ring, a turntable" in text
    assert "the model holds all of them: bundle adjustment settled their focal lengths" in text
    saved = json.loads((tmp_path / "out" / "report.json").read_text())
    assert saved["summary"]["focal_status"] == {"unidentifiable": 6} and saved["summary"]["trusted_focal"] == 0


def test_calibrate_says_no_model_was_made(tmp_path):
    db, _ = make_scene(tmp_path, noise_px=0.5, num_images=6)
    out = tmp_path / "out"
    report = pipeline.calibrate_only(db, output=out, options=_options(), progress=False)
    s = json.loads((out / "report.json").read_text())["summary"]
    assert s["command"] == "calibrate" and s["model"] is None
    assert s["registered"] is None and s["points"] is None and s["mean_reprojection_error"] is None
    assert s["outputs"]["model"] is None and s["outputs"]["points_ply"] is None
    assert (out / "focals.png").exists() and (out / "pairs.json").exists()
    text = format_summary(report)
    assert "registered" not in text and "sparse" not in text and "focal_final" not in text.splitlines()[0]
    assert "no model (calibrate stops before mapping): 6 focal lengths written into the database" in text


def test_cli_names_the_options_file_and_skipped_files(tmp_path, capsys):
    """--config reaches the report; files the extraction could not use are in it with the reason."""
    db, truth = make_scene(tmp_path, noise_px=0.5, num_images=6)
    images = tmp_path / "images"
    for image in truth.images.values():  # features are in the database already: nothing is extracted
        (images / image.name).write_bytes(b"\x89PNG not read")
    ok, jpeg = cv2.imencode(".jpg", np.random.default_rng(0).integers(0, 255, (64, 64, 3), dtype=np.uint8))
    (images / "cut.jpg").write_bytes(jpeg.tobytes()[: len(jpeg) // 2])
    (images / "empty.jpg").write_bytes(b"")
    preset = tmp_path / "mine.toml"
    preset.write_text("[export]\nrender = false\n")
    code = cli.main(["init", "--db", str(db), "--image_path", str(images), "--output", str(tmp_path / "out"),
                     "--config", str(preset), "-q"])
    printed = capsys.readouterr().out
    assert code == 0
    s = json.loads((tmp_path / "out" / "report.json").read_text())["summary"]
    assert s["options_file"] == str(preset)
    cut, empty = "truncated: a JPEG without its end-of-image marker (cut off)", "empty: the file has no bytes"
    assert s["skipped"] == {"cut.jpg": cut, "empty.jpg": empty}
    assert f"skipped 2 files: cut.jpg ({cut}); empty.jpg ({empty})" in printed


def test_calibrate_of_two_images_says_only_init_makes_their_model(tmp_path):
    db, _ = make_scene(tmp_path, noise_px=0.5, num_images=2)
    report = pipeline.calibrate_only(db, output=tmp_path / "out", options=_options(), progress=False)
    assert "two images: COLMAP's mapper makes no model of two; `colmap-hartley init` does" in format_summary(report)

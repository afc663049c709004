"""The simulation bench (scripts/simulate.py, scripts/sim): small seeded collections whose answer is known,
and the bench itself on a tiny configuration (run, resume, report)."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts" / "sim"))

from collection import draw_spec  # noqa: E402
from run_matches import score_collection  # noqa: E402

TRUSTED = ("ok", "shared")


def _case(stratum: str, camera_mode: str, views: int, seed: int = 7) -> dict:
    """A small collection without lens, crop or resize (the answers below do not depend on them)."""
    spec = dataclasses.replace(draw_spec(seed, stratum), num_views=views, camera_mode=camera_mode, lens_mode="none",
                               crop_fraction=0.0, resize_fraction=0.0, keypoints_per_image=1500, num_points=20000)
    row = score_collection(seed, spec=spec)
    assert row["error"] is None, row["error"]
    return row


def test_identical_photos_claim_no_focal():
    row = _case("identical", "one", 4)
    assert all(im["focal"] is None and im["status"] not in TRUSTED for im in row["images"].values()), row["images"]


def test_one_camera_is_merged_and_its_focal_within_its_sigma():
    row = _case("room", "one", 6)
    assert row["sharing"]["same_apart"] == 0 and row["sharing"]["same_merged"] == 15, row["sharing"]
    for im in row["images"].values():
        assert im["status"] == "ok", im
        assert abs(im["log_error"]) <= max(3 * im["sigma"], 0.01), im  # measured 0.45 % for sigma 0.66 %


def test_each_its_own_zoom_is_never_merged_and_no_ok_is_far_off():
    row = _case("room", "zoom", 6)
    assert row["sharing"]["diff_merged"] == 0, row["sharing"]
    ok = [im for im in row["images"].values() if im["status"] == "ok"]
    assert len(ok) >= 3, row["images"]  # measured: 5 of 6, within 0.8 %
    assert all(abs(im["log_error"]) <= math.log(1.1) and abs(im["log_error"]) <= 3 * im["sigma"] for im in ok), ok


def test_the_bench_runs_resumes_and_reports(tmp_path):
    out, script = tmp_path / "bench.jsonl", ROOT / "scripts" / "simulate.py"
    run = [sys.executable, str(script), "run", "--level", "matches", "--count", "2", "--first", "3",
           "--max_views", "4", "--workers", "1", "--out", str(out), "-q"]
    subprocess.run(run, check=True, timeout=600, capture_output=True)
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert sorted(r["seed"] for r in rows) == [3, 4]
    assert all(r["spec"]["num_views"] <= 4 and len(r["images"]) == r["spec"]["num_views"] for r in rows)
    for r in rows:  # every image scored against its truth
        assert all(im["true_focal"] > 0 and (im["focal"] is None or math.isfinite(im["log_error"]))
                   for im in r["images"].values())
    subprocess.run(run, check=True, timeout=600, capture_output=True)  # resumed: nothing to add
    assert len(out.read_text().splitlines()) == 2
    report = tmp_path / "report"
    subprocess.run([sys.executable, str(script), "report", str(out), "--out", str(report)], check=True, timeout=300,
                   capture_output=True)
    tables = json.loads((report / "bench.json").read_text())
    assert tables and "| stratum" in (report / "bench.md").read_text()


@pytest.mark.parametrize("stratum", ["planar", "rotation"])
def test_special_strata_no_ok_claim_far_off(stratum):
    """A plane or a camera that only turns: F is not determined by the scene. Under pure rotation, any F
    that fits is K^-T [t]x R K^-1 for some t, so Hartley's focal is still the true one; a plane gives no
    such guarantee. What matters: no "ok" 10 % off."""
    row = _case(stratum, "one", 5)
    for im in row["images"].values():
        if im["status"] == "ok":
            assert abs(im["log_error"]) <= math.log(1.1), im


def test_a_collection_that_kills_its_process_is_a_row_not_the_end_of_the_run(monkeypatch):
    """Rendered collections run in processes of their own: one killed (here by a signal, as the kernel's
    out-of-memory killer did) is recorded with its error."""
    sys.path.insert(0, str(ROOT / "scripts"))
    import simulate

    def killed(cmd, **kwargs):
        assert cmd[2:4] == ["one", "--level"]
        return subprocess.CompletedProcess(cmd, -9, stdout="", stderr="")

    monkeypatch.setattr(simulate.subprocess, "run", killed)
    row = simulate._score_apart("images", 11, None, 4)
    assert row["seed"] == 11 and row["images"] == {} and row["error"].startswith("crashed (exit -9)")


def test_a_lens_that_folds_renders_a_frame_of_bounded_size(monkeypatch):
    """k1 -0.25 on a wide frame: no radius reaches the corners (the lens folds); the source frame stays
    within three times the frame's side instead of asking for hundreds of millions of pixels."""
    import numpy as np
    import render

    seen = {}

    def fake_render(faces, cam):
        seen["size"] = (cam.width, cam.height)
        return np.zeros((cam.height, cam.width, 3), np.uint8)

    w, h = 640, 480
    monkeypatch.setattr(render.demo, "render", fake_render)
    image, photo = render.photograph([], np.eye(3), np.zeros(3), (w, h), 0.45 * w, np.array([w / 2, h / 2]),
                                     -0.25, None, 1.0)
    assert image.shape[:2] == (h, w) and photo.focal > 0
    assert max(seen["size"]) <= 3 * max(w, h) + 8

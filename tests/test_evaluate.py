"""scripts/evaluate.py --quick on the fountain set: the evaluation runs end to end and its numbers are sane.

About 25-60 s (SIFT of 11 images, three mapping runs on the whole set, two adjacent pairs).
Skipped when the shared data sets are not on this machine.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "evaluate.py"
from conftest import DATASETS  # noqa: E402

FOUNTAIN = DATASETS / "fountain_p11-s0.5"

sys.path.insert(0, str(ROOT / "scripts"))

pytestmark = pytest.mark.slow


def test_pose_auc_and_alignment_metrics():
    """The metric helpers on cases with known answers (fast, no data needed)."""
    import eval_metrics as M
    import numpy as np

    # AUC: all pairs exact -> 1; all failed -> 0; errors uniform in [0, 10] -> @10 = 0.5 (approx.)
    assert M.pose_auc([0.0, 0.0]) == pytest.approx([1.0, 1.0, 1.0])
    assert M.pose_auc([float("inf")] * 3) == pytest.approx([0.0, 0.0, 0.0])
    assert M.pose_auc(list(np.linspace(0, 10, 1001)))[1] == pytest.approx(0.5, abs=0.01)
    # Umeyama recovers a similarity exactly; aligned errors of an exactly transformed model are 0.
    rng = np.random.default_rng(0)
    gt = {}
    for i in range(5):
        q = rng.normal(size=3)
        R, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        R *= np.sign(np.linalg.det(R))
        gt[f"{i}"] = (R, q)
    s, Ra = 2.5, np.linalg.qr(rng.normal(size=(3, 3)))[0]
    Ra *= np.sign(np.linalg.det(Ra))
    ta = rng.normal(size=3)
    # X_est = s Ra X_gt + ta  =>  cam_from_est: R' = R Ra^T, t' = s t - R Ra^T ta
    est = {n: (R @ Ra.T, s * t - R @ Ra.T @ ta) for n, (R, t) in gt.items()}
    al = M.aligned_pose_errors(gt, est)
    assert max(al["rotation_deg"].values()) < 1e-6
    assert max(al["centre"].values()) < 1e-9
    assert all(p["error_deg"] < 1e-5 for p in M.pair_errors(gt, est, list(gt)))


@pytest.mark.skipif(not FOUNTAIN.is_dir(), reason=f"shared data set {FOUNTAIN} is not on this machine "
                    "(set COLMAP_HARTLEY_DATASETS to the datasets folder of the workplace's shared/)")
def test_quick_evaluation_on_fountain(tmp_path):
    out = tmp_path / "eval"
    proc = subprocess.run([sys.executable, str(SCRIPT), str(FOUNTAIN), "--quick", "--out", str(out)],
                          capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads((out / "results.json").read_text())
    assert res["quick"] is True
    assert res["methods"] == ["hartley_inc", "colmap_default", "oracle"]
    sres = res["sets"]["fountain_p11-s0.5"]
    assert set(sres["kinds"]) == {"whole", "pairs"}
    assert len(sres["kinds"]["pairs"]["subsets"]) == 2

    whole = sres["kinds"]["whole"]["aggregate"]
    assert set(whole) == set(res["methods"])
    for m, a in whole.items():
        assert a["num_images"] == 11
        # Fountain is the easy set: every method registers (nearly) all images, accurately.
        assert a["registered"] >= 10, (m, a["registered"])
        assert a["focal_after_abs_err_pct"]["median"] < 3.0, m
        assert a["rotation_err_deg"]["median"] < 2.0, m
        assert a["auc"]["@10"] > 0.7, m
        assert 0 < a["mean_reprojection_error"]["mean"] < 2.0, m
        assert a["num_points3D"]["mean"] > 1000, m
        assert a["time_s"]["mean"] > 0
    # What each method starts from: COLMAP's 1.2 * max(w, h) is ~33 % above f ~ 1380 px; the oracle 0;
    # Hartley's estimate within a few percent.
    assert whole["colmap_default"]["focal_before_abs_err_pct"]["median"] == pytest.approx(33.5, abs=1.0)
    assert whole["oracle"]["focal_before_abs_err_pct"]["max"] < 1e-6
    assert whole["hartley_inc"]["focal_before_abs_err_pct"]["median"] < 5.0

    pairs = sres["kinds"]["pairs"]["aggregate"]
    for m, a in pairs.items():
        assert a["num_images"] == 4 and a["num_pose_pairs"] == 2
        assert 0.0 <= a["auc"]["@20"] <= 1.0
        for run in sres["kinds"]["pairs"]["runs"][m]:
            assert len(run["images"]) == 2 and set(run["images"]) == set(run["subset"])
    # Our pipeline always returns the two-view model of a pair; its relative pose must be good.
    assert pairs["hartley_inc"]["registered"] == 4
    assert pairs["hartley_inc"]["relative_rotation_err_deg"]["max"] < 2.0

    md = (out / "results.md").read_text()
    for label in ("colmap-hartley (incremental)", "COLMAP default", "oracle"):
        assert label in md
    assert (out / "focal_fountain_p11-s0.5.png").stat().st_size > 10_000
    assert (out / "pose_cdf_fountain_p11-s0.5_whole.png").stat().st_size > 10_000

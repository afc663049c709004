"""Robust fundamental matrix on seeded synthetic correspondences with outliers."""

import numpy as np
import pytest

from colmap_hartley.solver.fundamental import (
    FundamentalEstimate,
    FundamentalOptions,
    estimate_fundamental,
    refine_fundamental,
    sampson_distances,
)
from colmap_hartley.solver.hartley import focal_lengths
from colmap_hartley.solver.synthetic import project, random_two_view


def _with_outliers(seed, *, n_inliers=200, outlier_ratio=0.4, noise_px=0.5):
    rng = np.random.default_rng(seed)
    scene = random_two_view(rng, kind="general", n_points=n_inliers, noise_px=noise_px)
    n_out = int(round(n_inliers * outlier_ratio / (1 - outlier_ratio)))
    o1 = rng.uniform(0, 1, (n_out, 2)) * scene.size1
    o2 = rng.uniform(0, 1, (n_out, 2)) * scene.size2
    x1 = np.r_[scene.x1, o1]
    x2 = np.r_[scene.x2, o2]
    truth = np.r_[np.ones(n_inliers, bool), np.zeros(n_out, bool)]
    perm = rng.permutation(len(x1))
    return scene, x1[perm], x2[perm], truth[perm]


def _clean_projections(scene):
    X = scene.points3D
    return project(scene.K1, X), project(scene.K2, X @ scene.R.T + scene.t)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_inliers_recovered_and_F_close_to_truth(seed):
    scene, x1, x2, truth = _with_outliers(seed)
    est = estimate_fundamental(x1, x2, FundamentalOptions(max_error=1.0), seed=seed)
    assert isinstance(est, FundamentalEstimate)
    assert est.ok, est.status
    assert est.F.shape == (3, 3)
    assert np.linalg.norm(est.F) == pytest.approx(1.0)
    assert abs(np.linalg.det(est.F)) < 1e-12
    tp = (est.inlier_mask & truth).sum()
    assert tp / truth.sum() > 0.85  # recall (threshold 1 px at 0.5 px noise)
    assert tp / est.inlier_mask.sum() > 0.98  # precision
    assert est.num_inliers == est.inlier_mask.sum() == est.stats.num_inliers
    assert est.stats.inlier_ratio == pytest.approx(est.num_inliers / len(x1))
    assert est.stats.rms_sampson_px < 0.8
    assert est.stats.time_s > 0
    # The noise-free projections lie close to the estimated epipolar geometry.
    c1, c2 = _clean_projections(scene)
    assert np.sqrt(np.mean(sampson_distances(est.F, c1, c2) ** 2)) < 0.5


def test_focal_lengths_from_the_estimate():
    scene, x1, x2, _ = _with_outliers(5, n_inliers=400, outlier_ratio=0.3, noise_px=0.5)
    est = estimate_fundamental(x1, x2, seed=0)
    assert est.ok, est.status
    res = focal_lengths(est.F, scene.pp1, scene.pp2)
    assert res.ok
    assert res.f1 == pytest.approx(scene.f1, rel=0.05)
    assert res.f2 == pytest.approx(scene.f2, rel=0.05)


def test_deterministic_for_a_seed():
    _, x1, x2, _ = _with_outliers(3)
    a = estimate_fundamental(x1, x2, seed=7)
    b = estimate_fundamental(x1, x2, seed=7)
    np.testing.assert_array_equal(a.F, b.F)
    np.testing.assert_array_equal(a.inlier_mask, b.inlier_mask)


@pytest.mark.parametrize("n", [0, 1, 7])
def test_fewer_than_eight_points_gives_a_status(n):
    rng = np.random.default_rng(n)
    x1 = rng.uniform(0, 640, (n, 2))
    x2 = rng.uniform(0, 640, (n, 2))
    est = estimate_fundamental(x1, x2)
    assert not est.ok
    assert est.status == "too few correspondences"
    assert np.isnan(est.F).all()
    assert est.inlier_mask.shape == (n,) and not est.inlier_mask.any()
    assert est.num_inliers == 0


def test_degenerate_input_gives_a_status():
    x = np.full((50, 2), 100.0)  # one point repeated
    est = estimate_fundamental(x, x + 5.0)
    assert not est.ok and est.status == "too few correspondences"
    # Points on one line in both images: F is not determined; any outcome but an exception is fine.
    s = np.linspace(0, 1, 60)[:, None]
    x1 = np.c_[s * 600, s * 400]
    x2 = np.c_[s * 500 + 10, s * 300 + 20]
    est = estimate_fundamental(x1, x2)
    assert isinstance(est.status, str)
    assert est.inlier_mask.shape == (60,)


def test_non_finite_correspondences_are_ignored():
    scene, x1, x2, truth = _with_outliers(4)
    x1 = x1.copy()
    x1[:5] = np.nan
    est = estimate_fundamental(x1, x2, seed=0)
    assert est.ok
    assert not est.inlier_mask[:5].any()
    assert est.inlier_mask.shape == (len(x1),)


def test_bad_arguments_raise():
    x = np.zeros((10, 2))
    with pytest.raises(ValueError, match="shape"):
        estimate_fundamental(x, np.zeros((9, 2)))


def test_refinement_lowers_the_sampson_error():
    scene, x1, x2, truth = _with_outliers(6, noise_px=1.0, outlier_ratio=0.0)
    est = estimate_fundamental(x1, x2, FundamentalOptions(max_error=3.0), refine=False, seed=0)
    F, info = refine_fundamental(est.F, x1[est.inlier_mask], x2[est.inlier_mask])
    assert info["refined"]
    assert info["rms_after"] <= info["rms_before"]
    assert np.linalg.svd(F, compute_uv=False)[2] < 1e-12
    assert np.linalg.norm(F) == pytest.approx(1.0)

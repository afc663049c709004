"""Radial distortion before the focal lengths: the lens model, the per-pair estimate, the pooling, and the
lens stage end to end on a synthetic multi-view scene with exact truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from colmap_hartley.calibrate import distortion_pair, distortion_pool, lens_residual, radial
from colmap_hartley.calibrate import stage as calibrate_stage
from colmap_hartley.calibrate.calibration_options import CalibrationOptions
from colmap_hartley.calibrate.distortion_options import DistortionOptions
from colmap_hartley.calibrate.distortion_pair import DistortionStatus
from colmap_hartley.calibrate.focal_lengths import FocalStatus
from colmap_hartley.solver import fundamental, geometry, hartley, synthetic

# ------------------------------------------------------------------------------------- the model


@pytest.mark.parametrize("kappa", [-0.14, -0.07, -0.01, 0.0, 0.03, 0.14])
def test_undistort_inverts_distort(kappa):
    rng = np.random.default_rng(0)
    y = rng.uniform(-0.8, 0.8, (500, 2))
    y = y[np.hypot(*y.T) < 1.0]
    np.testing.assert_allclose(radial.undistort(radial.distort(y, kappa), kappa), y, atol=1e-12)


def test_undistort_beyond_fold_is_nan_not_garbage():
    # kappa = -0.2: the branch ends at r* = 1/sqrt(0.6), rd* = 2/3 r* = 0.861
    u = radial.undistort(np.array([[0.5, 0.0], [0.86, 0.0], [0.87, 0.0], [0.0, 0.0]]), -0.2)
    assert np.all(np.isfinite(u[[0, 1, 3]])) and np.all(np.isnan(u[2]))
    np.testing.assert_allclose(u[3], 0.0)


def test_kappa_is_colmaps_simple_radial_k1():
    """Distorting in half-diagonal units with kappa = k1 (s/f)^2 is COLMAP's SIMPLE_RADIAL at f."""
    size, f, k1 = (1536, 1024), 1380.0, -0.2
    K = geometry.intrinsics(f, (size[0] / 2, size[1] / 2))
    x = np.random.default_rng(1).uniform([0, 0], size, (100, 2))
    np.testing.assert_allclose(radial.distort_pixels(x, size, radial.k1_to_kappa(k1, f, size)),
                               synthetic.through_lens(x, K, k1), atol=1e-9)
    assert radial.kappa_to_k1(radial.k1_to_kappa(k1, f, size), f, size) == pytest.approx(k1)


def test_undistort_jacobian_is_inverse_of_distortion_jacobian():
    y = np.random.default_rng(2).uniform(-0.6, 0.6, (20, 2))
    kappa, h = -0.08, 1e-7
    _, Dinv = radial.undistort_with_jacobian(y, kappa)
    for k in range(2):
        d = np.zeros(2)
        d[k] = h
        num = (radial.undistort(y + d, kappa) - radial.undistort(y - d, kappa)) / (2 * h)
        np.testing.assert_allclose(Dinv[:, :, k], num, atol=1e-6)


def test_sampson_distorted_is_zero_on_exact_data():
    sc = synthetic.random_two_view(np.random.default_rng(11), n_points=100, focal_range=(0.7, 1.5), pp_offset=0.0)
    x1, x2 = synthetic.through_lens(sc.x1, sc.K1, -0.1), synthetic.through_lens(sc.x2, sc.K2, 0.02)
    k1, k2 = radial.k1_to_kappa(-0.1, sc.f1, sc.size1), radial.k1_to_kappa(0.02, sc.f2, sc.size2)
    assert np.max(np.abs(lens_residual.sampson_distorted(sc.F, x1, x2, sc.size1, sc.size2, k1, k2))) < 1e-6


# ------------------------------------------------------------------------------------ per pair


def _truth(pr: synthetic.LensPair) -> np.ndarray:
    return np.array([radial.k1_to_kappa(pr.k1[0], pr.scene.f1, pr.scene.size1),
                     radial.k1_to_kappa(pr.k1[1], pr.scene.f2, pr.scene.size2)])


def _focal_errors(F, pr: synthetic.LensPair) -> float:
    f1, f2, st, _ = hartley.focal_lengths_batch(F[None], pr.scene.pp1, pr.scene.pp2)
    return np.inf if st[0] else max(abs(f1[0] / pr.scene.f1 - 1), abs(f2[0] / pr.scene.f2 - 1))


@pytest.mark.parametrize("seed, k1", [(3, (-0.2, -0.2)), (4, (-0.15, 0.05)), (5, (0.0, 0.0)), (6, (-0.05, -0.12))])
def test_estimate_pair_recovers_kappa_within_its_sigma(seed, k1):
    pr = synthetic.random_lens_pair(np.random.default_rng(seed), k1=k1, focal_range=(0.9, 1.5))
    est = distortion_pair.estimate_pair(pr.x1, pr.x2, pr.scene.size1, pr.scene.size2)
    assert est.status is DistortionStatus.OK
    assert np.all(np.abs(est.kappa - _truth(pr)) < 4 * est.sigma + 1e-4), (est.kappa, _truth(pr), est.sigma)
    assert np.all(est.sigma < 0.01) and np.isfinite(est.F).all()


def test_focal_after_the_lens_and_not_without_it():
    pr = synthetic.random_lens_pair(np.random.default_rng(7), k1=(-0.2, -0.2), noise_px=0.3, outlier_ratio=0.05,
                                    n_points=600, focal_range=(0.9, 1.5))
    est = distortion_pair.estimate_pair(pr.x1, pr.x2, pr.scene.size1, pr.scene.size2)
    assert _focal_errors(est.F, pr) < 0.03
    assert not _focal_errors(fundamental.estimate_fundamental(pr.x1, pr.x2).F, pr) < 0.1  # ignoring the lens


def test_shared_kappa_option():
    pr = synthetic.random_lens_pair(np.random.default_rng(8), k1=(-0.12, -0.12), focal_range=(0.9, 1.5))
    est = distortion_pair.estimate_pair(pr.x1, pr.x2, pr.scene.size1, pr.scene.size2, shared=True)
    assert est.usable and est.kappa[0] == est.kappa[1]
    assert np.min(np.abs(est.kappa[0] - _truth(pr))) < 4 * est.sigma[0] + 3e-3


def test_bad_input_gives_a_status_not_an_exception():
    pr = synthetic.random_lens_pair(np.random.default_rng(9), k1=(-0.1, -0.1), n_points=40)
    assert distortion_pair.estimate_pair(pr.x1[:20], pr.x2[:20], pr.scene.size1, pr.scene.size2).status \
        is DistortionStatus.TOO_FEW
    x = np.full((100, 2), 10.0)
    assert not distortion_pair.estimate_pair(x, x, (640, 480), (640, 480)).usable
    nanx = pr.x1.copy()
    nanx[:5] = np.nan
    est = distortion_pair.estimate_pair(nanx, pr.x2, pr.scene.size1, pr.scene.size2)
    assert np.all(np.isfinite(est.kappa)) or not est.usable


def test_few_matches_are_reported_unidentified_rather_than_guessed():
    rng = np.random.default_rng(10)
    statuses = []
    for _ in range(5):
        pr = synthetic.random_lens_pair(rng, k1=(-0.1, -0.1), noise_px=1.5, outlier_ratio=0.0, n_points=32,
                                        focal_range=(2.0, 4.0))
        est = distortion_pair.estimate_pair(pr.x1, pr.x2, pr.scene.size1, pr.scene.size2)
        statuses.append(est.status)
        if est.usable:  # when it does claim a value, the value is within its sigma
            assert np.all(np.abs(est.kappa - _truth(pr)) < 4 * est.sigma + 1e-3)
    assert DistortionStatus.UNIDENTIFIED in statuses


def test_block_bootstrap_only_widens():
    pr = synthetic.random_lens_pair(np.random.default_rng(12), k1=(-0.1, -0.05), outlier_ratio=0.05, n_points=300,
                                    focal_range=(0.9, 1.5))
    a = distortion_pair.estimate_pair(pr.x1, pr.x2, pr.scene.size1, pr.scene.size2)
    b = distortion_pair.estimate_pair(pr.x1, pr.x2, pr.scene.size1, pr.scene.size2,
                                      DistortionOptions(block_bootstrap=10))
    np.testing.assert_allclose(a.kappa, b.kappa)
    assert np.all(b.sigma >= a.sigma - 1e-12) and np.all(np.isfinite(b.cov))


@pytest.mark.parametrize("seed", [13, 16])
def test_focal_kappa_jacobian_is_a_derivative_not_an_artefact_of_its_step(seed):
    """d(log f1, log f2) / d(kappa1, kappa2) of a pair's inliers: finite, and the same at half and twice
    the default step."""
    pr = synthetic.random_lens_pair(np.random.default_rng(seed), k1=(-0.1, -0.05), outlier_ratio=0.0,
                                    focal_range=(0.9, 1.5))
    k = _truth(pr)
    J = [distortion_pool.focal_kappa_jacobian(pr.x1, pr.x2, pr.scene.size1, pr.scene.size2, k[0], k[1],
                                              DistortionOptions(jacobian_step=step)) for step in (0.001, 0.004)]
    assert np.all(np.isfinite(J[0])) and np.abs(J[0]).max() > 0.1
    assert np.abs(J[0] - J[1]).max() < 0.15 * np.abs(J[0]).max()


# ------------------------------------------------------------------------------------- pooling


def _fake(n1, n2, k, cov=None, status=DistortionStatus.OK):
    cov = np.diag([1e-6, 1e-6]) if cov is None else cov
    return distortion_pair.PairDistortion(n1, n2, status, np.asarray(k, float), np.asarray(cov, float), None, 100)


def test_pool_weighted_mean_and_outlier():
    pairs = [_fake("a", "b", [-0.050, -0.030]), _fake("a", "c", [-0.051, 0.010]), _fake("b", "c", [-0.031, 0.011]),
             _fake("a", "d", [0.100, 0.0]),  # a wrong pair: Cauchy-downweighted
             _fake("b", "d", [-0.030, 0.002]), _fake("c", "d", [0.0105, 0.0021])]
    out = distortion_pool.pool_images(pairs, ["a", "b", "c", "d", "e"])
    assert out["a"].kappa == pytest.approx(-0.0505, abs=2e-3)
    assert out["b"].kappa == pytest.approx(-0.0303, abs=1e-3)
    assert out["c"].status is DistortionStatus.OK and out["c"].num_pairs == 3
    assert out["e"].status is DistortionStatus.UNIDENTIFIED and out["e"].kappa == 0.0


def test_pool_ignores_unusable_pairs_and_shares_groups():
    pairs = [_fake("a", "b", [-0.05, -0.05]), _fake("a", "c", [0.3, 0.3], status=DistortionStatus.UNIDENTIFIED),
             _fake("b", "c", [-0.049, -0.051])]
    out = distortion_pool.pool_images(pairs, ["a", "b", "c"], group_of={"a": 0, "b": 0, "c": 0})
    assert len({v.kappa for v in out.values()}) == 1
    assert out["a"].kappa == pytest.approx(-0.05, abs=1e-3)


@pytest.mark.parametrize("seed", range(3))
def test_pool_agrees_with_the_dense_formulation(seed):
    """The pair-by-pair normal equations against the textbook dense GLS (design [2P, G], prior, Cauchy IRLS)."""
    rng = np.random.default_rng(seed)
    names = [f"{i:02d}" for i in range(15)]
    group_of = {n: i // 2 for i, n in enumerate(names)}  # pairs of images share a lens
    groups = sorted(set(group_of.values()))
    truth = rng.normal(0, 0.05, len(groups))
    pairs = []
    for i, a in enumerate(names):
        for b in names[i + 1:i + 4]:
            s1, s2 = rng.uniform(0.005, 0.03, 2)
            off = rng.uniform(-0.5, 0.5) * s1 * s2
            cov = np.array([[s1 ** 2, off], [off, s2 ** 2]])
            k = rng.multivariate_normal(truth[[group_of[a], group_of[b]]], cov) + (0.3 if rng.random() < 0.1 else 0)
            pairs.append(_fake(a, b, k, cov))
    o = DistortionOptions()
    out = distortion_pool.pool(pairs, names, o, group_of=group_of)
    A = np.zeros((2 * len(pairs), len(groups)))
    Si = np.zeros((2 * len(pairs), 2 * len(pairs)))
    for k, p in enumerate(pairs):
        A[2 * k, group_of[p.name1]] += 1
        A[2 * k + 1, group_of[p.name2]] += 1
        Si[2 * k:2 * k + 2, 2 * k:2 * k + 2] = np.linalg.inv(p.cov)
    y = np.concatenate([p.kappa for p in pairs])
    w = np.ones(len(pairs))
    for _ in range(20):
        W = np.kron(np.diag(w), np.eye(2))
        H = A.T @ W @ Si @ A + np.eye(len(groups)) / o.prior_sigma ** 2
        theta = np.linalg.solve(H, A.T @ W @ Si @ y)
        r = A @ theta - y
        d2 = np.array([r[2 * k:2 * k + 2] @ Si[2 * k:2 * k + 2, 2 * k:2 * k + 2] @ r[2 * k:2 * k + 2]
                       for k in range(len(pairs))])
        w = 1.0 / (1.0 + d2 / o.pool_cauchy ** 2)
    W = np.kron(np.diag(w), np.eye(2))
    H = A.T @ W @ Si @ A + np.eye(len(groups)) / o.prior_sigma ** 2
    sigma = np.sqrt(np.diag(np.linalg.inv(H)) * max(1.0, np.sum(w * d2) / (2 * len(pairs) - len(groups))))
    assert sum(v.status is DistortionStatus.OK for v in out.images.values()) >= len(names) // 2
    for n in names:
        g = group_of[n]
        identified = sigma[g] < o.identified_fraction * o.prior_sigma
        assert out.images[n].status is (DistortionStatus.OK if identified else DistortionStatus.UNIDENTIFIED)
        assert out.images[n].sigma == pytest.approx(sigma[g] if identified else o.prior_sigma, rel=1e-6)
        if out.images[n].kappa != 0.0:  # (0 where not distinct from 0)
            assert out.images[n].kappa == pytest.approx(theta[g], rel=1e-6, abs=1e-12)
        assert out.images[n].num_pairs == sum((group_of[p.name1] == g) + (group_of[p.name2] == g) for p in pairs)


def test_pool_sigma_covers_scatter():
    """Pairs that disagree beyond their covariances widen the pooled sigma (chi-square per dof)."""
    pairs = [_fake("a", "b", [-0.05 + d, -0.05 - d], np.diag([1e-8, 1e-8])) for d in (0.004, -0.004, 0.002, -0.002)]
    assert distortion_pool.pool_images(pairs, ["a", "b"])["a"].sigma > 1e-3


# --------------------------------------------------------------------------------- the lens stage


SIZE = (1536, 1024)


def _lens_scene(rng, *, n_cams=5, k1=-0.2, focal=1380.0, noise_px=0.4, outliers=0.05, n_points=2000,
                max_matches=400):
    """A snapshot of cameras on an arc around a box of points, each through its own SIMPLE_RADIAL lens."""
    from colmap_hartley.colmap.database import ImageRecord, PairMatches, Snapshot, TwoViewConfig

    w, h = SIZE
    X = rng.uniform([-3, -2, -1.5], [3, 2, 1.5], (n_points, 3))
    images, keypoints, seen, truth = {}, {}, {}, {}
    for i in range(n_cams):
        a = np.radians(np.linspace(-40, 40, n_cams)[i] + rng.uniform(-3, 3))
        C = np.array([10 * np.sin(a), rng.uniform(-1.5, 1.5), -10 * np.cos(a)])
        R = synthetic.aimed_camera(C, rng.uniform([-1.5, -1.0, -1.0], [1.5, 1.0, 1.0]), roll=rng.uniform(-0.2, 0.2))
        K = geometry.intrinsics(focal, (w / 2, h / 2))
        Xc = (X - C) @ R.T
        y = Xc[:, :2] / Xc[:, 2:3]
        x = synthetic.through_lens(geometry.project(K, Xc), K, k1) + rng.normal(0, noise_px, (n_points, 2))
        inside = (Xc[:, 2] > 0.1) & (x > 0).all(1) & (x < SIZE).all(1) & (np.einsum("ni,ni->n", y, y) < 1 / (3 * -k1))
        name = f"{i:04d}.jpg"
        images[name] = ImageRecord(name, i + 1, i + 1, w, h, "SIMPLE_RADIAL", (1.2 * w, w / 2, h / 2, 0.0), False)
        keypoints[name], seen[name] = x, inside
        truth[name] = (focal, k1)
    names = sorted(images)
    pairs = []
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            both = np.flatnonzero(seen[a] & seen[b])
            if len(both) > max_matches:
                both = np.sort(rng.choice(both, max_matches, replace=False))
            m = np.c_[both, both]
            out = np.flatnonzero(rng.random(len(m)) < outliers)
            m[out, 1] = rng.integers(0, n_points, len(out))  # outliers: wrong partners
            pairs.append(PairMatches(a, b, m, TwoViewConfig.UNCALIBRATED, len(m)))
    return Snapshot(Path("synthetic.db"), images, keypoints, pairs), truth


def test_lens_stage_recovers_focal_and_k1_where_the_pinhole_model_does_not():
    from colmap_hartley.calibrate import pairs as pairs_stage
    from colmap_hartley.stages import image_inputs

    snap, truth = _lens_scene(np.random.default_rng(5))
    observed = pairs_stage.estimate_pairs(snap, fundamental.FundamentalOptions(), seed=0)
    images_in = image_inputs(snap.images)
    result = calibrate_stage.calibrate(snap, observed, images_in, CalibrationOptions(),
                            fundamental.FundamentalOptions(), DistortionOptions(), seed=0)
    errs = [abs(f.focal / truth[n][0] - 1) for n, f in result.calibration.images.items() if f.focal is not None]
    assert len(errs) >= 4 and np.median(errs) < 0.02
    for n, v in result.lenses.items():
        assert v.status is DistortionStatus.OK and abs(v.k1 - truth[n][1]) < 0.02
        assert np.isfinite(v.k1_sigma) and v.k1_sigma > 0
    assert all(np.isfinite(f.sigma) for f in result.calibration.images.values() if f.focal is not None)
    plain = calibrate_stage.calibrate(snap, observed, images_in, CalibrationOptions(),
                           fundamental.FundamentalOptions(), DistortionOptions(enabled=False), seed=0)
    assert not plain.lenses
    perr = [abs(f.focal / truth[n][0] - 1) for n, f in plain.calibration.images.items() if f.focal is not None]
    assert not perr or np.median(perr) > 5 * np.median(errs)
    # "ok" means within 10 % (without the lens model it is the pinhole answer the user asked for)
    for n, f in result.calibration.images.items():
        if f.status is FocalStatus.OK:
            assert abs(f.focal / truth[n][0] - 1) < 0.10, (n, f)


def test_lens_sharing_decisions_read_as_the_reports_sentences():
    one = calibrate_stage.LensSharingDecision(calibrate_stage.LensSharingVerdict.ONE_LENS, 4, 0.00123, 3.4567)
    assert one.text == ("4 images of one camera: one lens (kappa spread 0.0012, chi-square increase per merged "
                        "image 3.5)")
    apart = calibrate_stage.LensSharingDecision(calibrate_stage.LensSharingVerdict.SEPARATE, 2, 0.02, 41.0)
    assert apart.text == ("2 images of one camera by their focal lengths, but their lenses differ (kappa spread "
                          "0.0200, chi-square increase per merged image 41): one kappa per image")

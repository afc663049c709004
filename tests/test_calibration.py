"""The calibration module on its own (pair pooling, sharing decisions, nuisances) and the initial-pair choice."""

from __future__ import annotations

import numpy as np
import pytest

from colmap_hartley import initial_pair
from colmap_hartley.calibrate import camera_sharing, focal_fit, focal_lengths, pair_focals, pairs
from colmap_hartley.calibrate.calibration_options import CalibrationOptions
from colmap_hartley.calibrate.camera_sharing import SharingVerdict
from colmap_hartley.calibrate.focal_lengths import FocalStatus
from colmap_hartley.calibrate.pair_focals import PairEstimate, PairStatus
from colmap_hartley.solver import geometry, synthetic
from colmap_hartley.solver.fundamental import FitStats


def _estimate(n1, n2, f1, f2, sigma=0.01, rho=0.5, status=PairStatus.OK, pp_jacobian=None):
    return PairEstimate(n1, n2, 200, f1, f2, status, 0.1, sigma, sigma, 1.0, rho, pp_jacobian)


def _images(names, size=(1536, 1024)):
    return {n: pair_focals.ImageInput(name=n, width=size[0], height=size[1], pp=(size[0] / 2, size[1] / 2))
            for n in names}


def _noisy_pairs(focals: dict[str, float], sigma: float, rng, bias: dict[str, float] | None = None):
    """Every pair measures both focal lengths with relative noise `sigma` (and a per-image bias)."""
    names = sorted(focals)
    bias = bias or {}
    out = []
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            la = np.log(focals[a]) + bias.get(a, 0.0) + rng.normal(0, sigma)
            lb = np.log(focals[b]) + bias.get(b, 0.0) + rng.normal(0, sigma)
            out.append(_estimate(a, b, float(np.exp(la)), float(np.exp(lb)), sigma=sigma, rho=0.0))
    return out


def test_fit_focals_is_the_weighted_mean_and_ignores_a_wrong_pair():
    est = [_estimate("a", "b", 1000.0, 1500.0), _estimate("a", "c", 1010.0, 2000.0),
           _estimate("b", "c", 1490.0, 2020.0), _estimate("a", "b", 1300.0, 1100.0)]  # the last one wrong
    fit = focal_fit.fit_focals(est, {"a": 0, "b": 1, "c": 2}, {})
    assert fit.focal[0] == pytest.approx(1005, rel=0.01)
    assert fit.focal[1] == pytest.approx(1495, rel=0.01)
    assert fit.focal[2] == pytest.approx(2010, rel=0.01)
    assert fit.weights[-1] < 0.01 < fit.weights[0]  # Cauchy IRLS: the wrong pair has no say
    # a fixed group (a user's prior) is a constant
    fixed = focal_fit.fit_focals(est, {"a": 0, "b": 1, "c": 2}, {0: 1000.0})
    assert 0 not in fixed.focal and fixed.focal[1] == pytest.approx(1495, rel=0.01)


def _dense_fit(est, group_of, fixed, nuisances, cauchy=3.0, iterations=20):
    """fit_focals written out with a dense design matrix A [2P, G] (the textbook GLS with Cauchy IRLS and
    D = H^-1 A^T W S^-1 J): the independent formulation the block-wise one must agree with."""
    use = [e for e in est if e.usable]
    free = sorted({group_of[n] for e in use for n in (e.name1, e.name2)} - set(fixed))
    col = {g: i for i, g in enumerate(free)}
    P, G = len(use), len(free)
    A, c = np.zeros((2 * P, G)), np.zeros(2 * P)
    S = np.zeros((2 * P, 2 * P))
    for k, e in enumerate(use):
        for i, n in enumerate((e.name1, e.name2)):
            g = group_of[n]
            if g in col:
                A[2 * k + i, col[g]] = 1.0
            else:
                c[2 * k + i] = np.log(fixed[g])
        off = e.rho * e.sigma1 * e.sigma2
        S[2 * k:2 * k + 2, 2 * k:2 * k + 2] = [[e.sigma1 ** 2, off], [off, e.sigma2 ** 2]]
    Si = np.linalg.inv(S)
    y = np.log(np.array([[e.f1, e.f2] for e in use])).ravel()
    w = np.ones(P)
    for _ in range(iterations):
        W = np.kron(np.diag(w), np.eye(2))
        theta = np.linalg.solve(A.T @ W @ Si @ A, A.T @ W @ Si @ (y - c))
        r = A @ theta + c - y
        d2 = np.array([r[2 * k:2 * k + 2] @ Si[2 * k:2 * k + 2, 2 * k:2 * k + 2] @ r[2 * k:2 * k + 2]
                       for k in range(P)])
        w = 1.0 / (1.0 + d2 / cauchy ** 2)
    W = np.kron(np.diag(w), np.eye(2))
    Hinv = np.linalg.inv(A.T @ W @ Si @ A)
    cov = Hinv * max(1.0, float(np.sum(w * d2)) / max(2 * P - G, 1))
    for nu in nuisances:
        J = np.zeros((2 * P, len(nu.index)))
        for k, e in enumerate(use):
            jac, keys = nu.jacobians[(e.name1, e.name2)]
            for j, key in enumerate(keys):
                J[2 * k:2 * k + 2, nu.index[key]] += jac[:, j]
        D = Hinv @ A.T @ W @ Si @ J
        cov = cov + D @ nu.cov @ D.T
    return {g: float(np.exp(theta[i])) for g, i in col.items()}, {g: float(np.sqrt(cov[i, i])) for g, i in col.items()}


@pytest.mark.parametrize("seed", range(5))
def test_fit_focals_agrees_with_the_dense_formulation(seed):
    rng = np.random.default_rng(seed)
    names = [f"{i:02d}" for i in range(12)]
    truth = dict(zip(names, rng.uniform(800, 2000, len(names))))
    est = []
    for a in names:
        for b in rng.choice([n for n in names if n != a], 3, replace=False):
            s1, s2 = rng.uniform(0.005, 0.05, 2)
            est.append(PairEstimate(a, str(b), 200, truth[a] * np.exp(rng.normal(0, s1)),
                                    truth[b] * np.exp(rng.normal(0, s2)), PairStatus.OK, 0.1, s1, s2, 1.0,
                                    float(rng.uniform(-0.6, 0.6)), rng.normal(0, 1e-3, (2, 4))))
    est[0].f1 *= 1.6  # a wrong pair: the IRLS weights matter
    group_of = {n: i for i, n in enumerate(names)}
    group_of[names[1]] = group_of[names[2]]  # a shared camera: both of a pair's images can be one unknown
    fixed = {group_of[names[5]]: truth[names[5]]}  # a prior
    pp = focal_fit.principal_point_nuisance(est, group_of, {n: (8.0, 5.0) for n in names})
    fit = focal_fit.fit_focals(est, group_of, fixed, [pp])
    focal, sigma = _dense_fit(est, group_of, fixed, [pp])
    assert fit.focal.keys() == focal.keys() and group_of[names[5]] not in focal
    for g in focal:
        assert fit.focal[g] == pytest.approx(focal[g], rel=1e-9)
        assert fit.sigma[g] == pytest.approx(sigma[g], rel=1e-7)
        assert np.isfinite(fit.sigma[g]) and fit.sigma[g] > 0


def test_a_nuisance_widens_sigma_by_its_propagated_variance():
    J = np.array([[0.02, 0.0, 0.0, 0.0], [0.0, 0.0, 0.01, 0.0]])  # d log f / d pp, per pixel
    est = [_estimate("a", "b", 1000.0, 1500.0, pp_jacobian=J)]
    group_of = {"a": 0, "b": 1}
    plain = focal_fit.fit_focals(est, group_of, {})
    pp = focal_fit.principal_point_nuisance(est, group_of, {"a": (10.0, 10.0), "b": (10.0, 10.0)})
    wide = focal_fit.fit_focals(est, group_of, {}, [pp])
    assert wide.focal == plain.focal
    # one pair: log f_a moves 1:1 with the pair's measurement, so its variance gains (0.02 * 10)^2
    assert wide.sigma[0] ** 2 == pytest.approx(plain.sigma[0] ** 2 + 0.2 ** 2, rel=1e-9)
    assert wide.sigma[1] ** 2 == pytest.approx(plain.sigma[1] ** 2 + 0.1 ** 2, rel=1e-9)
    assert wide.sigma_noise == plain.sigma_noise


def test_one_camera_is_shared():
    rng = np.random.default_rng(0)
    names = [f"{i:02d}.jpg" for i in range(8)]
    est = _noisy_pairs({n: 1400.0 for n in names}, 0.005, rng)
    groups, notes = camera_sharing.group_cameras(est, _images(names), CalibrationOptions())
    assert sorted(map(len, groups)) == [8] and notes[0].verdict is SharingVerdict.SHARED


def test_look_alike_cameras_are_not_merged():
    """Ten photos of one size at their own zoom (1500-2490 px) with wide, principal-point-like errors: the
    chi-square of a merge has no power there (the case that merged them before); their spread is no
    positive evidence."""
    rng = np.random.default_rng(1)
    names = [f"{i:02d}.jpg" for i in range(10)]
    focals = dict(zip(names, np.linspace(1500, 2490, 10)))
    est = _noisy_pairs(focals, 0.10, rng)
    groups, notes = camera_sharing.group_cameras(est, _images(names), CalibrationOptions())
    assert all(len(g) == 1 for g in groups), notes[0].text
    assert notes[0].verdict is SharingVerdict.SEPARATE


def test_a_merged_camera_reports_the_spread_its_images_own_sigmas_do_not_explain(monkeypatch):
    """Sixteen photos of one size through lenses 0.9 % apart (std of log f), each pair good to 0.3 %:
    the true spread is below `share_max_spread` with confidence, so they share one camera, and the
    shared focal is no better than their spread: every image's truth lies within 2 sigma of it."""
    rng = np.random.default_rng(5)
    names = [f"{i:02d}.jpg" for i in range(16)]
    log_f = rng.standard_normal(16)
    focals = dict(zip(names, 1400.0 * np.exp(0.009 * (log_f - log_f.mean()) / log_f.std())))
    est = _noisy_pairs(focals, 0.003, rng)
    groups, notes = camera_sharing.group_cameras(est, _images(names), CalibrationOptions())
    assert notes[0].verdict is SharingVerdict.SHARED and sorted(notes[0].members) == names, notes[0].text
    assert notes[0].excess_spread == pytest.approx(0.009, rel=0.3)
    monkeypatch.setattr(focal_lengths, "solve_pairs", lambda *a, **k: est)
    calib = focal_lengths.focal_lengths_from_pairs([], _images(names), CalibrationOptions(), seed=0)
    for n in names:
        im = calib.images[n]
        assert im.status is FocalStatus.OK and im.sigma >= notes[0].excess_spread
        assert abs(np.log(im.focal / focals[n])) <= 2 * im.sigma


@pytest.mark.parametrize("seed", range(4))
def test_look_alike_lenses_at_the_spread_bound_are_not_merged(seed):
    """Eleven photos of one size through lenses 1.8 % apart, each pair good to 0.3 % (like the lenses
    set, 2.1 %): a measured spread below `share_max_spread` is no positive evidence of one camera
    when a true spread above it would often measure as much."""
    rng = np.random.default_rng(10 + seed)
    names = [f"{i:02d}.jpg" for i in range(11)]
    log_f = rng.standard_normal(11)
    focals = dict(zip(names, 1400.0 * np.exp(0.018 * (log_f - log_f.mean()) / log_f.std())))
    groups, notes = camera_sharing.group_cameras(_noisy_pairs(focals, 0.003, rng), _images(names), CalibrationOptions())
    assert all(len(g) == 1 for g in groups) and notes[0].verdict is SharingVerdict.SEPARATE, notes[0].text


def test_two_images_share_only_when_tight():
    rng = np.random.default_rng(2)
    est = _noisy_pairs({"a": 1400.0, "b": 1400.0}, 0.005, rng)
    assert len(camera_sharing.group_cameras(est, _images(["a", "b"]), CalibrationOptions())[0]) == 1
    loose = [_estimate("a", "b", 1400.0, 1410.0, sigma=0.08)]
    assert len(camera_sharing.group_cameras(loose, _images(["a", "b"]), CalibrationOptions())[0]) == 2


def test_share_never_and_always():
    rng = np.random.default_rng(3)
    names = ["a", "b", "c"]
    est = _noisy_pairs({n: 1400.0 for n in names}, 0.005, rng)
    assert len(camera_sharing.group_cameras(est, _images(names), CalibrationOptions(share="never"))[0]) == 3
    far = _noisy_pairs({"a": 1000.0, "b": 2000.0, "c": 3000.0}, 0.005, rng)
    assert len(camera_sharing.group_cameras(far, _images(names), CalibrationOptions(share="always"))[0]) == 1


def test_calibrate_statuses_end_to_end_on_exact_pairs():
    """calibrate on a synthetic multi-view scene: every focal recovered, statuses honest, no NaN."""
    scene = synthetic.random_multi_view(np.random.default_rng(4), noise_px=0.3, n_points=1500)
    cams = scene.cameras
    pairs = []
    for i, a in enumerate(cams):
        for b in cams[i + 1:]:
            both = scene.visible[a.name] & scene.visible[b.name]
            if both.sum() >= 50:
                pairs.append(pair_focals.PairInput(a.name, b.name, scene.fundamental(a, b), scene.x[a.name][both],
                                                   scene.x[b.name][both]))
    images = {c.name: pair_focals.ImageInput(name=c.name, width=c.size[0], height=c.size[1], pp=tuple(c.K[:2, 2]))
              for c in cams}
    calib = focal_lengths.focal_lengths_from_pairs(pairs, images, CalibrationOptions(), seed=0)
    for c in cams:
        f = calib.images[c.name]
        assert f.focal is not None and np.isfinite(f.sigma) and f.sigma > 0
        if f.status is FocalStatus.OK:
            assert abs(np.log(f.focal / c.K[0, 0])) < max(2 * f.sigma, 0.01), (c.name, f)


def test_pooled_shared_focal_finds_one_cameras_focal_from_all_its_pairs():
    """Eight photos of one camera (exact F, principal points known): the focal that makes every E(f)
    have two equal singular values is the camera's."""
    scene = synthetic.random_multi_view(np.random.default_rng(6), focal_range=(1.2, 1.2), noise_px=0.3, n_points=1500)
    cams = scene.cameras
    pairs = []
    for i, a in enumerate(cams):
        for b in cams[i + 1:]:
            both = scene.visible[a.name] & scene.visible[b.name]
            if both.sum() >= 50:
                pairs.append(pair_focals.PairInput(a.name, b.name, scene.fundamental(a, b), scene.x[a.name][both],
                                                   scene.x[b.name][both]))
    images = {c.name: pair_focals.ImageInput(name=c.name, width=c.size[0], height=c.size[1], pp=tuple(c.K[:2, 2]))
              for c in cams}
    res = camera_sharing.pooled_shared_focal(pairs, images, set(images), CalibrationOptions(), seed=0)
    assert res is not None and res.num_pairs == len(pairs) >= 10
    assert abs(np.log(res.focal / cams[0].K[0, 0])) < 0.002 and res.sigma == pytest.approx(0.003)
    # two images' pairs are too few for it
    assert camera_sharing.pooled_shared_focal(pairs, images, {cams[0].name, cams[1].name}, CalibrationOptions(),
                                              seed=0) is None


# ------------------------------------------------------------------------------------- the seed


def _geometry(name1, name2, sc, ratio=0.1):
    idx = np.arange(len(sc.x1))
    return pairs.PairGeometry(name1, name2, sc.F, sc.x1, sc.x2, idx, idx, FitStats(len(idx)), ratio)


def test_seed_choice_prefers_known_focal_lengths_and_rejects_planar_pairs():
    rng = np.random.default_rng(5)
    a, b = synthetic.random_two_view(rng, n_points=400, noise_px=0.3), synthetic.random_two_view(rng, n_points=300,
                                                                                                  noise_px=0.3)
    geoms = [_geometry("a1", "a2", a), _geometry("b1", "b2", b), _geometry("c1", "c2", a, ratio=0.97)]
    focal = {"a1": a.f1, "a2": a.f2, "b1": b.f1, "b2": b.f2, "c1": a.f1, "c2": a.f2}
    pp = {"a1": a.pp1, "a2": a.pp2, "b1": b.pp1, "b2": b.pp2, "c1": a.pp1, "c2": a.pp2}
    choose = lambda focal_of: initial_pair.choose_seed(  # noqa: E731
        geoms, focal_of=focal_of, pp_of=pp.get, default_focal_of=lambda n: 1.2 * 1536, num_images=6,
        options=initial_pair.InitialPairOptions(), max_error=1.0)
    best = choose(focal.get)
    verdicts = {(c.name1, c.name2): c.verdict for c in best.candidates}
    assert verdicts[("c1", "c2")] is initial_pair.Verdict.PLANAR
    assert best.seed is not None and best.seed.verdict is initial_pair.Verdict.OK
    # its pose is the true one: the seed is built from E = K2^T F K1 with the known focal lengths
    sc = a if best.seed.name1 == "a1" else b
    assert np.degrees(np.arccos(np.clip((np.trace(best.seed.R.T @ sc.R) - 1) / 2, -1, 1))) < 1.0
    # an unknown focal halves a pair's score: with a's unknown, b wins whatever its points
    no_a = choose(lambda n: None if n.startswith("a") else focal[n])
    assert no_a.seed.name1 == "b1"
    scores = {(c.name1, c.name2): c.score for c in no_a.candidates}
    assert scores[("a1", "a2")] < {(c.name1, c.name2): c.score for c in best.candidates}[("a1", "a2")]


def test_evaluate_pair_reports_too_small_an_angle():
    sc = synthetic.random_two_view(np.random.default_rng(6), n_points=200)
    K1, K2 = geometry.intrinsics(sc.f1, sc.pp1), geometry.intrinsics(sc.f2, sc.pp2)
    idx = np.arange(len(sc.x1))
    cand = initial_pair.evaluate_pair("a", "b", sc.F, sc.x1, sc.x2, idx, idx, K1, K2, min_inliers=10,
                                      min_angle_deg=90.0, max_homography_ratio=0.9, max_error=1.0, h_ratio=0.0)
    assert cand.verdict is initial_pair.Verdict.SMALL_ANGLE and cand.score == 0.0
    assert "< 90.0 deg" in cand.verdict_text


def test_a_pair_with_no_pose_is_a_candidate_that_fails_not_a_crash(monkeypatch):
    """A rendered turntable's seed pair gave no pose and init crashed (SeedCandidate built without its
    verdict); now the pair is a failed candidate and the next one is tried."""
    from types import SimpleNamespace

    sc = synthetic.random_two_view(np.random.default_rng(6), n_points=200)
    K1, K2 = geometry.intrinsics(sc.f1, sc.pp1), geometry.intrinsics(sc.f2, sc.pp2)
    idx = np.arange(len(sc.x1))
    monkeypatch.setattr(initial_pair, "pose_from_fundamental", lambda *args: SimpleNamespace(ok=False))
    cand = initial_pair.evaluate_pair("a", "b", sc.F, sc.x1, sc.x2, idx, idx, K1, K2, min_inliers=10,
                                      min_angle_deg=1.0, max_homography_ratio=0.9, max_error=1.0, h_ratio=0.0)
    assert cand.verdict is initial_pair.Verdict.NO_POSE and cand.score == 0.0 and cand.R is None


def _pairs_with_excess(focals: dict[str, float], reported: float, excess: float, rng) -> list[PairEstimate]:
    """Every pair's log f off by its reported sigma and by a further `excess` the bootstrap does not see."""
    names = sorted(focals)
    out = []
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            la, lb = (np.log(focals[n]) + rng.normal(0, reported) + rng.normal(0, excess) for n in (a, b))
            out.append(_estimate(a, b, float(np.exp(la)), float(np.exp(lb)), sigma=reported, rho=0.0))
    return out


@pytest.mark.parametrize("excess", [0.0, 0.03])
def test_pair_misfit_finds_the_excess_and_its_sigma_covers(excess):
    """The Paule-Mandel variance: near the true excess (0 when the bootstraps tell the truth), and the
    fit's sigma then covers its error (2 sigma about 95 % of the time; without the misfit term the
    bootstraps' 1 % would leave a 3 % excess uncovered)."""
    focals = {f"im{i}": 800.0 + 90 * i for i in range(8)}
    group_of = {n: i for i, n in enumerate(sorted(focals))}
    taus, z, z_plain = [], [], []
    for seed in range(40):
        est = _pairs_with_excess(focals, 0.01, excess, np.random.default_rng(seed))
        fit = focal_fit.fit_focals(est, group_of, {}, misfit=True)
        plain = focal_fit.fit_focals(est, group_of, {})
        assert np.isfinite(fit.tau)
        taus.append(fit.tau)
        for n, g in group_of.items():
            z.append(abs(np.log(fit.focal[g] / focals[n])) / fit.sigma[g])
            z_plain.append(abs(np.log(plain.focal[g] / focals[n])) / plain.sigma[g])
    if excess == 0:
        assert np.median(taus) < 0.004, np.median(taus)
    else:
        assert 0.6 * excess < np.median(taus) < 1.4 * excess, np.median(taus)
        assert np.mean(np.array(z_plain) <= 2) < 0.85  # the bootstraps alone do not cover it
    assert np.mean(np.array(z) <= 2) >= 0.88, np.mean(np.array(z) <= 2)


def test_pair_misfit_does_not_count_the_nuisances_twice():
    """Principal points 1 % off move each pair's focal lengths through its own Jacobian, so the pairs
    disagree beyond their bootstraps. Given the nuisance, the misfit finds no excess (the nuisance's
    sigma already covers it) and the sigma still covers the error; without it, the misfit sees it."""
    focals = {f"im{i}": 800.0 + 90 * i for i in range(8)}
    names = sorted(focals)
    group_of = {n: i for i, n in enumerate(names)}
    nu_sigma, taus, taus_blind, z = 0.01, [], [], []
    for seed in range(40):
        rng = np.random.default_rng(seed)
        offset = {n: rng.normal(0, nu_sigma) for n in names}  # one error per image, shared by its pairs
        est, jac = [], {}
        for i, a in enumerate(names):
            for b in names[i + 1:]:
                J = rng.normal(0, 1.5, (2, 2))
                la, lb = np.log([focals[a], focals[b]]) + J @ [offset[a], offset[b]] + rng.normal(0, 0.005, 2)
                est.append(_estimate(a, b, float(np.exp(la)), float(np.exp(lb)), sigma=0.005, rho=0.0))
                jac[(a, b)] = (J, [group_of[a], group_of[b]])
        nuisance = focal_fit.Nuisance(jac, np.eye(len(names)) * nu_sigma ** 2, {g: g for g in group_of.values()})
        fit = focal_fit.fit_focals(est, group_of, {}, nuisances=[nuisance], misfit=True)
        taus.append(fit.tau)
        taus_blind.append(focal_fit.fit_focals(est, group_of, {}, misfit=True).tau)
        z += [abs(np.log(fit.focal[g] / focals[n])) / fit.sigma[g] for n, g in group_of.items()]
    assert np.isfinite(taus).all() and np.isfinite(z).all()
    assert np.median(taus) < 0.004, np.median(taus)
    assert np.median(taus_blind) > 0.008, np.median(taus_blind)
    assert np.mean(np.array(z) <= 2) >= 0.9, np.mean(np.array(z) <= 2)

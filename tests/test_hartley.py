"""Hartley's solver against synthetic ground truth, Bougnoux's formula, and bad input."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from colmap_hartley.solver import hartley, synthetic
from colmap_hartley.solver.bougnoux import bougnoux_batch
from colmap_hartley.solver.pose import calibrated_relative_pose, fundamental_8point, uncalibrated_relative_pose

EXACT = 1e-9  # relative tolerance on noise-free data
SEEDS = range(40)


def scenes(kind, seeds=SEEDS, **kw):
    for seed in seeds:
        yield seed, synthetic.random_two_view(np.random.default_rng(seed), kind=kind, **kw)


def rel(a, b):
    return abs(a / b - 1.0)


@pytest.mark.parametrize("seed", SEEDS)
def test_focal_lengths_exact_on_noise_free_F(seed):
    sc = synthetic.random_two_view(np.random.default_rng(seed))
    res = hartley.focal_lengths(sc.F, sc.pp1, sc.pp2)
    assert res.ok, res
    assert rel(res.f1, sc.f1) < EXACT and rel(res.f2, sc.f2) < EXACT
    assert 0.0 < res.conditioning <= 1.0


def test_covers_the_focal_and_image_range():
    """The configurations tested span 0.4x-4x the width, several image sizes, off-centre principal points."""
    sc = [s for _, s in scenes("general", range(200))]
    ratios = [s.f1 / s.size1[0] for s in sc]
    assert min(ratios) < 0.5 and max(ratios) > 3.0
    assert len({s.size1 for s in sc}) >= 4
    offsets = [np.abs(s.pp1 - np.array(s.size1) / 2).max() / max(s.size1) for s in sc]
    assert max(offsets) > 0.05


@pytest.mark.parametrize("seed", range(20))
def test_uncalibrated_relative_pose_exact(seed):
    sc = synthetic.random_two_view(np.random.default_rng(1000 + seed), n_points=60)
    pose = uncalibrated_relative_pose(sc.x1, sc.x2, sc.pp1, sc.pp2)
    assert pose.ok, pose.status
    assert rel(pose.f1, sc.f1) < EXACT and rel(pose.f2, sc.f2) < EXACT
    assert np.abs(pose.R - sc.R).max() < EXACT
    assert np.isclose(np.linalg.norm(pose.t), 1.0) and np.abs(pose.t - sc.t).max() < EXACT
    err = np.linalg.norm(pose.points3D - sc.points3D, axis=1) / np.linalg.norm(sc.points3D, axis=1)
    assert err.max() < EXACT
    assert pose.in_front.all()


def test_agrees_with_bougnoux_on_exact_and_noisy_F():
    """Hartley's algebra and Bougnoux's formula are two formulations of one function of F: they must
    agree on any rank-2 F, noisy or not, wherever both are defined."""
    Fs, pp1s, pp2s = [], [], []
    for _seed, sc in scenes("general", range(300), n_points=40, noise_px=1.0):
        Fs += [sc.F, fundamental_8point(sc.x1, sc.x2)]
        pp1s += [sc.pp1] * 2
        pp2s += [sc.pp2] * 2
    F, pp1, pp2 = np.array(Fs), np.array(pp1s), np.array(pp2s)
    f1, f2, status, _ = hartley.focal_lengths_batch(F, pp1, pp2)
    b1, b2 = bougnoux_batch(F, pp1, pp2)
    both = (status == 0) & np.isfinite(b1) & np.isfinite(b2)
    assert both.sum() > 450  # most pairs, including noisy ones, have real focal lengths
    np.testing.assert_allclose(f1[both], b1[both], rtol=1e-8)
    np.testing.assert_allclose(f2[both], b2[both], rtol=1e-8)
    # Where Bougnoux has f^2 <= 0 Hartley must not claim a focal length either.
    assert not np.any((status == 0) & ~(np.isfinite(b1) & np.isfinite(b2)))


@pytest.mark.parametrize("kind", ["axes_intersect", "parallel_axes", "forward"])
def test_degenerate_configurations_never_ok(kind):
    for seed, sc in scenes(kind, range(100)):
        res = hartley.focal_lengths(sc.F, sc.pp1, sc.pp2)
        assert not res.ok, (seed, res)
        assert res.status == "degenerate: optical axes coplanar"
        assert np.isnan(res.f1) and np.isnan(res.f2)
        assert np.isfinite(res.conditioning) and res.conditioning < 1e-9
        pose = uncalibrated_relative_pose(sc.x1, sc.x2, sc.pp1, sc.pp2)
        assert not pose.ok and pose.R is None


def test_conditioning_falls_to_zero_as_axes_meet():
    """Camera 2 turns from an oblique view towards camera 1's optical axis: conditioning -> 0."""
    K = synthetic.intrinsics(1200.0, np.array([640.0, 480.0]))
    C2 = np.array([4.0, 0.0, 0.0])
    conds = []
    for offset in [2.0, 1.0, 0.5, 0.1, 0.01, 0.0]:
        R = synthetic.aimed_camera(C2, np.array([0.0, offset, 10.0]))
        F = synthetic.fundamental_from_pose(K, K, R, -R @ C2)
        conds.append(hartley.focal_lengths(F, K[:2, 2], K[:2, 2]).conditioning)
    assert all(a > b for a, b in zip(conds, conds[1:]))
    assert conds[-1] < 1e-12


def test_batch_equals_single_calls():
    rng = np.random.default_rng(7)
    items = [synthetic.random_two_view(rng, kind=k) for k in synthetic.KINDS for _ in range(10)]
    F = np.array([s.F for s in items])
    pp1, pp2 = np.array([s.pp1 for s in items]), np.array([s.pp2 for s in items])
    f1, f2, status, cond = hartley.focal_lengths_batch(F, pp1, pp2)
    for i, s in enumerate(items):
        one = hartley.focal_lengths(s.F, s.pp1, s.pp2)
        assert one.status == hartley.STATUS_NAMES[int(status[i])]
        np.testing.assert_array_equal([one.f1, one.f2, one.conditioning], [f1[i], f2[i], cond[i]])


def test_batch_spanning_chunks_matches_per_item():
    rng = np.random.default_rng(3)
    items = [synthetic.random_two_view(rng, n_points=8) for _ in range(50)]
    F = np.array([s.F for s in items] * 200)  # 10,000 > one chunk
    pp1 = np.array([s.pp1 for s in items] * 200)
    pp2 = np.array([s.pp2 for s in items] * 200)
    f1, f2, status, _ = hartley.focal_lengths_batch(F, pp1, pp2)
    truth = np.array([s.f1 for s in items] * 200)
    assert np.all(status == 0)
    np.testing.assert_allclose(f1, truth, rtol=EXACT)


@pytest.mark.parametrize("factor", [1e-12, -1.0, 1e12])
def test_invariant_to_the_scale_and_sign_of_F(factor):
    sc = synthetic.random_two_view(np.random.default_rng(11))
    res = hartley.focal_lengths(sc.F * factor, sc.pp1, sc.pp2)
    assert res.ok and rel(res.f1, sc.f1) < EXACT and rel(res.f2, sc.f2) < EXACT


def test_refinement_pass_changes_nothing_on_exact_data_but_round_off():
    sc = synthetic.random_two_view(np.random.default_rng(5))
    a = hartley.focal_lengths(sc.F, sc.pp1, sc.pp2, refine=True)
    b = hartley.focal_lengths(sc.F, sc.pp1, sc.pp2, refine=False)
    assert rel(a.f1, b.f1) < EXACT and rel(a.f1, sc.f1) < EXACT


def test_paper_experiment_noise_free():
    sc = synthetic.paper_scene(np.random.default_rng(0))
    pose = uncalibrated_relative_pose(sc.x1, sc.x2, sc.pp1, sc.pp2)
    assert pose.ok
    assert rel(pose.f1, 1003.0) < EXACT and rel(pose.f2, 1003.0) < EXACT
    err = np.linalg.norm(pose.points3D - sc.points3D, axis=1) / np.linalg.norm(sc.points3D, axis=1)
    assert err.max() < 1e-4  # the paper: "within one part in 10^4"; we are at round-off


def test_calibrated_relative_pose_section_2_3():
    sc = synthetic.random_two_view(np.random.default_rng(21), n_points=50)
    pose = calibrated_relative_pose(sc.x1, sc.x2, sc.K1, sc.K2)
    assert pose.ok
    assert np.abs(pose.R - sc.R).max() < EXACT and np.abs(pose.t - sc.t).max() < EXACT
    assert np.abs(pose.points3D - sc.points3D).max() < 1e-8 * np.abs(sc.points3D).max()


def test_noisy_matches_give_close_focal_lengths():
    errs = []
    for _seed, sc in scenes("general", range(100), n_points=200, noise_px=0.5, focal_range=(0.6, 2.0)):
        pose = uncalibrated_relative_pose(sc.x1, sc.x2, sc.pp1, sc.pp2)
        if pose.ok and pose.conditioning > 0.1:
            errs.append(max(rel(pose.f1, sc.f1), rel(pose.f2, sc.f2)))
    assert len(errs) > 30
    assert np.median(errs) < 0.05


BAD_F = {
    "nan": np.full((3, 3), np.nan),
    "inf": np.array([[np.inf, 0, 0], [0, 1, 0], [0, 0, 1.0]]),
    "zero": np.zeros((3, 3)),
    "identity (rank 3)": np.eye(3),
    "random (rank 3)": np.random.default_rng(0).normal(size=(3, 3)),
    "rank 1": np.outer([1.0, 2.0, 3.0], [3.0, -1.0, 2.0]),
}


@pytest.mark.parametrize("name", list(BAD_F))
def test_bad_matrices_give_a_status(name):
    res = hartley.focal_lengths(BAD_F[name], [320.0, 240.0], [320.0, 240.0])
    assert not res.ok
    assert np.isfinite(res.conditioning)
    if name != "rank 1":
        assert res.status == "invalid input"


def test_bad_principal_points_give_a_status():
    sc = synthetic.random_two_view(np.random.default_rng(1))
    assert hartley.focal_lengths(sc.F, [np.nan, 0.0], sc.pp2).status == "invalid input"
    assert hartley.focal_lengths(sc.F, sc.pp1, sc.pp2, scale=0.0).status == "invalid input"


def test_wrong_shapes_raise_value_error():
    with pytest.raises(ValueError, match="shape"):
        hartley.focal_lengths(np.eye(2), [0, 0], [0, 0])
    with pytest.raises(ValueError, match="shape"):
        hartley.focal_lengths_batch(np.zeros((4, 3, 3)), np.zeros((3, 2)), [0, 0])


def test_too_few_matches_give_a_status():
    pose = uncalibrated_relative_pose(np.zeros((5, 2)), np.zeros((5, 2)), [0, 0], [0, 0])
    assert pose.status == "invalid input" and pose.R is None


finite_or_not = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=64),
    st.floats(min_value=-1e-300, max_value=1e-300),
    st.floats(min_value=-1e300, max_value=1e300),
)


@settings(max_examples=300, deadline=None)
@given(F=arrays(np.float64, (3, 3), elements=finite_or_not),
       pp=arrays(np.float64, (2, 2), elements=st.floats(-1e4, 1e4)))
def test_property_any_matrix_gives_status_never_nan_with_ok(F, pp):
    res = hartley.focal_lengths(F, pp[0], pp[1])
    assert res.status in hartley.STATUS_NAMES.values()
    assert np.isfinite(res.conditioning)
    if res.ok:
        assert np.isfinite(res.f1) and np.isfinite(res.f2) and res.f1 > 0 and res.f2 > 0
    else:
        assert np.isnan(res.f1) and np.isnan(res.f2)


@settings(max_examples=200, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), log_scale=st.floats(-200, 200))
def test_property_rank2_matrices_at_any_scale(seed, log_scale):
    rng = np.random.default_rng(seed)
    u, _, vt = np.linalg.svd(rng.normal(size=(3, 3)))
    F = u @ np.diag([1.0, rng.uniform(0.01, 1.0), 0.0]) @ vt * 10.0**log_scale
    res = hartley.focal_lengths(F, rng.uniform(0, 2000, 2), rng.uniform(0, 2000, 2))
    assert res.status in hartley.STATUS_NAMES.values()
    if res.ok:
        assert np.isfinite(res.f1) and np.isfinite(res.f2) and res.f1 > 0 and res.f2 > 0

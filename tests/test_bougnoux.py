"""Bougnoux's closed form on exact synthetic fundamental matrices built here (independent of synthetic.py)."""

import numpy as np
import pytest

from colmap_hartley.solver.bougnoux import bougnoux_batch, bougnoux_focal_lengths, bougnoux_squared_batch


def _skew(v):
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _rotation(rng, max_deg=None):
    """Random rotation (uniform, or of angle <= max_deg about a random axis)."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = rng.uniform(0, np.pi) if max_deg is None else np.deg2rad(rng.uniform(-max_deg, max_deg))
    K = _skew(axis)
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def _K(f, pp):
    return np.array([[f, 0.0, pp[0]], [0.0, f, pp[1]], [0.0, 0.0, 1.0]])


def _fundamental(f1, f2, pp1, pp2, R, t):
    """F with x2^T F x1 = 0 for cameras K1 [I|0] and K2 [R|t] (cam2_from_cam1)."""
    return np.linalg.inv(_K(f2, pp2)).T @ _skew(t) @ R @ np.linalg.inv(_K(f1, pp1))


def _case(rng):
    width = rng.uniform(320, 6000)
    height = width * rng.uniform(0.5, 1.0)
    f1, f2 = rng.uniform(0.4, 4.0, size=2) * width
    pp1 = np.array([width, height]) / 2 + rng.normal(0, 0.02 * width, 2)
    pp2 = np.array([width, height]) / 2 + rng.normal(0, 0.02 * width, 2)
    R = _rotation(rng)
    t = rng.normal(size=3)
    F = _fundamental(f1, f2, pp1, pp2, R, t) * rng.choice([-1.0, 1.0]) * 10 ** rng.uniform(-6, 6)
    return F, f1, f2, pp1, pp2


def test_exact_recovery_wide_focal_range():
    rng = np.random.default_rng(20240601)
    worst = 0.0
    for _ in range(500):
        F, f1, f2, pp1, pp2 = _case(rng)
        g1, g2 = bougnoux_focal_lengths(F, pp1, pp2)
        worst = max(worst, abs(g1 / f1 - 1), abs(g2 / f2 - 1))
    assert worst < 1e-9


def test_realistic_forward_facing_pair():
    # Camera 2 displaced sideways and turned back towards the scene by a few tens of degrees, as in practice.
    rng = np.random.default_rng(7)
    for f1, f2 in [(0.4 * 1000, 4.0 * 1000), (1200.0, 1200.0), (3000.0, 700.0)]:
        R = _rotation(rng, max_deg=30)
        t = np.array([-1.0, 0.2, 0.1])
        pp1, pp2 = np.array([500.0, 375.0]), np.array([512.5, 380.0])
        F = _fundamental(f1, f2, pp1, pp2, R, t)
        g1, g2 = bougnoux_focal_lengths(F, pp1, pp2)
        assert g1 == pytest.approx(f1, rel=1e-9)
        assert g2 == pytest.approx(f2, rel=1e-9)


def test_batch_matches_single_and_per_row_principal_points():
    rng = np.random.default_rng(3)
    cases = [_case(rng) for _ in range(64)]
    F = np.stack([c[0] for c in cases])
    pp1 = np.stack([c[3] for c in cases])
    pp2 = np.stack([c[4] for c in cases])
    f1, f2 = bougnoux_batch(F, pp1, pp2)
    assert f1.shape == f2.shape == (64,)
    for i, (Fi, t1, t2, p1, p2) in enumerate(cases):
        g1, g2 = bougnoux_focal_lengths(Fi, p1, p2)
        assert f1[i] == pytest.approx(g1, rel=1e-12)
        assert f2[i] == pytest.approx(g2, rel=1e-12)
        assert f1[i] == pytest.approx(t1, rel=1e-9)
        assert f2[i] == pytest.approx(t2, rel=1e-9)


def test_shared_principal_point_broadcasts():
    rng = np.random.default_rng(11)
    pp = np.array([640.0, 360.0])
    Fs, truth = [], []
    for _ in range(10):
        f1, f2 = rng.uniform(500, 3000, 2)
        Fs.append(_fundamental(f1, f2, pp, pp, _rotation(rng), rng.normal(size=3)))
        truth.append((f1, f2))
    f1, f2 = bougnoux_batch(np.stack(Fs), pp, pp)
    np.testing.assert_allclose(np.c_[f1, f2], np.array(truth), rtol=1e-9)


def test_transpose_swaps_the_cameras():
    rng = np.random.default_rng(5)
    F, f1, f2, pp1, pp2 = _case(rng)
    g2, g1 = bougnoux_focal_lengths(F.T, pp2, pp1)
    assert g1 == pytest.approx(f1, rel=1e-9)
    assert g2 == pytest.approx(f2, rel=1e-9)


def test_intersecting_optical_axes_give_no_focal():
    # Camera 2 looks exactly at a point on camera 1's optical axis: p2^T F p1 = 0, focal undetermined.
    f1, f2 = 1000.0, 1500.0
    pp1, pp2 = np.array([400.0, 300.0]), np.array([400.0, 300.0])
    target = np.array([0.0, 0.0, 10.0])
    C2 = np.array([3.0, 1.0, 1.0])
    z = (target - C2) / np.linalg.norm(target - C2)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: camera 2 axes in camera-1 coordinates
    t = -R @ C2
    F = _fundamental(f1, f2, pp1, pp2, R, t)
    # Numerators and denominators both vanish (0/0): what comes back is rounding noise, not the focal.
    g1, g2 = bougnoux_focal_lengths(F, pp1, pp2)
    for g, f in ((g1, f1), (g2, f2)):
        assert np.isnan(g) or abs(g / f - 1) > 1e-2
    # Moving the target 1e-6 off the axis (exact data) makes them determined again.
    target = np.array([1e-3, 0.0, 10.0])
    z = (target - C2) / np.linalg.norm(target - C2)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    R2 = np.stack([x, np.cross(z, x), z])
    g1, g2 = bougnoux_focal_lengths(_fundamental(f1, f2, pp1, pp2, R2, -R2 @ C2), pp1, pp2)
    assert g1 == pytest.approx(f1, rel=1e-6)
    assert g2 == pytest.approx(f2, rel=1e-6)


def test_negative_square_gives_nan():
    rng = np.random.default_rng(13)
    found = 0
    for _ in range(200):
        F, f1, f2, pp1, pp2 = _case(rng)
        # A badly wrong principal point often makes f^2 negative.
        wrong1 = pp1 + rng.normal(0, 2 * f1, 2)
        wrong2 = pp2 + rng.normal(0, 2 * f2, 2)
        s1, s2 = bougnoux_squared_batch(F[None], wrong1, wrong2)
        g1, g2 = bougnoux_focal_lengths(F, wrong1, wrong2)
        if s1[0] <= 0:
            assert np.isnan(g1)
            found += 1
        else:
            assert g1 == pytest.approx(np.sqrt(s1[0]))
        if s2[0] <= 0:
            assert np.isnan(g2)
        else:
            assert g2 == pytest.approx(np.sqrt(s2[0]))
    assert found > 0


def test_scale_and_sign_invariance():
    rng = np.random.default_rng(17)
    F, f1, f2, pp1, pp2 = _case(rng)
    ref = bougnoux_focal_lengths(F, pp1, pp2)
    for k in (-1.0, 1e-8, 3.5e7):
        np.testing.assert_allclose(bougnoux_focal_lengths(k * F, pp1, pp2), ref, rtol=1e-12)


def test_invalid_input():
    pp = np.array([100.0, 100.0])
    assert all(np.isnan(bougnoux_focal_lengths(np.zeros((3, 3)), pp, pp)))
    bad = np.eye(3)
    bad[0, 0] = np.nan
    assert all(np.isnan(bougnoux_focal_lengths(bad, pp, pp)))
    f1, f2 = bougnoux_batch(np.stack([np.full((3, 3), np.inf), np.zeros((3, 3))]), pp, pp)
    assert np.isnan(f1).all() and np.isnan(f2).all()
    with pytest.raises(ValueError):
        bougnoux_focal_lengths(np.eye(4), pp, pp)
    with pytest.raises(ValueError):
        bougnoux_batch(np.eye(3), pp, pp)
    with pytest.raises(ValueError):
        bougnoux_batch(np.zeros((2, 3, 3)), np.zeros((3, 2)), pp)


def test_rank_enforcement_on_a_slightly_full_rank_matrix():
    rng = np.random.default_rng(19)
    F, f1, f2, pp1, pp2 = _case(rng)
    # Perturb towards full rank in a well-scaled frame (pixel F has entries ~1/f^2 .. 1, where a tiny
    # relative perturbation is amplified by ~f^2).
    s = 1000.0
    T1, T2 = _K(s, pp1), _K(s, pp2)
    Fn = T2.T @ F @ T1
    U, S, Vt = np.linalg.svd(Fn)
    S[2] = 1e-10 * S[0]
    Fp = np.linalg.inv(T2).T @ ((U * S) @ Vt) @ np.linalg.inv(T1)
    g1, g2 = bougnoux_focal_lengths(Fp, pp1, pp2)
    assert g1 == pytest.approx(f1, rel=1e-6)
    assert g2 == pytest.approx(f2, rel=1e-6)


def test_agrees_with_poselib():
    poselib = pytest.importorskip("poselib")
    rng = np.random.default_rng(23)
    for _ in range(20):
        F, f1, f2, pp1, pp2 = _case(rng)
        c1, c2 = poselib.focals_from_fundamental(F, pp1, pp2)
        g1, g2 = bougnoux_focal_lengths(F, pp1, pp2)
        assert g1 == pytest.approx(c1.focal(), rel=1e-6)
        assert g2 == pytest.approx(c2.focal(), rel=1e-6)

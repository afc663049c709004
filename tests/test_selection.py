"""Model selection after mapping (camera sharing, principal points) on small synthetic models with exact
truth and Gaussian noise; about 20 s."""

import dataclasses
import math

import numpy as np
import pycolmap
import pytest

from colmap_hartley.selection import refine as refine_module
from colmap_hartley.selection.camera_sharing import select_cameras
from colmap_hartley.selection.cameras import reassign_cameras, split_cameras
from colmap_hartley.selection.decisions import Choice, DecisionKind
from colmap_hartley.selection.mapper import MapperRun, ModelSize
from colmap_hartley.selection.observations import TrimStats, observations, residuals, trim_outliers
from colmap_hartley.selection.options import SelectionOptions
from colmap_hartley.selection.principal_points import select_principal_points
from colmap_hartley.selection.refine import Fit, intrinsic_covariance, refine
from colmap_hartley.selection.stage import Selection, SelectionStage, Staged
from colmap_hartley.selection.statistics import nested_test

OPTIONS = SelectionOptions()

W, H = 1024, 768


def _look_at(centre, target, rng, jitter_deg=3.0):
    z = target - centre
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: camera axes in world
    a = np.radians(rng.normal(0, jitter_deg, 3))
    Rj = pycolmap.Rotation3d(np.array([math.sin(a[0] / 2), math.sin(a[1] / 2), math.sin(a[2] / 2),
                                       1.0])).matrix()  # small random rotation (quaternion xyzw, normalised)
    R = Rj @ R
    return R, -R @ centre


def synthetic(focals, *, pps=None, shared=True, noise=0.3, n_points=700, seed=0, k=0.0, model_focal=None,
              outliers=0.0, outlier_px=(1.5, 4.0), outlier_set=None, smooth_px=0.0, aspect=0.0):
    """A model of len(focals) views of a box of points; observations = exact projections + noise.
    `shared`: the model gives all images ONE camera (started at `model_focal`, default the median);
    otherwise one camera each at its true focal. Principal points: `pps` (true) but every model
    camera starts at the image centre. A fraction `outliers` of the observations is moved by
    `outlier_px` (uniform range) in a random direction; their (image_id, point2D index) go into
    `outlier_set` when given. `smooth_px`: every image's observations also move by a smooth field of
    the scene point (amplitude `smooth_px` px, its own per image): errors that neighbouring points share.
    `aspect`: every image's rows are scaled by its own 1 + N(0, `aspect`) (a resize that is not the same
    across and down)."""
    rng = np.random.default_rng(seed)
    n = len(focals)
    pps = pps if pps is not None else [(W / 2, H / 2)] * n
    X = rng.uniform([-2, -1.5, -1], [2, 1.5, 1], (n_points, 3))
    angles = np.linspace(-0.6, 0.6, n)
    poses = []
    for a in angles:
        c = np.array([7 * math.sin(a), rng.normal(0, 0.4), -7 * math.cos(a)])
        poses.append(_look_at(c, rng.normal(0, 0.3, 3), rng))
    true_cams = [pycolmap.Camera(model="SIMPLE_RADIAL", width=W, height=H, params=[f, pp[0], pp[1], k])
                 for f, pp in zip(focals, pps)]
    rec = pycolmap.Reconstruction()
    f0 = model_focal if model_focal is not None else float(np.median(focals))
    if shared:
        rec.add_camera_with_trivial_rig(pycolmap.Camera(model="SIMPLE_RADIAL", width=W, height=H,
                                                        params=[f0, W / 2, H / 2, k], camera_id=1))
    else:
        for i, f in enumerate(focals):
            rec.add_camera_with_trivial_rig(pycolmap.Camera(model="SIMPLE_RADIAL", width=W, height=H,
                                                            params=[f, W / 2, H / 2, k], camera_id=i + 1))
    obs_idx = [{} for _ in range(n)]
    for i, ((R, t), cam) in enumerate(zip(poses, true_cams)):
        Xc = X @ R.T + t
        uv = np.asarray(cam.img_from_cam(Xc, check_cheirality=False))
        uv += rng.normal(0, noise, uv.shape)
        if smooth_px:
            freq, phase = rng.normal(0, 1.0, (2, 3)), rng.uniform(0, 2 * math.pi, 2)
            uv += smooth_px * np.sin(X @ freq.T + phase)
        if aspect:  # its own pixel aspect ratio: rows scaled by 1 + N(0, aspect) about the principal point
            uv[:, 1] = cam.principal_point_y + (uv[:, 1] - cam.principal_point_y) * (1 + rng.normal(0, aspect))
        bad = rng.random(len(uv)) < outliers
        phi = rng.uniform(0, 2 * math.pi, len(uv))
        uv += (bad * rng.uniform(*outlier_px, len(uv)))[:, None] * np.stack([np.cos(phi), np.sin(phi)], 1)
        ok = (Xc[:, 2] > 0) & (uv[:, 0] > 0) & (uv[:, 0] < W) & (uv[:, 1] > 0) & (uv[:, 1] < H)
        kps = uv[ok]
        if outlier_set is not None:
            outlier_set.update((i + 1, j) for j, b in enumerate(bad[ok]) if b)
        cid = 1 if shared else i + 1
        frame = pycolmap.Frame()
        frame.frame_id = i + 1
        frame.rig_id = cid
        frame.add_data_id(pycolmap.data_t(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, cid), i + 1))
        rec.add_frame(frame)
        im = pycolmap.Image(name=f"{i:04d}.png", keypoints=kps, camera_id=cid, image_id=i + 1)
        im.frame_id = i + 1
        rec.add_image(im)
        rec.frames[i + 1].rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(R), t)
        rec.register_frame(i + 1)
        for j, p in enumerate(np.flatnonzero(ok)):
            obs_idx[i][p] = j
    for p in range(n_points):
        els = [pycolmap.TrackElement(i + 1, obs_idx[i][p]) for i in range(n) if p in obs_idx[i]]
        if len(els) >= 2:
            rec.add_point3D(X[p], pycolmap.Track(els))
    return rec


def focal_errors(rec, focals):
    return np.array([rec.cameras[rec.images[i + 1].camera_id].params[0] / f - 1 for i, f in enumerate(focals)])


@pytest.fixture(autouse=True)
def quiet():
    pycolmap.logging.minloglevel = 2


def test_split_and_merge_keep_the_model():
    rec = synthetic([1100.0] * 5, noise=0.0)
    obs = observations(rec)
    r0 = residuals(rec, obs)
    sp = split_cameras(rec)
    assert sp.num_cameras() == 5 and sp.num_rigs() == 5 and sp.num_reg_images() == 5
    assert sp.num_points3D() == rec.num_points3D()
    assert np.nanmax(np.abs(residuals(sp, obs) - r0)) < 1e-9
    # cameras re-numbered (the database's new ids after a split) keep the model too
    ids = {i: 100 + i for i in sp.images}
    renamed = reassign_cameras(sp, {100 + i: sp.cameras[sp.images[i].camera_id] for i in sp.images}, ids)
    assert sorted(renamed.cameras) == [101, 102, 103, 104, 105]
    assert np.nanmax(np.abs(residuals(renamed, obs) - r0)) < 1e-9


def test_nested_test_numbers():
    small = Fit("a", None, rss=1100.0, num_observations=1000, num_intrinsics=2, num_structure=900, seconds=0,
                usable=True)
    large = Fit("b", None, rss=1000.0, num_observations=1000, num_intrinsics=12, num_structure=900, seconds=0,
                usable=True)
    t = nested_test(small, large, alpha=OPTIONS.alpha)
    assert large.dof == 2000 - 900 - 12
    s2 = 1000.0 / large.dof
    assert t.F == pytest.approx((100.0 / 10) / s2)
    assert t.delta_bic == pytest.approx(100.0 / s2 - 10 * math.log(2000))
    with pytest.raises(ValueError):
        nested_test(large, small, alpha=OPTIONS.alpha)


@pytest.mark.parametrize("rss, observations, structure", [(0.0, 40, 60), (5.0, 20, 60), (0.0, 0, 0)])
def test_nested_test_without_residual_freedom_prefers_nothing(rss, observations, structure):
    """A model as small as its parameters (identical photos, a few points: seen on the bench as a
    ZeroDivisionError and a math domain error) gives no evidence for the larger model, and no NaN."""
    small = Fit("a", None, rss=rss + 3.0, num_observations=observations, num_intrinsics=1,
                num_structure=structure, seconds=0, usable=True)
    large = Fit("b", None, rss=rss, num_observations=observations, num_intrinsics=3, num_structure=structure,
                seconds=0, usable=True)
    t = nested_test(small, large, alpha=OPTIONS.alpha)
    assert not t.significant and not t.prefers_large and t.p_value == 1.0
    assert all(math.isfinite(v) for v in (t.F, t.chi2, t.rms_small_px, t.rms_large_px))


def test_one_camera_stays_shared():
    focals = [1200.0] * 7
    rec = synthetic(focals, noise=0.3)
    fit, dec = select_cameras(rec, OPTIONS, num_threads=1)
    out = fit.rec
    assert dec[0].choice is Choice.KEEP_SHARED, dec[0].why
    assert dec[0].stats.test.F < 3
    assert out.num_cameras() == 1
    assert np.all(np.abs(focal_errors(out, focals)) < 0.01)


def test_wrong_merge_is_split():
    focals = [1000.0, 1080.0, 1160.0, 1240.0, 1320.0, 1400.0, 1480.0]
    rec = synthetic(focals, noise=0.3)
    rec = refine(rec, "merged", obs=observations(rec), options=OPTIONS, num_threads=1).rec  # after its BA
    assert np.max(np.abs(focal_errors(rec, focals))) > 0.1
    fit, dec = select_cameras(rec, OPTIONS, num_threads=1)
    out = fit.rec
    d = dec[0]
    assert d.choice is Choice.SPLIT, d.why
    assert d.stats.test.significant and d.stats.test.bic_prefers_large and d.stats.images_changed >= 3
    assert out.num_cameras() == len(focals)
    assert np.all(np.abs(focal_errors(out, focals)) < 0.01)
    rec_dict = d.to_json()
    assert rec_dict["choice"] == "split" and "F" in rec_dict["stats"] and "per_image" in rec_dict["stats"]


def test_principal_point_freed_only_when_off_centre():
    focals = [1150.0] * 6
    rng = np.random.default_rng(3)
    pps = [(W / 2 + rng.uniform(-120, 120), H / 2 + rng.uniform(-90, 90)) for _ in focals]
    pps[0] = (W / 2 + 2.0, H / 2 - 1.0)  # this one is at the centre (2 px)
    rec = synthetic(focals, pps=pps, shared=False, noise=0.3)
    obs = observations(rec)
    fixed = refine(rec, "fixed", obs=obs, options=OPTIONS, num_threads=1)
    fit, d = select_principal_points(fixed, OPTIONS, num_threads=1, obs=obs)
    out = fit.rec
    assert d.choice is Choice.PP_FREE and d.freed
    per = {c.camera_id: c for c in d.stats.per_camera}
    # camera 1 (2 px off) is not material on its own, but determined: freed with the others
    assert not per[1].material and per[1].free, per[1].why
    assert sum(c.material for c in per.values()) >= 3, d.why
    for cid, cam in out.cameras.items():
        true = pps[cid - 1]
        assert math.hypot(cam.principal_point_x - true[0], cam.principal_point_y - true[1]) < 5
    assert np.all(np.abs(focal_errors(out, focals)) < 0.01)


@pytest.mark.parametrize("shift", [(150.0, -100.0), (0.0, 0.0)])
def test_a_camera_held_at_a_wrong_centre_is_freed_when_the_data_reject_it(shift):
    """The per-camera rules leave camera 1 at the centre (as when its std misses a bound); the test of
    that subset against every principal point free frees it when it is off the centre, not otherwise."""
    from colmap_hartley.selection.principal_points import _all_free, _fit_chosen

    focals = [1150.0] * 6
    rng = np.random.default_rng(5)
    pps = [(W / 2 + rng.uniform(-120, 120), H / 2 + rng.uniform(-90, 90)) for _ in focals]
    pps[0] = (W / 2 + shift[0], H / 2 + shift[1])
    rec = synthetic(focals, pps=pps, shared=False, noise=0.3)
    obs = observations(rec)
    fixed = refine(rec, "fixed", obs=obs, options=OPTIONS, num_threads=1)
    free, test_all, _ = _all_free(fixed, obs=obs, options=OPTIONS, num_threads=1)
    cams = set(fixed.rec.cameras)
    out, _final, freed, against_all = _fit_chosen(fixed, free, test_all, cams - {1}, cams, obs=obs,
                                                  options=OPTIONS, num_threads=1)
    assert against_all is not None
    if shift != (0.0, 0.0):
        assert freed == cams and against_all.prefers_large, against_all.summary()
        assert np.all(np.abs(focal_errors(out.rec, focals)) < 0.01)
    else:
        assert freed == cams - {1} and not against_all.prefers_large, against_all.summary()
        assert np.all(np.abs(focal_errors(out.rec, focals)) < 0.01)


def test_few_observations_are_freed_with_the_others():
    """A camera with too few observations to ask for a free principal point, but one the data
    determine, is freed once the others are: held at the centre 100+ px from its own, it would pull
    the whole model (measured on a cropped fountain: every focal 2-17 % off)."""
    focals = [1150.0] * 6
    rng = np.random.default_rng(7)
    pps = [(W / 2 + s * rng.uniform(60, 120), H / 2 + rng.uniform(-90, 90)) for s in (1, -1, 1, -1, 1, -1)]
    rec = synthetic(focals, pps=pps, shared=False, noise=0.3, seed=7)
    image = rec.images[6]
    for j, p in enumerate(image.points2D):
        if j % 3 and p.has_point3D():  # keep a third of its observations
            rec.delete_observation(6, j)
    options = SelectionOptions(pp_min_observations=400)
    obs = observations(rec)
    n6 = int((obs.image_ids == 6).sum())
    assert n6 < options.pp_min_observations < min(int((obs.image_ids == i).sum()) for i in range(1, 6))
    fixed = refine(rec, "fixed", obs=obs, options=options, num_threads=1)
    fit, d = select_principal_points(fixed, options, num_threads=1, obs=obs)
    per = {c.camera_id: c for c in d.stats.per_camera}
    assert not per[6].material and per[6].free, per[6]
    assert f"{n6} observations" in per[6].why
    for cid, cam in fit.rec.cameras.items():
        true = pps[cid - 1]
        assert math.hypot(cam.principal_point_x - true[0], cam.principal_point_y - true[1]) < 10, cid
    assert np.all(np.abs(focal_errors(fit.rec, focals)) < 0.01)


def test_trim_takes_out_the_outliers_and_the_principal_points_gain():
    """Outliers (8 %, 1.5-4 px against 0.3 px noise) leave with few inliers; the free-principal-point
    fit on what is left is closer to the truth than on everything."""
    focals = [1150.0] * 6
    rng = np.random.default_rng(5)
    pps = [(W / 2 + rng.uniform(-120, 120), H / 2 + rng.uniform(-90, 90)) for _ in focals]
    bad = set()
    rec = synthetic(focals, pps=pps, shared=False, noise=0.3, seed=5, outliers=0.08, outlier_set=bad)
    free = refine(rec, "free", obs=observations(rec), refine_pp=True, options=OPTIONS, num_threads=1,
                  covariance=False).rec
    trimmed, st = trim_outliers(free, OPTIONS.trim_alpha)
    kept = {(int(i), j) for i in trimmed.reg_image_ids()
            for j, p in enumerate(trimmed.images[i].points2D) if p.has_point3D()}
    before = {(int(i), j) for i in free.reg_image_ids() for j, p in enumerate(free.images[i].points2D)
              if p.has_point3D()}
    removed = before - kept
    assert 0 < st.removed <= len(removed)  # a two-view point goes whole
    assert len(removed & bad) >= 0.8 * len(bad & before), (len(removed & bad), len(bad & before))
    inliers = before - bad
    # (two-view points with an outlier take their inlier along; the rest is the 0.1 % tail)
    assert len(removed & inliers) <= 0.02 * len(inliers), len(removed & inliers)
    assert 0.25 < st.sigma_px < 0.4, st  # the robust sigma sees the 0.3 px noise, not the tail
    after = refine(trimmed, "trimmed", obs=observations(trimmed), refine_pp=True, options=OPTIONS,
                   num_threads=1, covariance=False).rec

    def pp_error(model):
        return np.median([math.hypot(c.principal_point_x - pps[cid - 1][0], c.principal_point_y - pps[cid - 1][1])
                          for cid, c in model.cameras.items()])

    assert pp_error(after) < pp_error(free), (pp_error(after), pp_error(free))
    assert trim_outliers(free, 0.0)[1].removed == 0


def test_alternation_reaches_a_subset_optimum():
    """pycolmap frees all principal points or none: a subset by block-coordinate descent must reach
    the optimum of that subset model (checked against freeing all where the others are exact)."""
    focals = [1150.0] * 5
    pps = [(W / 2 + 80, H / 2 - 60), (W / 2 - 90, H / 2 + 40), (W / 2, H / 2), (W / 2, H / 2), (W / 2, H / 2)]
    rec = synthetic(focals, pps=pps, shared=False, noise=0.3)
    obs = observations(rec)
    fixed = refine(rec, "fixed", obs=obs, options=OPTIONS, num_threads=1)
    sub = refine(fixed.rec, "subset", obs=obs, refine_pp={1, 2}, options=OPTIONS, num_threads=1)
    allf = refine(fixed.rec, "all", obs=obs, refine_pp=True, options=OPTIONS, num_threads=1)
    assert sub.rss < fixed.rss
    assert sub.rss >= allf.rss - 1e-6
    # the three at the centre are exact, so freeing them gains only noise: about 2 x 3 / 2 chi^2 units
    assert (sub.rss - allf.rss) / allf.sigma ** 2 < 20
    for cid in (1, 2):
        cam = sub.rec.cameras[cid]
        assert math.hypot(cam.principal_point_x - pps[cid - 1][0], cam.principal_point_y - pps[cid - 1][1]) < 5


def _pp_decision(rec):
    obs = observations(rec)
    fixed = refine(rec, "fixed", obs=obs, options=OPTIONS, num_threads=1)
    return select_principal_points(fixed, OPTIONS, num_threads=1, obs=obs)


def test_principal_point_stays_when_at_centre():
    fit, d = _pp_decision(synthetic([1150.0] * 6, shared=False, noise=0.3))
    assert d.choice is Choice.PP_CENTRE and not d.freed
    assert all((c.principal_point_x, c.principal_point_y) == (W / 2, H / 2) for c in fit.rec.cameras.values())


def test_two_views_keep_the_centre():
    _fit, d = _pp_decision(synthetic([1150.0, 1150.0], pps=[(W / 2 + 100, H / 2), (W / 2 - 80, H / 2 + 50)],
                                     shared=False))
    assert d.choice is Choice.PP_CENTRE and "too few views" in d.why


# report.json's model_selection section: these keys, in this order (scripts read them)
NESTED_KEYS = ["extra_params", "observations", "dof", "sigma_px", "rss_small", "rss_large", "delta_rss", "rms_small_px",
               "rms_large_px", "F", "p_value", "chi2", "chi2_per_param", "delta_bic", "significant",
               "bic_prefers_large"]
DECISION_KEYS = ["what", "subject", "choice", "why", "stats", "seconds"]


def test_principal_point_record_keeps_the_report_keys():
    _fit, d = _pp_decision(synthetic([1150.0] * 4, shared=False, noise=0.3))
    assert d.what is DecisionKind.PRINCIPAL_POINTS
    out = d.to_json()
    assert list(out) == DECISION_KEYS and out["what"] == "principal_points" and out["subject"] == [1, 2, 3, 4]
    assert list(out["stats"]) == ["all_free_test", "final_test", "subset_test", "per_camera", "seconds_refine"]
    assert out["stats"]["all_free_test"] is None or list(out["stats"]["all_free_test"]) == NESTED_KEYS
    cam = out["stats"]["per_camera"][0]
    assert list(cam) == ["camera_id", "images", "observations", "pp_free", "focal_sigma_rel", "shift_px",
                         "shift_over_side", "sigma_px", "z", "determined", "material", "free", "blockers", "small",
                         "why", "focal_centre", "focal_free"]
    assert cam["camera_id"] == 1 and cam["free"] is False and isinstance(cam["pp_free"], list)
    # too few views: no refinement, and no refinement time in the record
    _fit, d2 = _pp_decision(synthetic([1150.0, 1150.0], shared=False))
    assert d2.to_json()["stats"] == {"all_free_test": None, "final_test": None, "subset_test": None, "per_camera": []}


def test_camera_record_keeps_the_report_keys():
    fit, dec = select_cameras(synthetic([1200.0] * 4, noise=0.3), OPTIONS, num_threads=1)
    d = dec[0]
    assert d.what is DecisionKind.CAMERAS
    out = d.to_json()
    assert list(out) == DECISION_KEYS and out["what"] == "cameras"
    assert out["subject"] == {"camera_id": 1, "images": ["0000.png", "0001.png", "0002.png", "0003.png"]}
    assert list(out["stats"]) == NESTED_KEYS + ["shared_focal", "split_focal_change_median", "split_focal_change_max",
                                                "images_changed", "per_image", "seconds_refine"]
    assert out["stats"]["F"] == d.stats.test.F and out["stats"]["images_changed"] == d.stats.images_changed
    assert list(out["stats"]["per_image"][0]) == ["image_id", "name", "focal", "change", "focal_sigma",
                                                  "focal_sigma_pp_fixed", "z"]


def test_selection_records_keep_the_report_keys():
    run = MapperRun(ModelSize(5, 100), ModelSize(6, 120), [7], False, 1.5)
    trim = TrimStats(1000, 12, 0.2, float("nan"), 120, 118)
    sel = Selection(None, [], [Staged(SelectionStage.CAMERAS_SPLIT, run)],
                    [Staged(SelectionStage.PRINCIPAL_POINTS_FREED, trim)], seconds=2.0004, observations_used=900)
    assert sel.to_json() == {
        "decisions": [],
        "mapper": [{"stage": "cameras split", "before": {"registered": 5, "points": 100},
                    "after": {"registered": 6, "points": 120}, "newly_registered": [7],
                    "refine_principal_point": False, "seconds": 1.5}],
        "outliers_removed": [{"stage": "principal points freed", "observations": 1000, "removed": 12,
                              "sigma_px": 0.2, "bound_px": None, "points_before": 120, "points_after": 118}],
        "observations_used": 900, "seconds": 2.0}
    assert list(sel.to_json()["mapper"][0]) == ["stage", "before", "after", "newly_registered",
                                                "refine_principal_point", "seconds"]
    assert list(sel.to_json()["outliers_removed"][0]) == ["stage", "observations", "removed", "sigma_px", "bound_px",
                                                          "points_before", "points_after"]


def test_a_focal_held_at_the_centre_has_the_conditional_sigma_plus_the_prior_it_carries():
    """Monte Carlo of the linear-Gaussian case: the estimate (f, cx, cy) ~ N(truth, C), the true principal
    point ~ N(centre, prior) per axis, the model's focal = the one that fits the centre. Its error's
    variance is what `_held_focal_variance` says (within 5 %), also where C_pp is small (an 11-image
    model pins the point: the marginal sigma would say 4x too little)."""
    from colmap_hartley.selection.uncertainty import _held_focal_variance

    rng = np.random.default_rng(0)
    for c_pp, prior in ((0.04, 1.0), (4.0, 1.0), (1.0, 0.0)):
        C = np.array([[1.0, 0.15, -0.1], [0.15, c_pp, 0.0], [-0.1, 0.0, c_pp]]) * 1e-2
        C[0, 0] = max(C[0, 0], 1.5 * (C[0, 1:] @ np.linalg.solve(C[1:, 1:], C[1:, 0])))  # positive definite
        n = 200_000
        est = rng.multivariate_normal(np.zeros(3), C, n)  # (f, cx, cy) - truth
        true_pp = rng.normal(0, math.sqrt(prior * 1e-2), (n, 2))  # relative to the centre
        g = np.linalg.solve(C[1:, 1:], C[1:, 0])
        # f at the centre: the estimate moved along its regression from the estimated point to the centre
        err = est[:, 0] + (-(est[:, 1:] + true_pp)) @ g
        expected = _held_focal_variance(C, [0], [1, 2], prior * 1e-2)
        assert np.var(err) == pytest.approx(expected, rel=0.05), (c_pp, prior)


def test_a_covariance_colmap_refuses_leaves_no_sigma_and_no_crash(monkeypatch, caplog):
    """COLMAP's covariance raised on a rendered bench model (a frame without a pose) and init crashed;
    now the model has no sigma and a warning says why."""
    rec = synthetic([1200.0] * 4, noise=0.3)

    def refuse(*args):
        raise ValueError("[frame.h:188] Check failed: rig_from_world_ Frame does not have a valid pose.")

    assert intrinsic_covariance(rec, options=OPTIONS, num_threads=1)  # the covariance where COLMAP gives one
    monkeypatch.setattr(refine_module.pycolmap, "estimate_ba_covariance", refuse)
    with caplog.at_level("WARNING"):
        assert intrinsic_covariance(rec, options=OPTIONS, num_threads=1) == {}
    assert "no focal_final_sigma" in caplog.text


def test_the_sigma_after_mapping_covers_a_principal_point_held_at_a_wrong_centre():
    """Six cameras whose principal points are 80-150 px off the centre, held there (the per-camera
    rules block them all): every focal is biased. The covariance alone does not cover that bias; with
    the spread between the decision's two fits (centre, free) every error is within 2 sigma."""
    from colmap_hartley.selection.stage import Selection
    from colmap_hartley.selection.uncertainty import model_sigmas

    focals = [1150.0] * 6
    rng = np.random.default_rng(7)
    pps = [(W / 2 + rng.choice([-1, 1]) * rng.uniform(80, 150), H / 2 + rng.uniform(-60, 60)) for _ in focals]
    rec = synthetic(focals, pps=pps, shared=False, noise=0.3)
    # no camera passes: all stay at the centre; the covariance and the spread alone (no jackknife)
    blocked = dataclasses.replace(OPTIONS, pp_max_focal_sigma=1e-6, jackknife_blocks=0)
    obs = observations(rec)
    fixed = refine(rec, "fixed", obs=obs, options=blocked, num_threads=1)
    fit, d = select_principal_points(fixed, blocked, num_threads=1, obs=obs)
    assert not d.freed
    err = np.abs(np.log1p(focal_errors(fit.rec, focals)))
    spread = Selection(fit.rec, [d]).focal_spread()
    prior = {c: (0.01 * W, 0.01 * W) for c in fit.rec.cameras}
    alone = model_sigmas(fit.rec, blocked, num_threads=1, pp_prior=prior)
    with_spread = model_sigmas(fit.rec, blocked, num_threads=1, pp_prior=prior, model_spread=spread)
    cams = [fit.rec.images[i + 1].camera_id for i in range(len(focals))]
    s_alone = np.array([alone[c].focal for c in cams])
    s_with = np.array([with_spread[c].focal for c in cams])
    assert np.mean(err <= 2 * s_alone) < 0.5, (err, s_alone)  # the covariance alone misses most
    assert np.all(err <= 2 * s_with), (err, s_with)
    assert np.allclose(s_with, np.hypot(s_alone, [spread[c] for c in cams]))


def test_a_model_that_frees_every_principal_point_it_determines_has_a_sharp_sigma():
    """Six cameras, each cropped 60-150 px off its centre, every point determined and freed: the centre's
    fit is rejected, so its focal is no candidate and the sigma is the covariance's. With the spread
    between the two fits added (the rule before) the median |error| / sigma is 0.05; now it is a
    Gaussian's (0.58, asked 0.4-1.2) and 96 % are within 2 sigma (16 seeds, 96 values). Where a point
    is freed without being determined, the spread still counts (such a fit biases the others)."""
    from colmap_hartley.selection.stage import Selection
    from colmap_hartley.selection.uncertainty import model_sigmas

    options = dataclasses.replace(OPTIONS, jackknife_blocks=0)  # the covariance and the spread alone
    ratio, before = [], []
    for seed in range(16):
        rng = np.random.default_rng(seed)
        focals = list(rng.uniform(1000, 1300, 6))
        pps = [(W / 2 + rng.choice([-1, 1]) * rng.uniform(60, 150), H / 2 + rng.uniform(-80, 80)) for _ in focals]
        rec = synthetic(focals, pps=pps, shared=False, noise=0.5, seed=seed)
        obs = observations(rec)
        fixed = refine(rec, "fixed", obs=obs, options=options, num_threads=1)
        fit, d = select_principal_points(fixed, options, num_threads=1, obs=obs)
        assert sorted(d.freed) == sorted(fit.rec.cameras) and all(v.determined for v in d.stats.per_camera), d.why
        assert Selection(fit.rec, [d]).focal_spread() == {}
        two_fits = {v.camera_id: abs(math.log(v.focal_free / v.focal_centre)) for v in d.stats.per_camera}
        sig = model_sigmas(fit.rec, options, num_threads=1, free_principal_points=set(d.freed), model_spread={})
        err = np.abs(np.log1p(focal_errors(fit.rec, focals)))
        for i, e in enumerate(err):
            c = fit.rec.images[i + 1].camera_id
            ratio.append(e / sig[c].focal)
            before.append(e / math.hypot(sig[c].focal, two_fits[c]))
        one_loose = dataclasses.replace(d.stats.per_camera[0], determined=False)
        stats = dataclasses.replace(d.stats, per_camera=[one_loose, *d.stats.per_camera[1:]])
        loose = dataclasses.replace(d, stats=stats)
        assert Selection(fit.rec, [loose]).focal_spread() == pytest.approx(two_fits)
    ratio, before = np.array(ratio), np.array(before)
    assert np.median(before) < 0.3, np.median(before)
    assert 0.4 <= np.median(ratio) <= 1.2 and np.mean(ratio <= 2) >= 0.9, (np.median(ratio), np.mean(ratio <= 2))


def test_a_photo_of_a_cropped_size_held_at_its_centre_is_not_ok_after_mapping():
    """A photo cropped 140 px off its centre, held there by the model: its focal is 8.7 % off. With a camera's size
    its sigma (1 % prior) says 0.7 % and "ok" by the covariance alone; with the size a crop leaves (no camera
    writes 1000 x 701) the crop's prior, as before mapping, makes it 8 % and not "ok", the error within 2
    sigma. (The jackknife over regions sees part of the misfit, 1.7-2.3 % with the blocks drawn: not enough.)"""
    from types import SimpleNamespace

    from colmap_hartley import stages
    from colmap_hartley.options import load_options

    options = load_options(None, {})
    covariance_only = load_options(None, {"selection": {"jackknife_blocks": 0}})  # the step the prior mends
    focals = [1150.0, 1000.0, 1250.0, 1100.0, 1200.0]
    rec = synthetic(focals, pps=[(W / 2 + 120, H / 2 - 70)] + [(W / 2, H / 2)] * 4, shared=False, noise=0.3, seed=0)
    rec = refine(rec, "held", obs=observations(rec), options=OPTIONS, num_threads=1, covariance=False).rec
    err = abs(math.log1p(focal_errors(rec, focals)[0]))
    assert err > 0.05
    native = stages.final_sigmas(SimpleNamespace(best=rec), None, covariance_only)[1]
    assert native.trusted and err > 2 * native.focal  # what the size's prior mends
    rec.cameras[1].width, rec.cameras[1].height = 1000, 701
    cropped = stages.final_sigmas(SimpleNamespace(best=rec), None, options)[1]
    assert not cropped.trusted and err <= 2 * cropped.focal, (err, cropped.focal)


def test_a_two_view_model_gives_no_ok_focal_after_mapping():
    """Two views hold the principal points fixed and the sigma leaves them out: however small it is, no
    "ok"; the same scene in four views is "ok" where its sigma is within the bound."""
    from types import SimpleNamespace

    from colmap_hartley import stages
    from colmap_hartley.options import load_options

    options = load_options(None, {})
    for views, expect in ((2, False), (4, True)):
        rec = synthetic([1200.0] * views, shared=False, noise=0.1, n_points=1500)
        sigmas = stages.final_sigmas(SimpleNamespace(best=rec), None, options)
        small = [s for s in sigmas.values() if s.focal <= options.calibration.max_claim_sigma]
        assert small, sigmas
        assert all(s.trusted is expect for s in small) and not any(s.trusted for s in sigmas.values()
                                                                  if s not in small), (views, sigmas)


def _select_handing_back_to(mapper, rec, options, num_threads=1):
    """`select_model` with COLMAP's hand-back to its mapper replaced by `mapper(model)` (no database)."""
    from colmap_hartley.selection import stage as stage_module

    stage_module.mapper_refinement, real = mapper, stage_module.mapper_refinement
    try:
        return stage_module.select_model(rec, options, num_threads=num_threads, seed=0, write_split=lambda m: m,
                                         db_path="unused.db")
    finally:
        stage_module.mapper_refinement = real


def _mapper_run():
    return MapperRun(ModelSize(0, 0), ModelSize(0, 0), [], False, 0.0)


def test_a_model_whose_points_lie_behind_its_cameras_is_left_as_it_is_and_says_why():
    """Every camera moved to the far side of the origin, looking the same way: no residual is finite, and no
    fit of it can be tested (the F-test on NaN residuals once compared sums of nothing)."""
    rec = synthetic([1000.0, 1100.0, 1200.0, 1300.0], shared=False, n_points=300)
    for frame in rec.frames.values():
        pose = frame.rig_from_world
        frame.rig_from_world = pycolmap.Rigid3d(pose.rotation, -np.asarray(pose.translation))
    before = {c: list(cam.params) for c, cam in rec.cameras.items()}
    sel = _select_handing_back_to(lambda *a, **k: pytest.fail("handed back"), rec, OPTIONS)
    assert sel.decisions == [] and "behind their cameras" in sel.skipped and sel.model is rec
    assert {c: list(cam.params) for c, cam in sel.model.cameras.items()} == before
    assert sel.to_json()["skipped"] == sel.skipped


def test_a_subset_of_tracks_keeps_whole_tracks_every_image_and_the_budget():
    from colmap_hartley.selection.subsample import subsample_tracks

    rec = synthetic([1200.0] * 6, shared=False, noise=0.3, n_points=2000)
    full = observations(rec)
    same, obs = subsample_tracks(rec, len(full.image_ids), min_per_image=100, seed=0)
    assert same is rec and not obs.subsampled and obs.share(rec) is None  # under the bound: the model itself
    budget = len(full.image_ids) // 4
    sub, obs = subsample_tracks(rec, budget, min_per_image=400, seed=1)
    assert obs.subsampled and 0.9 * budget <= len(obs.image_ids) <= budget + 6 * 400
    assert sub.num_reg_images() == rec.num_reg_images() and rec.num_points3D() > sub.num_points3D()
    for pid, p in sub.points3D.items():  # whole tracks: every kept point keeps every view it had
        assert p.track.length() == rec.points3D[pid].track.length()
    kept = dict(zip(*np.unique(obs.image_ids, return_counts=True)))
    assert all(kept[i] >= min(400, n) for i, n in obs.full_counts.items()), kept
    again = observations(sub)  # the observations given are the subset's own, in its order
    assert np.array_equal(again.point_ids, obs.point_ids) and np.allclose(again.xy, obs.xy)
    share = obs.share(sub)
    assert all(0.2 < s < 0.6 for s in share.values()), share
    _, other = subsample_tracks(rec, budget, min_per_image=400, seed=1)
    assert np.array_equal(other.point_ids, obs.point_ids)  # seeded


def test_topping_up_the_images_counts_what_each_drawn_track_gives_the_others():
    """Tracks seen by every one of 40 views: the tracks drawn for the first short image fill every other one,
    so the subset stays near the budget (counted once at the start, every image drew its own: 81 775 of 160 000)."""
    from colmap_hartley.selection.subsample import subsample_tracks

    rec = synthetic([1200.0] * 40, noise=0.3, n_points=4000)
    budget = 2000  # about 50 tracks of 40 views: 50 observations per image, 100 asked
    sub, obs = subsample_tracks(rec, budget, min_per_image=100, seed=3)
    kept = dict(zip(*np.unique(obs.image_ids, return_counts=True)))
    assert all(kept[i] >= 100 for i in obs.full_counts), kept
    assert len(obs.image_ids) <= 2.5 * budget, (len(obs.image_ids), rec.compute_num_observations())


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_covariance_of_a_subset_of_tracks_scaled_by_its_share_is_the_whole_models(seed):
    """Independent of the scaling: the whole model's own covariance. A quarter of the tracks, scaled by each
    camera's share, gives its focal and principal-point standard errors within 15 %."""
    from colmap_hartley.selection.subsample import subsample_tracks

    rec = synthetic([1100.0, 1200.0, 1300.0, 1250.0, 1150.0], shared=False, noise=0.3, n_points=3000, seed=seed)
    whole = intrinsic_covariance(rec, options=OPTIONS, num_threads=1)
    sub, obs = subsample_tracks(rec, rec.compute_num_observations() // 4, min_per_image=100, seed=seed)
    part = intrinsic_covariance(sub, options=OPTIONS, num_threads=1, share=obs.share(sub))
    unscaled = intrinsic_covariance(sub, options=OPTIONS, num_threads=1)
    for cid, c in whole.items():
        ratio = np.sqrt(np.diag(part[cid])[:3] / np.diag(c)[:3])  # focal, cx, cy
        assert np.all(np.abs(ratio - 1) < 0.15), (cid, ratio)
        assert np.all(np.sqrt(np.diag(unscaled[cid])[:3] / np.diag(c)[:3]) > 1.6)  # what the scaling mends


def test_the_selection_on_a_subset_of_tracks_frees_the_principal_points_and_returns_the_whole_model():
    """The off-centre principal points of six cameras are freed from a third of the tracks as from all of
    them; the model handed back is the whole one (every point), with focal lengths within 1 %."""
    focals = [1150.0] * 6
    rng = np.random.default_rng(3)
    pps = [(W / 2 + rng.uniform(-120, 120), H / 2 + rng.uniform(-90, 90)) for _ in focals]
    rec = synthetic(focals, pps=pps, shared=False, noise=0.3, n_points=2100)
    options = dataclasses.replace(OPTIONS, max_observations=rec.compute_num_observations() // 3)
    seen = []

    def mapper(model, *args, **kwargs):  # the mapper's hand-back, without a database: the model as given
        seen.append(model.num_points3D())
        return pycolmap.Reconstruction(model), _mapper_run()

    sel = _select_handing_back_to(mapper, rec, options, num_threads=1)
    assert sel.observations_used <= options.max_observations + 600 < rec.compute_num_observations()
    assert sel.freed == sorted(rec.cameras), sel.decisions[-1].why
    assert seen == [rec.num_points3D()]  # the whole model goes to the mapper, with the chosen intrinsics
    assert sel.model.num_points3D() > 0.9 * rec.num_points3D()  # (less the trimmed observations' points)
    for cid, cam in sel.model.cameras.items():
        true = pps[cid - 1]
        assert math.hypot(cam.principal_point_x - true[0], cam.principal_point_y - true[1]) < 5
    assert np.all(np.abs(focal_errors(sel.model, focals)) < 0.01)


def test_a_wrong_merge_is_split_from_a_subset_of_tracks_and_the_whole_model_gets_the_cameras():
    focals = [1000.0, 1080.0, 1160.0, 1240.0, 1320.0, 1400.0, 1480.0]
    rec = synthetic(focals, noise=0.3, n_points=2100)
    rec = refine(rec, "merged", obs=observations(rec), options=OPTIONS, num_threads=1).rec
    options = dataclasses.replace(OPTIONS, max_observations=rec.compute_num_observations() // 3)
    handed = []

    def mapper(model, *args, **kwargs):
        handed.append((model.num_points3D(), model.num_cameras()))
        return refine(model, "mapper", obs=observations(model), options=OPTIONS, num_threads=1).rec, \
            _mapper_run()

    sel = _select_handing_back_to(mapper, rec, options, num_threads=1)
    assert sel.decisions[0].choice is Choice.SPLIT, sel.decisions[0].why
    assert handed[0] == (rec.num_points3D(), len(focals))  # the whole model, one camera per image
    assert sel.model.num_cameras() == len(focals) and sel.model.num_points3D() == rec.num_points3D()
    assert np.all(np.abs(focal_errors(sel.model, focals)) < 0.01)


def test_a_cropped_camera_freed_on_a_subset_of_tracks_brings_its_pose_to_the_whole_model():
    """One camera cropped 170 px off the centre among eight at the centre (drawn as on the synthetic
    bench, seed 14): freed on a subset of the tracks, its principal point turns its pose by degrees. With
    the intrinsics carried alone, the mapper's bundle adjustment ended 6.5 % off for it; with the subset's
    poses brought into the whole model's frame, every focal is within 0.5 %."""
    rng = np.random.default_rng(14)
    n = int(rng.integers(8, 16))
    focals = list(rng.uniform(800, 1600, n))
    pps = [(W / 2 + rng.normal(0, 5), H / 2 + rng.normal(0, 5)) for _ in focals]
    pps[0] = (W / 2 + 140, H / 2 - 90)
    rec = synthetic(focals, pps=pps, shared=False, noise=float(rng.uniform(0.3, 1.0)),
                    n_points=int(rng.integers(5000, 9000)), seed=14)
    rec = refine(rec, "mapper", obs=observations(rec), options=OPTIONS, num_threads=2, covariance=False).rec

    def mapper(model, *args, **kwargs):  # COLMAP's hand-back ends in a global BA, principal points held
        return refine(model, "mapper", obs=observations(model), options=OPTIONS, num_threads=2,
                      covariance=False).rec, _mapper_run()

    sel = _select_handing_back_to(mapper, rec, OPTIONS, num_threads=2)
    assert sel.observations_used < rec.compute_num_observations() and 1 in sel.freed
    assert np.all(np.abs(focal_errors(sel.model, focals)) < 0.005), focal_errors(sel.model, focals)


def _coverage_against(baseline: SelectionOptions, seeds, **field) -> tuple[float, float, float, float]:
    """Six cameras of their own with the misfit `field` (a `synthetic` keyword): the share of focal errors
    within 2 sigma with `baseline`'s sigmas and with the full ones, the full ones' median |error| / sigma,
    and the largest ratio of a full sigma to its baseline."""
    from colmap_hartley.selection.uncertainty import model_sigmas

    err, base, full = [], [], []
    for seed in seeds:
        focals = list(np.random.default_rng(seed).uniform(1000, 1400, 6))
        rec = synthetic(focals, shared=False, noise=0.3, seed=seed, **field)
        fit = refine(rec, "fixed", obs=observations(rec), options=OPTIONS, num_threads=1)
        cams = [fit.rec.images[i + 1].camera_id for i in range(len(focals))]
        a, b = model_sigmas(fit.rec, baseline, num_threads=1), model_sigmas(fit.rec, OPTIONS, num_threads=1)
        err += list(np.abs(np.log1p(focal_errors(fit.rec, focals))))
        base += [a[c].focal for c in cams]
        full += [b[c].focal for c in cams]
    err, base, full = map(np.asarray, (err, base, full))
    return (float(np.mean(err <= 2 * base)), float(np.mean(err <= 2 * full)), float(np.median(err / full)),
            float(np.max(full / base)))


def test_the_sigma_after_mapping_covers_errors_that_neighbouring_points_share():
    """Six cameras, each its own; every image's observations also move by a smooth field of the scene
    point (1 px; what a lens that is not SIMPLE_RADIAL does). COLMAP's covariance counts every
    observation as independent and covers 48 % of the focal errors at 2 sigma (8 seeds); with what the
    jackknife over regions of the scene shows beyond it, 81 %. Without the field it adds almost nothing."""
    covariance_only = dataclasses.replace(OPTIONS, jackknife_blocks=0)
    alone, jack, *_ = _coverage_against(covariance_only, range(8), smooth_px=1.0)
    assert alone < 0.6, alone
    assert jack >= 0.7, jack
    alone, jack, _, widest = _coverage_against(covariance_only, range(4))
    assert alone == jack == 1.0
    assert widest < 1.2, widest  # measured 1.04


def test_a_refit_that_leaves_a_camera_no_focal_gives_it_no_bound_and_no_crash(monkeypatch):
    """On a fresh draw of temple crops, leaving one region out sent one camera's focal below zero and init
    crashed (math domain error) after mapping. Now that camera's focal has no bound (not "ok", no sigma in
    the report) and the others keep theirs."""
    from colmap_hartley.selection import jackknife
    from colmap_hartley.selection.uncertainty import model_sigmas

    focals = [1100.0, 1200.0, 1300.0, 1150.0, 1250.0]
    rec = synthetic(focals, shared=False, noise=0.3)
    fit = refine(rec, "fixed", obs=observations(rec), options=OPTIONS, num_threads=1)
    real, calls = jackknife.bundle_adjust, []

    def collapsing(part, **kwargs):
        out = real(part, **kwargs)
        calls.append(1)
        if len(calls) == 3:  # the third region's refit loses camera 2's focal
            part.cameras[2].focal_length = -5.0
        return out

    monkeypatch.setattr(jackknife, "bundle_adjust", collapsing)
    sigmas = model_sigmas(fit.rec, OPTIONS, num_threads=1)
    assert math.isinf(sigmas[2].focal) and not sigmas[2].trusted
    assert all(math.isfinite(s.focal) and s.focal < 0.05 for c, s in sigmas.items() if c != 2)


def test_the_sigma_after_mapping_covers_errors_that_the_observations_of_one_image_share():
    """Six cameras, each photo with its own pixel aspect ratio (rows scaled by 1 + N(0, 0.5 %): a resize not
    the same across and down), which one focal per image cannot fit. The error moves every focal, and it
    is the same all over each image, so the regions do not show it: at 2 sigma the covariance covers 29 %
    of the focal errors, with the regions' jackknife 46 %, with the images' too 88 % (8 seeds, median
    |error| / sigma 0.54). Without the misfit the images' jackknife widens no sigma by more than 20 %."""
    regions_only = dataclasses.replace(OPTIONS, jackknife_image_groups=0)
    regions, both, sharp, _ = _coverage_against(regions_only, range(8), aspect=0.005)
    assert regions < 0.6 and both >= 0.8 and 0.4 <= sharp <= 1.2, (regions, both, sharp)
    *_, widest = _coverage_against(regions_only, range(4))
    assert widest < 1.2, widest

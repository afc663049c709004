"""Principal points before mapping: what image sizes say, and how the calibration reports cropped photos."""

from __future__ import annotations

import math

import numpy as np
import pytest

from colmap_hartley.calibrate import focal_lengths, pair_focals, principal
from colmap_hartley.calibrate.calibration_options import CalibrationOptions
from colmap_hartley.calibrate.focal_lengths import FocalStatus
from colmap_hartley.calibrate.principal import PrincipalPointMode, PrincipalPointSource
from colmap_hartley.solver import synthetic


@pytest.mark.parametrize("w, h, source", [
    (1536, 1024, "native"), (1024, 1536, "native"), (640, 480, "native"), (1920, 1080, "native"),
    (4032, 3024, "native"), (4000, 3000, "native"), (1024, 768, "native"),
    (1157, 772, "resized or cropped"), (1020, 765, "resized or cropped"), (675, 1012, "resized or cropped"),
    (1080, 695, "cropped"), (780, 1063, "cropped"), (1000, 333, "cropped")])
def test_size_prior(w, h, source):
    p = principal.size_prior(w, h, (w / 2, h / 2), 0.01)
    assert p.source == source, p.reason
    if source == "native":
        assert p.sigma_px == (0.01 * max(w, h),) * 2 and p.source.known
    else:
        crop = principal.crop_offset_std(0.5) / (math.sqrt(2) if source == "resized or cropped" else 1)
        assert p.sigma_px == pytest.approx((w * crop, h * crop)) and not p.source.known
    with pytest.raises(ValueError):
        principal.size_prior(0, 10, (0, 5), 0.01)


def test_the_crop_offset_std_is_that_of_uniform_crops():
    rng = np.random.default_rng(0)
    k = rng.uniform(0.5, 1.0, 200_000)
    offset = (1 - k) / 2 - rng.uniform(0, 1, k.size) * (1 - k)  # of the full frame, from the crop's centre
    assert np.std(offset / k) == pytest.approx(principal.crop_offset_std(0.5), rel=0.01)


def test_a_whole_frame_resize_keeps_a_cameras_aspect_within_rounding():
    for w in range(300, 3000, 37):
        assert principal.aspect_match(w, round(w / 1.5))[0] == "3:2"


def test_collection_rule_and_user_modes():
    sizes = {"a": (1157, 772), "b": (988, 659), "c": (1536, 1024), "d": (1065, 710)}
    centres = {n: (w / 2, h / 2) for n, (w, h) in sizes.items()}
    auto = principal.principal_point_priors(sizes, centres, 0.01, PrincipalPointMode.AUTO)
    # most images look cropped and no other image has c's camera size: c may be a crop too
    assert not auto["c"].source.known and "most images" in auto["c"].reason
    assert all(p.source.known for p in principal.principal_point_priors(
        sizes, centres, 0.01, PrincipalPointMode.CENTRE).values())
    assert all(p.source is PrincipalPointSource.SAID_UNKNOWN for p in principal.principal_point_priors(
        {"c": (1536, 1024)}, {"c": (768, 512)}, 0.01, PrincipalPointMode.UNKNOWN).values())
    # a size shared by several images is a camera's
    shared = principal.principal_point_priors({**sizes, "e": (1536, 1024)}, {**centres, "e": (768, 512)}, 0.01,
                                              PrincipalPointMode.AUTO)
    assert shared["c"].source.known


def _calibrate(scene: synthetic.MultiViewScene, mode=PrincipalPointMode.AUTO, misfit: bool = True
               ) -> focal_lengths.Calibration:
    """The pipeline's view: exact F of every pair, principal points assumed at the image centres."""
    cams = scene.cameras
    pairs = []
    for i, a in enumerate(cams):
        for b in cams[i + 1:]:
            both = scene.visible[a.name] & scene.visible[b.name]
            if both.sum() >= 50:
                pairs.append(pair_focals.PairInput(a.name, b.name, scene.fundamental(a, b), scene.x[a.name][both],
                                                   scene.x[b.name][both]))
    images = {c.name: pair_focals.ImageInput(name=c.name, width=c.size[0], height=c.size[1],
                                             pp=(c.size[0] / 2, c.size[1] / 2)) for c in cams}
    return focal_lengths.focal_lengths_from_pairs(pairs, images, CalibrationOptions(principal_point=mode,
                                                                                 pair_misfit=misfit), seed=0)


@pytest.mark.parametrize("seed", range(4))
def test_cropped_photos_are_never_ok_far_off(seed):
    """Crops of 0.6-0.9 of each side at random positions: the focal at the centre is off, the status says so."""
    scene = synthetic.random_multi_view(np.random.default_rng(seed), crop=(0.6, 0.9), noise_px=0.3, n_points=1500)
    calib = _calibrate(scene)
    truth = {c.name: c.K[0, 0] for c in scene.cameras}
    for n, f in calib.images.items():
        assert f.principal_point is not None
        if f.status is FocalStatus.OK:
            assert abs(f.focal / truth[n] - 1) < 0.10, (n, f)
        if f.status is FocalStatus.WEAK and not f.principal_point.source.known:
            assert "principal point unknown" in f.detail
    # With the user's (wrong) word that they are uncropped, the 1 % prior is back: with the bootstraps
    # alone "ok" is up to 49 % off on these seeds (what the size prior exists for); the pairs' misfit,
    # which the crops cause, still keeps every "ok" within 10 %.
    if seed in (0, 3):
        plain = _calibrate(scene, PrincipalPointMode.CENTRE, misfit=False)
        assert any(f.status is FocalStatus.OK and abs(f.focal / truth[n] - 1) > 0.10 for n, f in plain.images.items())
        centre = _calibrate(scene, PrincipalPointMode.CENTRE)
        assert all(abs(f.focal / truth[n] - 1) < 0.10 for n, f in centre.images.items() if f.status is FocalStatus.OK)


@pytest.mark.parametrize("seed", range(3))
def test_uncropped_camera_sizes_keep_todays_sigma(seed):
    scene = synthetic.random_multi_view(np.random.default_rng(10 + seed), noise_px=0.3, n_points=1500)
    auto, centre = _calibrate(scene), _calibrate(scene, PrincipalPointMode.CENTRE)
    for n in auto.images:
        assert auto.images[n].principal_point.source is PrincipalPointSource.NATIVE
        assert auto.images[n].sigma == pytest.approx(centre.images[n].sigma, rel=1e-9)
        assert auto.images[n].status == centre.images[n].status

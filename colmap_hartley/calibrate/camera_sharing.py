"""Which images share one camera (one focal length), and one focal for a camera no pair identifies.

numpy only. `group_cameras`: images of one size are taken as one camera on positive evidence that
their focal lengths agree (a bound on their true spread), or as the user asks. `pool_unidentified`:
one focal for a size class no pair identifies on its own, from all of its pairs at once
(`pooled_shared_focal`: equal focal lengths are identifiable where two free ones are not). Figures
in docs/measurements.md, "Calibration".
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
from scipy.special import chdtri  # the chi-square's inverse survival function (scipy.stats: 0.3 s to import)

from colmap_hartley.calibrate.calibration_options import CalibrationOptions, ShareMode
from colmap_hartley.calibrate.focal_fit import GroupFit, fit_focals
from colmap_hartley.calibrate.pair_focals import ImageInput, PairEstimate, PairInput
from colmap_hartley.solver import geometry

logger = logging.getLogger(__name__)

__all__ = ["SharedFocal", "SharingDecision", "SharingVerdict", "group_cameras", "pool_unidentified",
           "pooled_shared_focal"]


class SharingVerdict(StrEnum):
    SHARED = "one camera"
    SEPARATE = "separate cameras"
    UNDECIDED = "undecided"  # too little evidence: left as they were


@dataclass
class SharingDecision:
    """Whether the images of one size class share one camera, and why."""

    label: str  # "11 images of 1536x1024"
    verdict: SharingVerdict
    detail: str  # the evidence, for people
    members: tuple[str, ...] = ()  # the images merged into one camera (SHARED by their agreement)
    excess_spread: float = 0.0  # their focal spread beyond their own sigmas: the shared sigma's floor

    @property
    def text(self) -> str:
        return f"{self.label}: {self.detail}"


@dataclass(frozen=True)
class SharedFocal:
    """`pooled_shared_focal`'s answer: the focal (pixels), its bootstrap spread (std of log f), the pairs behind it."""

    focal: float
    sigma: float
    num_pairs: int


def _label(names, size: tuple[int, int]) -> str:
    return f"{len(names)} images of {size[0]}x{size[1]}"


def _initial_groups(images: dict[str, ImageInput]) -> list[list[str]]:
    """Images that already share a database camera stay together; every other image alone."""
    by_key: dict[object, list[str]] = {}
    for name, img in images.items():
        key = ("db", img.camera_key) if img.camera_key is not None else ("image", name)
        by_key.setdefault(key, []).append(name)
    return list(by_key.values())


def _spread_evidence(spread: float, sigmas: list[float], options: CalibrationOptions) -> tuple[bool, str]:
    """Whether a measured focal spread (std of log f over the images' separate estimates, their
    `sigmas`) is positive evidence of one camera, and the bound it gives, for people.

    Three or more images: the true spread must be below `share_max_spread` with `share_confidence`,
    not only the measured one (k s^2 / sigma^2 ~ chi2(k - 1)); noise only widens a spread, so a small
    measured spread bounds the true one once its sampling error is allowed for. Two images: the
    spread and both their own sigmas must be that tight."""
    k = len(sigmas)
    if k >= 3:
        bound = spread * float(np.sqrt(k / chdtri(k - 1, options.share_confidence)))
        return (bound <= options.share_max_spread,
                f" (true spread below {bound:.1%} with {options.share_confidence:.0%} confidence)")
    return spread <= options.share_max_spread and max(sigmas) <= options.share_max_spread, ""


def _judge_size_class(label: str, gis: list[int], groups: list[list[str]], estimates: list[PairEstimate],
                      images: dict[str, ImageInput], options: CalibrationOptions) -> SharingDecision:
    """share = "auto": whether the groups `gis` of one size class are one camera, from their separate
    fits. A chi-square that does not reject the merge is no such evidence (it has no power against
    principal-point-like errors; it is only reported). A merged camera's sigma is at least the spread
    its images' own sigmas do not explain (`excess_spread`)."""
    names = [n for gi in gis for n in groups[gi]]
    sep_of = {n: gi for gi, members in enumerate(groups) for n in members}
    fixed = {sep_of[n]: images[n].prior_focal for n in images if images[n].prior_focal is not None}
    separate = fit_focals(estimates, sep_of, fixed)
    known = [gi for gi in gis if gi in separate.focal]
    if len(known) < 2:
        return SharingDecision(label, SharingVerdict.UNDECIDED, "fewer than two identified pair by pair")
    joint_of = {n: (gis[0] if sep_of[n] in gis else sep_of[n]) for n in sep_of}
    joint = fit_focals(estimates, joint_of, fixed)
    per_merge = (joint.chi2 - separate.chi2) / (len(known) - 1)
    spread = float(np.std(np.log([separate.focal[gi] for gi in known])))
    # What the images' own uncertainties do not explain: how far one image's focal may be from the
    # shared one if they are not one camera after all (its sigma covers it).
    excess = float(np.sqrt(max(0.0, spread**2 - np.mean([separate.sigma[gi] ** 2 for gi in known]))))
    share, evidence = _spread_evidence(spread, [separate.sigma[gi] for gi in known], options)
    verdict = (f"share one camera (its sigma at least {excess:.1%}, the spread beyond the images' own "
               "uncertainty)" if share else "are different cameras (or a zoom)")
    return SharingDecision(
        label, SharingVerdict.SHARED if share else SharingVerdict.SEPARATE,
        f"{len(known)} identified, focal spread {spread:.1%}{evidence}, chi-square increase per merged "
        f"image {per_merge:.2g}: {verdict}", tuple(names) if share else (), excess if share else 0.0)


def group_cameras(estimates: list[PairEstimate], images: dict[str, ImageInput],
                  options: CalibrationOptions) -> tuple[list[list[str]], list[SharingDecision]]:
    """Which images share one focal length, and why: the database's cameras, merged per image size as
    `options.share` says (a merge is checked again after mapping, `selection`)."""
    groups = _initial_groups(images)
    notes: list[SharingDecision] = []
    if options.share is ShareMode.NEVER:
        return groups, notes
    by_size: dict[tuple[int, int], list[int]] = {}
    for gi, members in enumerate(groups):
        img = images[members[0]]
        if img.prior_focal is None:
            by_size.setdefault((img.width, img.height), []).append(gi)
    merged: set[int] = set()
    new_groups: list[list[str]] = []
    for size, gis in by_size.items():
        if len(gis) < 2:
            continue
        names = [n for gi in gis for n in groups[gi]]
        if options.share is ShareMode.ALWAYS:
            decision = SharingDecision(_label(names, size), SharingVerdict.SHARED, "one camera (share = always)")
        else:
            decision = _judge_size_class(_label(names, size), gis, groups, estimates, images, options)
        notes.append(decision)
        if decision.verdict is SharingVerdict.SHARED:
            merged.update(gis)
            new_groups.append(names)
    groups = [g for gi, g in enumerate(groups) if gi not in merged] + new_groups
    return groups, notes


def _centred(pair: PairInput, images: dict[str, ImageInput]) -> np.ndarray:
    """F with the origin at both principal points, unit Frobenius norm."""
    (a, b), (c, d) = images[pair.name1].pp, images[pair.name2].pp
    G = np.array([[1, 0, 0], [0, 1, 0], [c, d, 1.0]]) @ pair.F @ np.array([[1, 0, a], [0, 1, b], [0, 0, 1.0]])
    return G / np.linalg.norm(G)


def pooled_shared_focal(pairs: list[PairInput], images: dict[str, ImageInput], names: set[str],
                        options: CalibrationOptions, *, seed: int, grid: int = 240, boot: int = 100
                        ) -> SharedFocal | None:
    """One focal for all images in `names` (one camera), from all their pairs at once (e.g. a camera
    moving forward while turning, where no pair identifies two free focal lengths).

    With f1 = f2 = f, E(f) = K^T F K must have two equal singular values; the cost of a pair is
    ((s1 - s2) / (s1 + s2))^2, robustly summed (Cauchy) over the pairs, minimised over a log grid of
    f from 0.2 to 5 times the larger image side, then polished by a parabola. The spread is the
    MAD of the minimisers over a bootstrap of the pairs. None when there is no interior minimum, or
    too few pairs agree on their own (forward motion gives every pair a different, flat minimum).
    The bootstrap draws with `seed`.
    """
    # A plane, a pure rotation or copies of one photo determine no F: they cannot say a focal either.
    use = [p for p in pairs if p.name1 in names and p.name2 in names and len(p.x1) >= options.min_inliers
           and p.homography_ratio <= options.max_homography_ratio and not p.not_separable]
    if len(use) < 2:
        return None
    side = max(max(images[n].width, images[n].height) for n in names)
    logf = np.log(side) + np.linspace(np.log(0.2), np.log(5.0), grid)
    f = np.exp(logf)
    G = np.array([_centred(p, images) for p in use])  # [P, 3, 3]
    D = np.stack([f, f, np.ones_like(f)], 1)  # [grid, 3]
    E = D[None, :, :, None] * G[:, None] * D[None, :, None, :]  # [P, grid, 3, 3]
    sv = np.linalg.svd(E, compute_uv=False)
    cost = ((sv[..., 0] - sv[..., 1]) / (sv[..., 0] + sv[..., 1])) ** 2  # [P, grid]
    # Cauchy-like robust cost (scale 0.01): a pair whose F is off cannot dominate the sum.
    robust = np.log1p(cost / 0.01**2)
    w = np.sqrt(np.array([len(p.x1) for p in use], float))

    def argmin(weights):
        total = weights @ robust
        k = int(np.argmin(total))
        if k == 0 or k == grid - 1:
            return None
        y0, y1, y2 = total[k - 1:k + 2]
        den = y0 - 2 * y1 + y2
        shift = 0.5 * (y0 - y2) / den if den > 0 else 0.0
        return logf[k] + shift * (logf[1] - logf[0])

    best = argmin(w)
    if best is None:
        return None
    own = logf[np.argmin(robust, axis=1)]
    agreement = float(np.mean(np.abs(own - best) < np.log(1.15)))
    if agreement < options.min_shared_agreement:
        logger.info("pooled shared focal %.0f px: only %.0f%% of %d pairs agree", np.exp(best),
                    100 * agreement, len(use))
        return None
    rng = np.random.default_rng(seed)
    draws = [argmin(w * rng.multinomial(len(use), np.full(len(use), 1 / len(use)))) for _ in range(boot)]
    draws = np.array([d for d in draws if d is not None])
    if len(draws) < boot // 2:
        return None
    sigma = max(geometry.robust_std(draws), options.min_pair_sigma)
    return SharedFocal(float(np.exp(best)), float(sigma), len(use))


def pool_unidentified(pairs: list[PairInput], images: dict[str, ImageInput], group_of: dict[str, int],
                      fit: GroupFit, options: CalibrationOptions, *, seed: int
                      ) -> tuple[dict[frozenset[str], SharedFocal | None], list[SharingDecision]]:
    """Size classes none of whose images the pairs identify (`fit`): each assumed one camera, with one
    focal from all its pairs (None: left to bundle adjustment), and why."""
    classes: dict[tuple[int, int], set[str]] = {}
    for n, img in images.items():
        if img.prior_focal is None:
            classes.setdefault((img.width, img.height), set()).add(n)
    merged: dict[frozenset[str], SharedFocal | None] = {}
    notes = []
    for size, names in classes.items():
        if len(names) < 2 or any(group_of[n] in fit.focal for n in names):
            continue
        res = pooled_shared_focal(pairs, images, names, options, seed=seed)
        if res is None or res.sigma > options.max_shared_sigma:
            why = "the pairs disagree" if res is None else f"spread {res.sigma:.0%}"
            notes.append(SharingDecision(
                _label(names, size), SharingVerdict.SHARED,
                f"no pair identifies a focal, nor do all pairs together ({why}); assumed one camera (same "
                "size, nothing against it), left to COLMAP's bundle adjustment from its default start"))
            res = None
        else:
            notes.append(SharingDecision(
                _label(names, size), SharingVerdict.SHARED,
                f"no pair identifies a focal on its own (two free focal lengths); assumed one camera, whose "
                f"focal {res.focal:.0f} px (spread {res.sigma:.1%}) was fitted to {res.num_pairs} pairs at once"))
        merged[frozenset(names)] = res
    return merged, notes

"""One focal length per image, or per shared camera, from the Hartley estimates of many pairs.

Pure numpy (no pycolmap). The stages, each a function:

1. `solve_pairs`: Hartley's focal lengths of every pair's robust F, with a bootstrap over the pair's
   inliers that measures how well the pair determines them: a 2 x 2 covariance of (log f1, log f2).
   The two errors are strongly correlated (a pair fixes their ratio better than their scale), which
   is why a pair is one 2-D measurement, not two independent ones.
2. `fit_focals`: the joint refinement: generalised least squares over all usable pairs' measurements,
   one log-focal per camera group, Cauchy-reweighted (IRLS) so that a wrong pair cannot drag the
   rest. It is linear in log f, so it is solved exactly, with its covariance.
3. `group_cameras`: images of one size are taken as one camera when a shared focal explains the
   pairs as well as separate ones do (a chi-square test), or as the user asks.

4. `pooled_shared_focal`: one focal for a size class no pair identifies on its own, from all of
   its pairs at once (equal focal lengths are identifiable where two free ones are not).

Focal lengths are in pixels; principal points are known (COLMAP's convention, pixel centre at 0.5).
What was tried and dropped is in docs/measurements.md ("Calibration").
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np
from scipy.special import chdtri  # the chi-square's inverse survival function (scipy.stats: 0.3 s to import)

from colmap_hartley.calibrate import pair_blocks
from colmap_hartley.calibrate.principal import PrincipalPointMode, PrincipalPointPrior, principal_point_priors
from colmap_hartley.solver import geometry, hartley
from colmap_hartley.statuses import describe
from colmap_hartley.validation import OptionError, check_fields

logger = logging.getLogger(__name__)


class ShareMode(StrEnum):
    AUTO = "auto"  # one focal for images of one size when the pairs agree
    ALWAYS = "always"
    NEVER = "never"


class PairStatus(StrEnum):
    """What a pair says about its two focal lengths. The first five are the solver's own outcomes."""

    OK = "ok"
    INVALID = hartley.Status.INVALID.value
    NO_REAL_ROOT = hartley.Status.NO_REAL_ROOT.value
    NEGATIVE_K2 = hartley.Status.NEGATIVE_K2.value
    DEGENERATE = hartley.Status.DEGENERATE.value
    TOO_FEW_INLIERS = "too few inliers"
    PLANAR = "degenerate: planar scene or pure rotation"
    ILL_CONDITIONED = "ill-conditioned"  # optical axes nearly coplanar, or unstable under resampling
    IMPLAUSIBLE = "implausible focal length"
    NOT_SEPARABLE = "distortion and focal not separable"  # the lens's uncertainty alone moves the focal


class FocalStatus(StrEnum):
    """How far an image's focal length can be trusted."""

    OK = "ok"  # backed by well-conditioned pairs, sigma within `max_pair_sigma`
    PRIOR = "prior"  # the user's own value, kept
    SHARED = "shared"  # known only through its camera group
    WEAK = "weak"  # a value, but a loose one
    UNIDENTIFIABLE = "unidentifiable"  # no pair can tell: COLMAP's guess, bundle adjustment decides


class SharingVerdict(StrEnum):
    SHARED = "one camera"
    SEPARATE = "separate cameras"
    UNDECIDED = "undecided"  # too little evidence: left as they were


@dataclass(kw_only=True)
class CalibrationOptions:
    """How pairs are judged and combined (docs/measurements.md, "Calibration", for the figures)."""

    # Bootstrap resamples of each pair's inliers: enough for a spread, cheap with the batch solver.
    bootstrap_samples: int = 32
    # How far the principal point may be from the image centre (std, a fraction of the larger side).
    # Each pair's sensitivity to it (by finite differences) is propagated into the reported focal
    # sigma: near-degenerate pairs turn a small error there into a large one in the focal length.
    # It only informs the uncertainty (weighting or gating pairs by it made the fit worse). That is
    # for images of a camera's size; others may be cropped (`principal`), and with "auto" their
    # principal point may be anywhere in the image; "centre" / "unknown" say it for every image.
    principal_point_sigma: float = 0.01
    principal_point: PrincipalPointMode = PrincipalPointMode.AUTO
    # A pair's focal lengths are used only when this fraction of its resamples also gives real ones...
    min_ok_fraction: float = 0.8
    # ... and their spread (std of log f, ~ relative error) is below this.
    max_pair_sigma: float = 0.10
    # Below this conditioning a pair is reported ill-conditioned whatever its bootstrap says: the axes
    # (nearly) meet and a tight-looking estimate is still not to be trusted.
    min_conditioning: float = 0.02
    # Pairs with fewer inliers give no estimate.
    min_inliers: int = 30
    # A pair whose inliers a homography explains this well is a plane or a pure rotation: F, and so
    # the focal lengths, are not determined by it.
    max_homography_ratio: float = 0.9
    # Sharing one focal among images of one size: "auto" only on positive evidence that they are one
    # camera: their true focal spread (std of log f) is below `share_max_spread` with
    # `share_confidence`, judged from the separate estimates of at least three identified images
    # (two: both estimates within it, and their own sigmas that tight). Noise only widens a spread,
    # so a small measured spread bounds the true one, once its own sampling error is allowed for:
    # eleven photos through lenses 2.1 % apart measured 2.0-2.1 %, and under the measured spread alone
    # merged at one of four seeds of another bootstrap stream, 2-4 % off. A chi-square that does not reject the merge
    # is no such evidence (ten 1536x1024 photos at their own zoom, focal spread 28 %, passed it). A
    # merged camera's sigma is at least the spread its images' own sigmas do not explain. A merge is
    # checked again after mapping (`selection`).
    share: ShareMode = ShareMode.AUTO
    share_max_spread: float = 0.02
    share_confidence: float = 0.95
    # When no image of a size class is identified pair by pair, one focal shared by the class is
    # fitted to all its pairs at once (equal focal lengths are identifiable where two free ones are
    # not, e.g. a camera moving forward while turning); kept when its spread over a bootstrap of the
    # pairs is below this.
    max_shared_sigma: float = 0.10
    # ... and when at least this fraction of the pairs, each on its own, has its minimum within 15 %
    # of the pooled one (forward motion gives every pair a different, flat minimum).
    min_shared_agreement: float = 0.5
    # Smallest relative spread a pair's focal lengths get: the bootstrap cannot see every error
    # (principal point, distortion), so no pair is trusted beyond 0.3 %.
    min_pair_sigma: float = 0.003
    # Focal lengths outside [min, max] x the larger image side are implausible for any camera.
    focal_bounds: tuple[float, float] = (0.1, 20.0)

    def __post_init__(self):
        check_fields(self, non_negative=("bootstrap_samples", "principal_point_sigma", "min_conditioning",
                                         "min_inliers", "min_pair_sigma"),
                     positive=("max_pair_sigma", "share_max_spread", "max_shared_sigma"),
                     fractions=("min_ok_fraction", "share_confidence", "max_homography_ratio", "min_shared_agreement"))
        lo, hi = self.focal_bounds
        if not 0 < lo < hi:
            raise OptionError(f"focal_bounds: expected 0 < min < max, got {list(self.focal_bounds)}")


@dataclass(frozen=True)
class PairInput:
    """A verified pair: its robust F (x2^T F x1 = 0, pixels) and inlier correspondences [n, 2]."""

    name1: str
    name2: str
    F: np.ndarray
    x1: np.ndarray
    x2: np.ndarray
    homography_ratio: float = 0.0  # fraction of the inliers one homography also explains
    not_separable: str = ""  # why distortion and focal cannot be told apart in this pair ("" when they can)


@dataclass(frozen=True)
class ImageInput:
    """An image's size, principal point, and a focal length the user fixed (prior), if any."""

    name: str
    width: int
    height: int
    pp: tuple[float, float]
    camera_key: object = None  # images with the same key already share a camera in the database
    prior_focal: float | None = None


@dataclass
class PairEstimate:
    name1: str
    name2: str
    num_inliers: int
    f1: float
    f2: float
    status: PairStatus
    conditioning: float
    sigma1: float  # bootstrap spread of log f1 (~ relative error); inf when unknown
    sigma2: float
    ok_fraction: float  # fraction of bootstrap resamples with real focal lengths
    rho: float = 0.0  # bootstrap correlation of log f1 and log f2
    pp_jacobian: np.ndarray | None = None  # [2, 4] d(log f1, log f2) / d(pp1, pp2), per pixel
    pp_sensitivity: tuple[float, float] = (np.nan, np.nan)  # change of log f1, log f2 for a
    # principal-point error of principal_point_sigma in both images
    detail: str = ""  # why, for people

    @property
    def usable(self) -> bool:
        return self.status is PairStatus.OK

    @property
    def status_text(self) -> str:
        return describe(self.status, self.detail)


@dataclass
class ImageFocal:
    name: str
    focal: float | None  # pixels; None when it cannot be identified
    sigma: float  # relative (std of log f); inf when unknown
    status: FocalStatus
    num_pairs: int  # usable pairs behind the estimate
    group: int = -1  # camera group index in Calibration.groups
    sigma_noise: float = np.inf  # the part of `sigma` due to match noise (principal point known)
    detail: str = ""
    principal_point: PrincipalPointPrior | None = None  # where its focal assumes the principal point

    @property
    def status_text(self) -> str:
        return describe(self.status, self.detail)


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


@dataclass
class Calibration:
    images: dict[str, ImageFocal]
    pairs: list[PairEstimate]
    groups: list[list[str]]  # images that share one focal length
    sharing: list[SharingDecision] = field(default_factory=list)


# ------------------------------------------------------------------------------------------ pairs


def _bootstrap_fundamentals(x1: np.ndarray, x2: np.ndarray, samples: int, rng) -> np.ndarray:
    """Linear 8-point F (normalised, rank 2) of `samples` resamples with replacement: [B, 3, 3]."""
    n = len(x1)
    counts = rng.multinomial(n, np.full(n, 1.0 / n), size=samples).astype(float)  # [B, n]
    return geometry.eight_point(x1, x2, weights=counts)


def _log_covariance(f1: np.ndarray, f2: np.ndarray) -> tuple[float, float, float]:
    """Robust (sigma1, sigma2, rho) of (log f1, log f2): MAD scales, and the correlation from the MAD
    scales of the sum and difference of the standardised variables."""
    if len(f1) < 5:
        return np.inf, np.inf, 0.0
    l1, l2 = np.log(f1), np.log(f2)
    s1, s2 = geometry.robust_std(l1), geometry.robust_std(l2)
    if not (s1 > 0 and s2 > 0):
        return s1, s2, 0.0
    z1, z2 = (l1 - np.median(l1)) / s1, (l2 - np.median(l2)) / s2
    sp, sm = geometry.robust_std(z1 + z2) ** 2, geometry.robust_std(z1 - z2) ** 2
    rho = (sp - sm) / (sp + sm) if sp + sm > 0 else 0.0
    return s1, s2, float(np.clip(rho, -0.98, 0.98))


def solve_pairs(pairs: list[PairInput], images: dict[str, ImageInput], options: CalibrationOptions,
                *, seed: int) -> list[PairEstimate]:
    """Hartley's focal lengths of every pair, their status and bootstrap spread (resamples drawn
    with `seed`). All pairs' F (and all resamples) go through the batch solver in one call.
    """
    rng = np.random.default_rng(seed)
    if not pairs:
        return []
    pp1 = np.array([images[p.name1].pp for p in pairs], float)
    pp2 = np.array([images[p.name2].pp for p in pairs], float)
    F = np.array([p.F for p in pairs], float)
    f1, f2, status, cond = hartley.focal_lengths_batch(F, pp1, pp2)
    # Bootstrap: every pair's resamples, solved in one batch.
    B = options.bootstrap_samples
    boot = [_bootstrap_fundamentals(p.x1, p.x2, B, rng) if B and len(p.x1) >= 8 else np.zeros((0, 3, 3))
            for p in pairs]
    sizes = [len(b) for b in boot]
    if sum(sizes):
        bf1, bf2, bst, _ = hartley.focal_lengths_batch(
            np.concatenate(boot), np.repeat(pp1, sizes, axis=0), np.repeat(pp2, sizes, axis=0))
    J = _principal_point_jacobian(F, pp1, pp2, f1, f2)
    out: list[PairEstimate] = []
    lo = 0
    for i, p in enumerate(pairs):
        hi = lo + sizes[i]
        ok_b = bst[lo:hi] == 0 if sizes[i] else np.zeros(0, bool)
        frac = float(ok_b.mean()) if sizes[i] else 0.0
        s1, s2, rho = _log_covariance(bf1[lo:hi][ok_b], bf2[lo:hi][ok_b]) if sizes[i] else (np.inf, np.inf, 0.0)
        lo = hi
        st, detail = PairStatus(hartley.Status.from_code(status[i]).value), ""
        n_in = len(p.x1)
        max_side1 = max(images[p.name1].width, images[p.name1].height)
        max_side2 = max(images[p.name2].width, images[p.name2].height)
        lo_b, hi_b = options.focal_bounds
        ok = st is PairStatus.OK
        if p.not_separable:
            st, detail = PairStatus.NOT_SEPARABLE, p.not_separable
        elif n_in < options.min_inliers:
            st, detail = PairStatus.TOO_FEW_INLIERS, f"({n_in} < {options.min_inliers})"
        elif p.homography_ratio > options.max_homography_ratio:
            st, detail = PairStatus.PLANAR, f"({p.homography_ratio:.0%} of the inliers fit one homography)"
        elif ok and cond[i] < options.min_conditioning:
            st, detail = PairStatus.ILL_CONDITIONED, f"optical axes nearly coplanar (conditioning {cond[i]:.3g})"
        elif ok and (frac < options.min_ok_fraction or max(s1, s2) > options.max_pair_sigma):
            st, detail = (PairStatus.ILL_CONDITIONED, f"unstable under resampling (spread {max(s1, s2):.2g}, "
                                                      f"{frac:.0%} of resamples real)")
        elif ok and not (lo_b * max_side1 <= f1[i] <= hi_b * max_side1
                         and lo_b * max_side2 <= f2[i] <= hi_b * max_side2):
            st = PairStatus.IMPLAUSIBLE
        floor = options.min_pair_sigma
        shift = options.principal_point_sigma * np.array([max_side1, max_side1, max_side2, max_side2])
        sens = tuple(float(v) for v in np.linalg.norm(J[i] * shift, axis=1))
        out.append(PairEstimate(p.name1, p.name2, n_in, float(f1[i]), float(f2[i]), st, float(cond[i]),
                                max(s1, floor), max(s2, floor), frac, rho, J[i], sens, detail))
    return out


def _principal_point_jacobian(F, pp1, pp2, f1, f2, step: float = 0.5) -> np.ndarray:
    """d(log f1, log f2) / d(pp1x, pp1y, pp2x, pp2y) per pair, [P, 2, 4], by central differences of
    `step` pixels (NaN where a shifted solve fails)."""
    P = len(F)
    J = np.full((P, 2, 4), np.nan)
    for k in range(4):
        d = np.zeros((P, 4))
        d[:, k] = step
        plus = hartley.focal_lengths_batch(F, pp1 + d[:, :2], pp2 + d[:, 2:])
        minus = hartley.focal_lengths_batch(F, pp1 - d[:, :2], pp2 - d[:, 2:])
        with np.errstate(invalid="ignore", divide="ignore"):
            J[:, 0, k] = (np.log(plus[0]) - np.log(minus[0])) / (2 * step)
            J[:, 1, k] = (np.log(plus[1]) - np.log(minus[1])) / (2 * step)
    return J


# ------------------------------------------------------------------------------------------- fit


@dataclass
class GroupFit:
    focal: dict[int, float]  # group -> focal (pixels), for the groups the pairs identify
    sigma: dict[int, float]  # group -> std of log f: match noise and principal point
    chi2: float  # robust chi-square of the fit
    dof: int
    weights: np.ndarray  # IRLS weight of each usable pair
    sigma_noise: dict[int, float] = field(default_factory=dict)  # match noise alone


@dataclass
class Nuisance:
    """An error source that moves several pairs' focal estimates together (principal points, lens
    distortion): per pair the derivatives of (log f1, log f2) by some of its parameters, and the
    parameters' covariance. The fit must not count those pairs as independent evidence about it."""

    jacobians: dict[tuple[str, str], tuple[np.ndarray, list]]  # pair -> (J [2, k], parameter keys [k])
    cov: np.ndarray  # [m, m]
    index: dict  # parameter key -> row of cov


def principal_point_nuisance(estimates: list[PairEstimate], group_of: dict[str, int],
                             pp_sigma_px: dict[str, tuple[float, float]]) -> Nuisance:
    """The principal points, independent per camera group (the images of a shared camera move
    together), with std `pp_sigma_px` (pixels, per image, x and y)."""
    keys = sorted({(group_of[n], axis) for n in group_of for axis in (0, 1)})
    index = {k: i for i, k in enumerate(keys)}
    var = np.zeros(len(keys))
    for n, g in group_of.items():
        for axis in (0, 1):
            var[index[(g, axis)]] = pp_sigma_px.get(n, (0.0, 0.0))[axis] ** 2
    jac = {(e.name1, e.name2): (e.pp_jacobian, [(group_of[e.name1], 0), (group_of[e.name1], 1),
                                                (group_of[e.name2], 0), (group_of[e.name2], 1)])
           for e in estimates if e.pp_jacobian is not None}
    return Nuisance(jac, np.diag(var), index)


def fit_focals(estimates: list[PairEstimate], group_of: dict[str, int], fixed: dict[int, float],
               nuisances: list[Nuisance] = (), iterations: int = 20, cauchy: float = 3.0) -> GroupFit:
    """Generalised least squares of log f over the usable pairs, one unknown per free group.

    Each usable pair p between groups a and b measures (log f_a, log f_b) = (l1, l2) with the
    bootstrap covariance S_p; we minimise sum_p w_p r_p^T S_p^-1 r_p, r_p = (theta_a - l1, theta_b - l2),
    with Cauchy weights w_p on the Mahalanobis distance (IRLS). Groups in `fixed` (user priors,
    log f known) enter as constants. Groups reached by no usable pair are left out of the result.

    The weights come from the bootstrap (match noise) only. Each nuisance (principal points,
    distortion) is propagated through the same linear solution and added to the reported sigma:
    an error of one image's principal point moves all of its pairs together, which the fit must
    not count as independent evidence.
    """
    use = [e for e in estimates if e.usable]
    free = sorted({group_of[n] for e in use for n in (e.name1, e.name2)} - set(fixed))
    index = {g: i for i, g in enumerate(free)}
    if not use or not free:
        return GroupFit({}, {}, 0.0, 0, np.zeros(len(use)))
    P, G = len(use), len(free)
    meas = np.log(np.array([[e.f1, e.f2] for e in use]))
    cov = np.array([[[e.sigma1**2, e.rho * e.sigma1 * e.sigma2], [e.rho * e.sigma1 * e.sigma2, e.sigma2**2]]
                    for e in use])
    info = np.linalg.inv(cov)  # [P, 2, 2]
    # Each pair touches two unknowns: slot[p, i] is the free index of its image i (-1: fixed, whose
    # log f enters as the constant c); the normal equations are summed pair by pair (`pairfit`).
    slot = np.array([[index.get(group_of[e.name1], -1), index.get(group_of[e.name2], -1)] for e in use])
    c = np.array([[0.0 if index.get(group_of[n], -1) >= 0 else np.log(fixed[group_of[n]])
                   for n in (e.name1, e.name2)] for e in use])
    free_slot = slot >= 0
    safe = np.where(free_slot, slot, 0)

    def normal_equations(w):
        M = w[:, None, None] * info
        return pair_blocks.normal_equations(slot, M, np.einsum("pij,pj->pi", M, meas - c), G)

    def predicted(theta):
        return pair_blocks.at_slots(slot, theta) + c

    w = np.ones(P)
    theta = np.zeros(G)
    for _ in range(iterations):
        H, g = normal_equations(w)
        theta_new = np.linalg.lstsq(H, g, rcond=None)[0]
        r = predicted(theta_new) - meas
        d2 = np.einsum("pi,pij,pj->p", r, info, r)
        w = 1.0 / (1.0 + d2 / cauchy**2)
        converged = np.max(np.abs(theta_new - theta)) < 1e-10
        theta = theta_new
        if converged:
            break
    H, _ = normal_equations(w)
    dof = max(2 * P - G, 1)
    chi2 = float(np.sum(w * d2))
    Hinv = np.linalg.pinv(H)
    cov_theta = Hinv * max(1.0, chi2 / dof)  # scatter beyond the bootstraps widens it
    sig_noise = np.sqrt(np.maximum(np.diag(cov_theta), 0.0))
    # theta = H^-1 sum_p A_p^T w_p S_p^-1 (meas_p - c_p), linear in each pair's measurement, whose
    # derivative by a nuisance parameter is the pair's Jacobian column: D = d theta / d parameters.
    # gain[p] = w_p H^-1 A_p^T S_p^-1 [G, 2], A_p selecting the pair's free unknowns.
    if nuisances:
        cols = np.where(free_slot[:, None, :], Hinv[:, safe].transpose(1, 0, 2), 0.0)  # [P, G, 2]
        gain = w[:, None, None] * np.einsum("pai,pik->pak", cols, info)
    for nu in nuisances:
        D = np.zeros((G, len(nu.index)))
        for k, e in enumerate(use):
            J, keys = nu.jacobians.get((e.name1, e.name2), (None, ()))
            if J is None or not np.all(np.isfinite(J)):
                continue
            contrib = gain[k] @ J  # [G, columns]
            for col, key in enumerate(keys):
                D[:, nu.index[key]] += contrib[:, col]
        cov_theta += D @ nu.cov @ D.T
    sig = np.sqrt(np.maximum(np.diag(cov_theta), 0.0))
    return GroupFit({g: float(np.exp(theta[i])) for g, i in index.items()},
                    {g: float(sig[i]) for g, i in index.items()}, chi2, dof, w,
                    {g: float(sig_noise[i]) for g, i in index.items()})


def _initial_groups(images: dict[str, ImageInput]) -> list[list[str]]:
    """Images that already share a database camera stay together; every other image alone."""
    by_key: dict[object, list[str]] = {}
    for name, img in images.items():
        key = ("db", img.camera_key) if img.camera_key is not None else ("image", name)
        by_key.setdefault(key, []).append(name)
    return list(by_key.values())


def group_cameras(estimates: list[PairEstimate], images: dict[str, ImageInput],
                  options: CalibrationOptions) -> tuple[list[list[str]], list[SharingDecision]]:
    """Which images share one focal length, and why."""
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
        label = f"{len(names)} images of {size[0]}x{size[1]}"
        if options.share is ShareMode.ALWAYS:
            share = True
            notes.append(SharingDecision(label, SharingVerdict.SHARED, "one camera (share = always)"))
        else:
            sep_of = {n: gi for gi, members in enumerate(groups) for n in members}
            fixed = {sep_of[n]: images[n].prior_focal for n in images if images[n].prior_focal is not None}
            separate = fit_focals(estimates, sep_of, fixed)
            known = [gi for gi in gis if gi in separate.focal]
            if len(known) < 2:
                notes.append(SharingDecision(label, SharingVerdict.UNDECIDED, "fewer than two identified pair by pair"))
                continue
            joint_of = {n: (gis[0] if sep_of[n] in gis else sep_of[n]) for n in sep_of}
            joint = fit_focals(estimates, joint_of, fixed)
            per_merge = (joint.chi2 - separate.chi2) / (len(known) - 1)
            log_f = np.log([separate.focal[gi] for gi in known])
            spread = float(np.std(log_f))
            # What the images' own uncertainties do not explain: how far one image's focal may be
            # from the shared one if they are not one camera after all (its sigma covers it).
            excess = float(np.sqrt(max(0.0, spread**2 - np.mean([separate.sigma[gi] ** 2 for gi in known]))))
            if len(known) >= 3:
                # The evidence is the spread: the true one must be below the bound with
                # `share_confidence`, not only the measured one (k s^2 / sigma^2 ~ chi2(k - 1)).
                bound = spread * float(np.sqrt(len(known) / chdtri(len(known) - 1, options.share_confidence)))
                share = bound <= options.share_max_spread
                evidence = f" (true spread below {bound:.1%} with {options.share_confidence:.0%} confidence)"
            else:  # two images: their own sigmas must be that tight
                share = spread <= options.share_max_spread and max(
                    separate.sigma[gi] for gi in known) <= options.share_max_spread
                evidence = ""
            verdict = (f"share one camera (its sigma at least {excess:.1%}, the spread beyond the images' own "
                       "uncertainty)" if share else "are different cameras (or a zoom)")
            notes.append(SharingDecision(
                label, SharingVerdict.SHARED if share else SharingVerdict.SEPARATE,
                f"{len(known)} identified, focal spread {spread:.1%}{evidence}, chi-square increase per merged "
                f"image {per_merge:.2g}: {verdict}", tuple(names) if share else (), excess if share else 0.0))
        if share:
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
                        options: CalibrationOptions, *, seed: int, grid: int = 240, boot: int = 100):
    """One focal for all images in `names` (one camera), from all their pairs at once.

    With f1 = f2 = f, E(f) = K^T F K must have two equal singular values; the cost of a pair is
    ((s1 - s2) / (s1 + s2))^2, robustly summed (Cauchy) over the pairs, minimised over a log grid of
    f from 0.2 to 5 times the larger image side, then polished by a parabola. The spread is the
    MAD of the minimisers over a bootstrap of the pairs. Returns (f, sigma, number of pairs) or None
    when there is no interior minimum. The bootstrap draws with `seed`.
    """
    use = [p for p in pairs if p.name1 in names and p.name2 in names and len(p.x1) >= options.min_inliers]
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
    return float(np.exp(best)), float(sigma), len(use)


# ------------------------------------------------------------------------------------------ entry


def calibrate(pairs: list[PairInput], images: dict[str, ImageInput], options: CalibrationOptions, *,
              seed: int, nuisances: list[Nuisance] = ()) -> Calibration:
    """Per-image focal lengths from the pairs, with status, uncertainty and camera sharing.
    `nuisances` beyond the principal points (lens distortion) widen the reported sigmas."""
    estimates = solve_pairs(pairs, images, options, seed=seed)
    groups, notes = group_cameras(estimates, images, options)
    floor = {n: d.excess_spread for d in notes for n in d.members}
    group_of = {n: g for g, members in enumerate(groups) for n in members}
    fixed = {group_of[n]: images[n].prior_focal for n in images if images[n].prior_focal is not None}
    pp_prior = principal_point_priors({n: (im.width, im.height) for n, im in images.items()},
                                      {n: im.pp for n, im in images.items()}, options.principal_point_sigma,
                                      options.principal_point)
    pp_sigma = {n: p.sigma_px for n, p in pp_prior.items()}
    fit = fit_focals(estimates, group_of, fixed, [principal_point_nuisance(estimates, group_of, pp_sigma),
                                                  *nuisances])
    # Size classes none of whose images the pairs identify: one shared focal from all their pairs.
    merged: dict[frozenset, tuple[float, float, int] | None] = {}
    if options.share is not ShareMode.NEVER:
        classes: dict[tuple[int, int], set[str]] = {}
        for n, img in images.items():
            if img.prior_focal is None:
                classes.setdefault((img.width, img.height), set()).add(n)
        for size, names in classes.items():
            if len(names) < 2 or any(group_of[n] in fit.focal for n in names):
                continue
            res = pooled_shared_focal(pairs, images, names, options, seed=seed)
            label = f"{len(names)} images of {size[0]}x{size[1]}"
            if res is None or res[1] > options.max_shared_sigma:
                why = "the pairs disagree" if res is None else f"spread {res[1]:.0%}"
                notes.append(SharingDecision(
                    label, SharingVerdict.SHARED,
                    f"no pair identifies a focal, nor do all pairs together ({why}); assumed one camera (same "
                    "size, nothing against it), left to COLMAP's bundle adjustment from its default start"))
                res = None
            else:
                notes.append(SharingDecision(
                    label, SharingVerdict.SHARED,
                    f"no pair identifies a focal on its own (two free focal lengths); assumed one camera, whose "
                    f"focal {res[0]:.0f} px (spread {res[1]:.1%}) was fitted to {res[2]} pairs at once"))
            merged[frozenset(names)] = res
    if merged:
        groups = [g for g in groups if not any(set(g) <= m for m in merged)] + [sorted(m) for m in merged]
        group_of = {n: g for g, members in enumerate(groups) for n in members}
        fixed = {group_of[n]: images[n].prior_focal for n in images if images[n].prior_focal is not None}
        fit = fit_focals(estimates, group_of, fixed, [principal_point_nuisance(estimates, group_of, pp_sigma),
                                                      *nuisances])
    pooled = {group_of[next(iter(m))]: r for m, r in merged.items() if r is not None}
    unidentified_shared = {group_of[next(iter(m))] for m, r in merged.items() if r is None}
    usable_pairs = {n: 0 for n in images}
    for e in estimates:
        if e.usable:
            usable_pairs[e.name1] += 1
            usable_pairs[e.name2] += 1
    out: dict[str, ImageFocal] = {}
    for g, members in enumerate(groups):
        for n in members:
            k = usable_pairs[n]
            if images[n].prior_focal is not None:
                out[n] = ImageFocal(n, float(images[n].prior_focal), 0.0, FocalStatus.PRIOR, k, g)
            elif g in pooled:
                out[n] = ImageFocal(n, pooled[g][0], pooled[g][1], FocalStatus.SHARED, k, g,
                                    detail="one camera assumed")
            elif g in fit.focal:
                # "shared": known only through its camera group
                status, detail = (FocalStatus.OK if k else FocalStatus.SHARED), ""
                sigma = float(np.hypot(fit.sigma[g], floor.get(n, 0.0)))
                if sigma > options.max_pair_sigma:
                    status, detail = FocalStatus.WEAK, _weak_detail(sigma, pp_prior[n], len(images))
                out[n] = ImageFocal(n, fit.focal[g], sigma, status, k, g, fit.sigma_noise[g], detail)
            elif g in unidentified_shared:
                out[n] = ImageFocal(n, None, np.inf, FocalStatus.UNIDENTIFIABLE, 0, g,
                                    detail="degenerate or ill-conditioned pairs; one camera assumed, focal left to "
                                           "bundle adjustment")
            else:
                out[n] = ImageFocal(n, None, np.inf, FocalStatus.UNIDENTIFIABLE, 0, g,
                                    detail="no well-conditioned pair")
            out[n].principal_point = pp_prior[n]
    return Calibration(out, estimates, groups, notes)


def _weak_detail(sigma: float, prior: PrincipalPointPrior, num_images: int) -> str:
    """Why a focal is weak: near-degenerate pairs and the principal point's assumed error, or a
    principal point that may be anywhere (a cropped photo)."""
    by = f"{sigma:.0%}" if sigma <= 1.0 else "more than 100 %"
    if prior.source.known:
        return f"uncertain by {by} (near-degenerate pairs, principal point)"
    two = "; two views cannot determine a principal point" if num_images == 2 else ""
    return f"uncertain by {by} (principal point unknown: {prior.reason}{two})"

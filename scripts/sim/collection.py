"""One collection of the match-level bench: drawn cameras, keypoints and verified matches, with exact truth.

A collection is drawn from its seed alone (`draw_spec`, then `make_collection`), so that any row of the
bench can be rebuilt. Its photos are what a user brings: a scene shape and a camera path (`scenes`), one
camera for all or each its own zoom or look-alike lenses, a SIMPLE_RADIAL k1 per lens, off-centre crops and
resizes (which keep or move the principal point), pixel noise and outliers. Keypoints follow COLMAP's
convention (centre of the top-left pixel at (0.5, 0.5)); matches are what COLMAP's verification would keep:
the true correspondences plus mismatches that lie near their epipolar lines.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from scenes import SHAPES, SPECIAL, make_rig, sample_points

from colmap_hartley.colmap.database import ImageRecord, PairMatches, Snapshot, TwoViewConfig

NATIVE_SIZES = ((640, 480), (1024, 768), (1280, 960), (1536, 1024), (1600, 1200), (1920, 1080), (2048, 1536))
CAMERA_MODES = ("one", "zoom", "lookalike", "few")
LENS_MODES = ("none", "per_camera", "per_image")


@dataclass(frozen=True)
class Spec:
    """What was drawn for a collection (recorded with every result row)."""

    seed: int
    stratum: str
    num_views: int
    camera_mode: str  # one camera; each its own zoom; look-alike lenses; a few cameras
    lens_mode: str
    crop_fraction: float  # of the images cut to an off-centre window
    resize_fraction: float  # of the images resized
    noise_px: float
    outlier_ratio: float
    num_points: int
    keypoints_per_image: int  # what SIFT finds in a textured photo of that size
    size: tuple[int, int]
    focal_factor: float  # base focal / larger side
    lookalike_spread: float  # std of log f between look-alike lenses


def draw_spec(seed: int, stratum: str | None = None) -> Spec:
    """The collection's parameters, from its seed: one stratum in four is a special one."""
    rng = np.random.default_rng([seed, 1])
    if stratum is None:
        stratum = str(rng.choice(SPECIAL)) if rng.random() < 0.15 else str(rng.choice(SHAPES))
    views = int(np.clip(np.round(np.exp(rng.uniform(np.log(2), np.log(40)))), 2, 40))
    mode = str(rng.choice(CAMERA_MODES, p=[0.35, 0.3, 0.2, 0.15]))
    lens = str(rng.choice(LENS_MODES, p=[0.3, 0.4, 0.3]))
    crops = float(rng.choice([0.0, 0.0, 0.5, 1.0]))
    resizes = float(rng.choice([0.0, 0.0, 0.5]))
    size = NATIVE_SIZES[rng.integers(len(NATIVE_SIZES))]
    return Spec(seed=seed, stratum=stratum, num_views=views, camera_mode=mode, lens_mode=lens, crop_fraction=crops,
                resize_fraction=resizes, noise_px=float(rng.uniform(0.3, 1.2)),
                outlier_ratio=float(rng.uniform(0.0, 0.3)), num_points=int(rng.integers(20000, 40000)),
                keypoints_per_image=int(np.exp(rng.uniform(np.log(600), np.log(4000)))),
                size=(int(size[0]), int(size[1])), focal_factor=float(np.exp(rng.uniform(np.log(0.6), np.log(2.2)))),
                lookalike_spread=float(rng.uniform(0.01, 0.03)))


@dataclass
class ImageTruth:
    name: str
    camera: int  # the physical camera (same K, lens and size: one camera in truth)
    width: int
    height: int
    focal: float  # pixels
    pp: tuple[float, float]  # COLMAP's convention
    k1: float  # SIMPLE_RADIAL, normalised coordinates
    cropped: bool
    resized: bool
    R: list = field(repr=False, default_factory=list)  # cam_from_world
    t: list = field(repr=False, default_factory=list)


@dataclass
class Collection:
    spec: Spec
    images: dict[str, ImageTruth]
    snapshot: Snapshot
    num_pairs: int = 0

    def truth_json(self) -> dict:
        return {"spec": asdict(self.spec), "images": {n: asdict(t) for n, t in self.images.items()}}


def _cameras(spec: Spec, rng: np.random.Generator) -> list[tuple[int, float, float]]:
    """Per view: (physical camera, focal, k1)."""
    f0 = spec.focal_factor * max(spec.size)
    n = spec.num_views
    if spec.camera_mode == "one" or spec.stratum == "identical":
        cams = [0] * n
        focals = {0: f0}
    elif spec.camera_mode == "zoom":
        cams = list(range(n))
        focals = {i: f0 * float(np.exp(rng.uniform(0, np.log(2.5)))) for i in cams}
    elif spec.camera_mode == "lookalike":
        cams = list(range(n))
        focals = {i: f0 * float(np.exp(rng.normal(0, spec.lookalike_spread))) for i in cams}
    else:
        k = int(rng.integers(2, 4))
        cams = [int(c) for c in rng.integers(0, k, n)]
        focals = {i: f0 * float(np.exp(rng.uniform(-0.4, 0.4))) for i in range(k)}
    w, h = spec.size

    def lens(f: float) -> float:
        # k1 in [-0.25, 0.05], as strong as a lens can be that still maps the frame's corner one to one.
        corner2 = (w * w + h * h) / (4 * f * f)
        return float(rng.uniform(max(-0.25, -0.6 / (3 * corner2)), 0.05))

    lens_of_cam = {c: lens(focals[c]) for c in sorted(set(cams))}
    out = []
    for c in cams:
        if spec.lens_mode == "none":
            k1 = 0.0
        elif spec.lens_mode == "per_camera":
            k1 = lens_of_cam[c]
        else:
            k1 = lens(focals[c])
        out.append((c, focals[c], k1))
    if spec.lens_mode == "per_image":
        # Each image its own lens: no two images are one camera.
        out = [(i, f, k) for i, (_, f, k) in enumerate(out)]
    return out


def _distort(y: np.ndarray, k1: float) -> np.ndarray:
    return y * (1.0 + k1 * np.einsum("ni,ni->n", y, y))[:, None]


@dataclass(frozen=True)
class View:
    """One photo of a collection: its camera's full frame, where it was cut and how it was resized."""

    name: str
    camera: int
    frame: tuple[int, int]  # the camera's own image size
    focal: float  # in the full frame
    pp_full: np.ndarray  # principal point in the full frame
    k1: float
    crop: tuple[int, int, int, int] | None  # (x0, y0, w, h) in the full frame
    resize: float
    R: np.ndarray  # cam_from_world
    t: np.ndarray

    def truth(self) -> ImageTruth:
        off = np.zeros(2) if self.crop is None else np.array(self.crop[:2], float)
        w, h = self.frame if self.crop is None else self.crop[2:]
        size = (int(round(w * self.resize)), int(round(h * self.resize)))
        pp = tuple(float(v) for v in (self.pp_full - off) * self.resize)
        return ImageTruth(self.name, self.camera, size[0], size[1], self.focal * self.resize, pp, self.k1,
                          self.crop is not None, self.resize != 1.0, self.R.tolist(), self.t.tolist())


def draw_views(spec: Spec):
    """The scene (`scenes.Rig`) and the views of `spec`; the same for both levels of the bench."""
    rng = np.random.default_rng([spec.seed, 2])
    rig = make_rig(spec.stratum, rng, spec.num_views)
    cams = _cameras(spec, rng)
    w, h = spec.size
    # A camera's own principal point: within about 1 % of the larger side of the centre.
    pp_offset = {c: rng.normal(0, 0.007, 2) for c in sorted({c for c, _, _ in cams})}
    views = []
    for i, (cam, f, k1) in enumerate(cams):
        cropped = bool(rng.random() < spec.crop_fraction)
        resized = bool(rng.random() < spec.resize_fraction)
        crop = None
        if cropped:
            cw, ch = int(w * rng.uniform(0.5, 0.95)), int(h * rng.uniform(0.5, 0.95))
            crop = (int(rng.integers(0, w - cw + 1)), int(rng.integers(0, h - ch + 1)), cw, ch)
        s = float(rng.uniform(0.5, 0.95)) if resized else 1.0
        R = rig.R[i]
        pp = np.array([w / 2.0, h / 2.0]) + pp_offset[cam] * max(w, h)
        views.append(View(f"{i:04d}.jpg", int(cam), (w, h), f, pp, k1, crop, s, R, -R @ rig.C[i]))
    return rig, views


def make_collection(spec: Spec) -> Collection:
    """The collection of `spec`: truth and an in-memory database snapshot the stages can read."""
    rig, views = draw_views(spec)
    rng = np.random.default_rng([spec.seed, 3])
    X, N = sample_points(rng, rig.surfaces, spec.num_points)
    images, keypoints, observed = {}, {}, {}
    for v in views:
        truth = v.truth()
        Xc = X @ v.R.T + v.t
        front = Xc[:, 2] > 0.05 * rig.scale
        y = Xc[:, :2] / np.where(front, Xc[:, 2], 1.0)[:, None]
        off = np.zeros(2) if v.crop is None else np.array(v.crop[:2], float)
        x = (v.focal * _distort(y, v.k1) + v.pp_full - off) * v.resize
        inside = front & (x[:, 0] > 1) & (x[:, 1] > 1) & (x[:, 0] < truth.width - 1) & (x[:, 1] < truth.height - 1)
        C = -v.R.T @ v.t
        ray = X - C
        ray /= np.linalg.norm(ray, axis=1, keepdims=True)
        seen = inside & (np.einsum("ni,ni->n", ray, N) < -0.15)
        keep = min(0.9, spec.keypoints_per_image / max(int(seen.sum()), 1))
        idx = np.flatnonzero(seen & (rng.random(len(X)) < keep))
        noise = 0.05 if spec.stratum == "identical" else spec.noise_px
        keypoints[v.name] = x[idx] + rng.normal(0, noise, (len(idx), 2))
        observed[v.name] = (idx, ray[idx])
        images[v.name] = truth
    records = {n: ImageRecord(n, i + 1, i + 1, t.width, t.height, "SIMPLE_RADIAL",
                              (1.2 * max(t.width, t.height), t.width / 2, t.height / 2, 0.0), False)
               for i, (n, t) in enumerate(images.items())}
    pairs = _matches(np.random.default_rng([spec.seed, 4]), spec, images, keypoints, observed)
    snap = Snapshot(Path("simulated.db"), records, keypoints, pairs)
    return Collection(spec, images, snap, len(pairs))


def _true_F(a: ImageTruth, b: ImageTruth) -> np.ndarray:
    Ka = np.array([[a.focal, 0, a.pp[0]], [0, a.focal, a.pp[1]], [0, 0, 1]])
    Kb = np.array([[b.focal, 0, b.pp[0]], [0, b.focal, b.pp[1]], [0, 0, 1]])
    Ra, Rb = np.array(a.R), np.array(b.R)
    R = Rb @ Ra.T
    t = np.array(b.t) - R @ np.array(a.t)
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    return np.linalg.inv(Kb).T @ tx @ R @ np.linalg.inv(Ka)


def _epipolar_px(F, x1, x2) -> np.ndarray:
    h1 = np.c_[x1, np.ones(len(x1))]
    h2 = np.c_[x2, np.ones(len(x2))]
    l2 = h1 @ F.T
    l1 = h2 @ F
    e = np.abs(np.einsum("ni,ni->n", h2, l2))
    return np.maximum(e / np.hypot(l2[:, 0], l2[:, 1]), e / np.hypot(l1[:, 0], l1[:, 1]))


def _matches(rng, spec: Spec, images, keypoints, observed, min_matches: int = 15) -> list[PairMatches]:
    """What matching and COLMAP's verification leave: shared points seen from similar enough directions
    (SIFT's invariance ends near 50 degrees), and mismatches within 4 px of their epipolar lines."""
    names = sorted(images)
    out = []
    for a in range(len(names)):
        for b in range(a + 1, len(names)):
            na, nb = names[a], names[b]
            ia, ra = observed[na]
            ib, rb = observed[nb]
            common, ja, jb = np.intersect1d(ia, ib, return_indices=True)
            cos = np.einsum("ni,ni->n", ra[ja], rb[jb])
            keep = cos > np.cos(np.deg2rad(50))
            ja, jb = ja[keep], jb[keep]
            if len(ja) < min_matches:
                continue
            m = np.stack([ja, jb], 1)
            n_out = int(rng.binomial(len(m), spec.outlier_ratio))
            if n_out:
                cand = np.stack([rng.integers(0, len(ia), 20 * n_out), rng.integers(0, len(ib), 20 * n_out)], 1)
                F = _true_F(images[na], images[nb])
                near = _epipolar_px(F, keypoints[na][cand[:, 0]], keypoints[nb][cand[:, 1]]) < 4.0
                m = np.concatenate([m, cand[near][:n_out]])
            m = m[np.unique(m[:, 0], return_index=True)[1]]  # one match per keypoint, as mutual matching
            if len(m) >= min_matches:
                out.append(PairMatches(na, nb, m.astype(np.int64), TwoViewConfig.UNCALIBRATED, len(m)))
    return out

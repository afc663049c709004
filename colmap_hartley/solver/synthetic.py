"""Synthetic two-view scenes with exact ground truth, for tests, benchmarks and the paper's experiment.

Pure numpy. Conventions are COLMAP's: pixel coordinates with the centre of the top-left pixel at
(0.5, 0.5); `cam2_from_cam1` = (R, t) maps camera-1 coordinates to camera-2 coordinates,
X2 = R X1 + t, with |t| = 1; the fundamental matrix satisfies x2^T F x1 = 0 (Hartley's Q).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from colmap_hartley.solver.geometry import intrinsics, look_at, project, rotation, skew

Kind = Literal["general", "axes_intersect", "parallel_axes", "forward"]
KINDS: tuple[Kind, ...] = ("general", "axes_intersect", "parallel_axes", "forward")

# Image sizes seen in practice, from a webcam to a 12 MP phone.
IMAGE_SIZES = ((640, 480), (1024, 768), (1536, 1024), (1920, 1080), (4000, 3000))


@dataclass(frozen=True)
class TwoViewScene:
    """Two pinhole cameras, 3D points and their (possibly noisy) projections."""

    K1: np.ndarray  # [3, 3] intrinsics of camera 1 (pixels)
    K2: np.ndarray  # [3, 3]
    R: np.ndarray  # [3, 3] cam2_from_cam1 rotation
    t: np.ndarray  # [3] cam2_from_cam1 translation, unit norm
    points3D: np.ndarray  # [N, 3] in camera 1's frame
    x1: np.ndarray  # [N, 2] pixels in image 1 (noise included)
    x2: np.ndarray  # [N, 2]
    F: np.ndarray  # [3, 3] the true fundamental matrix, unit Frobenius norm
    size1: tuple[int, int]  # (width, height)
    size2: tuple[int, int]

    @property
    def f1(self) -> float:
        return float(self.K1[0, 0])

    @property
    def f2(self) -> float:
        return float(self.K2[0, 0])

    @property
    def pp1(self) -> np.ndarray:
        return self.K1[:2, 2].copy()

    @property
    def pp2(self) -> np.ndarray:
        return self.K2[:2, 2].copy()


def fundamental_from_pose(K1: np.ndarray, K2: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """F = K2^-T [t]_x R K1^-1 for X2 = R X1 + t, scaled to unit Frobenius norm."""
    F = np.linalg.inv(K2).T @ skew(t) @ R @ np.linalg.inv(K1)
    return F / np.linalg.norm(F)


def rotation_about(axis: np.ndarray, angle: float) -> np.ndarray:
    """The rotation of `angle` radians about `axis`."""
    return rotation(np.asarray(axis, float) / np.linalg.norm(axis) * angle)


def aimed_camera(centre: np.ndarray, target: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """Rotation cam_from_world of a camera at `centre` whose optical axis (+z) points at `target`,
    image y along world +y where it can (else +x), turned by `roll` about its axis."""
    z = np.asarray(target, float) - centre
    down = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 * np.linalg.norm(z) else np.array([1.0, 0.0, 0.0])
    return rotation_about(np.array([0.0, 0.0, 1.0]), roll) @ look_at(centre, target, -down)


def _random_camera(rng: np.random.Generator, focal_range: tuple[float, float], pp_offset: float):
    w, h = IMAGE_SIZES[rng.integers(len(IMAGE_SIZES))]
    # Log-uniform focal: as many wide as narrow lenses.
    f = w * float(np.exp(rng.uniform(np.log(focal_range[0]), np.log(focal_range[1]))))
    pp = np.array([w / 2.0, h / 2.0]) + rng.uniform(-pp_offset, pp_offset, 2) * np.array([w, h])
    return intrinsics(f, pp), (int(w), int(h))


def _pose(rng: np.random.Generator, kind: Kind, depth: float):
    """Camera 2's rotation (world = camera 1) and centre for each kind of configuration."""
    scene_centre = np.array([0.0, 0.0, depth])
    if kind == "forward":
        # Translation along the shared optical axis; a roll about it keeps the axes identical.
        C2 = np.array([0.0, 0.0, rng.uniform(0.1, 0.4) * depth * rng.choice([-1.0, 1.0])])
        return rotation_about(np.array([0.0, 0.0, 1.0]), rng.uniform(-np.pi, np.pi)), C2
    direction = rng.normal(size=3)
    direction[2] = 0.0
    direction /= np.linalg.norm(direction)
    C2 = direction * rng.uniform(0.2, 0.6) * depth + np.array([0.0, 0.0, rng.uniform(-0.2, 0.2) * depth])
    if kind == "parallel_axes":
        return np.eye(3), C2
    if kind == "axes_intersect":
        # Both cameras fixate a point of camera 1's optical axis: a ring or turntable.
        target = np.array([0.0, 0.0, depth * rng.uniform(0.7, 1.3)])
        return aimed_camera(C2, target, rng.uniform(-0.3, 0.3)), C2
    # Oblique: camera 2 looks at a point well off camera 1's axis, out of the plane of camera 1's axis
    # and the baseline, so that the optical axes are skew.
    normal = np.cross(np.array([0.0, 0.0, 1.0]), C2)
    normal /= np.linalg.norm(normal)
    target = scene_centre + normal * rng.uniform(0.1, 0.25) * depth * rng.choice([-1.0, 1.0])
    return aimed_camera(C2, target, rng.uniform(-0.5, 0.5)), C2


def _visible_points(
    rng: np.random.Generator, K1, size1, K2, size2, R, t, depth: float, n: int
) -> np.ndarray:
    """Points in camera 1's frame, seen inside both images at a positive depth, with depth variation."""
    found: list[np.ndarray] = []
    count = 0
    for _ in range(200):
        u = rng.uniform(0.0, size1[0], 4 * n)
        v = rng.uniform(0.0, size1[1], 4 * n)
        z = depth * rng.uniform(0.6, 1.4, 4 * n)
        X = np.linalg.solve(K1, np.stack([u, v, np.ones_like(u)])).T * z[:, None]
        X2 = X @ R.T + t
        ok = X2[:, 2] > 1e-3 * depth
        x2 = project(K2, X2[ok])
        inside = (x2[:, 0] >= 0) & (x2[:, 0] <= size2[0]) & (x2[:, 1] >= 0) & (x2[:, 1] <= size2[1])
        found.append(X[ok][inside])
        count += int(inside.sum())
        if count >= n:
            break
    X = np.concatenate(found)[:n]
    if len(X) < n:
        raise RuntimeError("the cameras share too little of their views; draw another configuration")
    return X


def random_two_view(
    rng: np.random.Generator,
    *,
    kind: Kind = "general",
    n_points: int = 100,
    noise_px: float = 0.0,
    focal_range: tuple[float, float] = (0.4, 4.0),
    pp_offset: float = 0.1,
) -> TwoViewScene:
    """A random two-view configuration with exact ground truth.

    `focal_range` is in multiples of the image width; principal points lie up to `pp_offset` (a
    fraction of the image size) off the centre. `kind` selects the geometry: "general" (oblique,
    skew optical axes: focal lengths identifiable), or one of the degenerate configurations for
    focal-from-F: "axes_intersect" (both cameras fixate one point), "parallel_axes" (no rotation),
    "forward" (motion along the shared optical axis).
    """
    if kind not in KINDS:
        raise ValueError(f"Unknown kind: {kind!r}; expected one of {KINDS}")
    depth = 10.0
    for _ in range(100):
        K1, size1 = _random_camera(rng, focal_range, pp_offset)
        K2, size2 = _random_camera(rng, focal_range, pp_offset)
        R2, C2 = _pose(rng, kind, depth)
        t = -R2 @ C2
        scale = np.linalg.norm(t)
        try:
            X = _visible_points(rng, K1, size1, K2, size2, R2, t, depth, n_points)
        except RuntimeError:
            continue
        t_unit, X_unit = t / scale, X / scale  # |t| = 1 fixes the scale of the structure
        x1 = project(K1, X_unit) + rng.normal(0.0, noise_px, (n_points, 2))
        x2 = project(K2, X_unit @ R2.T + t_unit) + rng.normal(0.0, noise_px, (n_points, 2))
        return TwoViewScene(
            K1=K1, K2=K2, R=R2, t=t_unit, points3D=X_unit, x1=x1, x2=x2,
            F=fundamental_from_pose(K1, K2, R2, t_unit), size1=size1, size2=size2,
        )
    raise RuntimeError("could not draw a configuration in which both cameras see the scene")


def paper_scene(rng: np.random.Generator, *, noise_px: float = 0.0, n_points: int = 25) -> TwoViewScene:
    """Hartley's section-4 experiment: 25 points, an oblique pair, both magnifications 1003.

    The paper does not give the image size or the placement; we take 1024 x 1024 images (the size of
    its aerial pair) with the principal point at the centre, a baseline of a third of the scene
    depth and camera 2 turned obliquely (axes skew) towards the points.
    """
    size = (1024, 1024)
    K = intrinsics(1003.0, np.array([512.0, 512.0]))
    depth = 10.0
    C2 = np.array([3.0, 1.0, 0.5])
    target = np.array([-0.8, 1.2, depth])
    R2 = aimed_camera(C2, target, roll=0.2)
    t = -R2 @ C2
    scale = np.linalg.norm(t)
    X = _visible_points(rng, K, size, K, size, R2, t, depth, n_points)
    t_unit, X_unit = t / scale, X / scale
    x1 = project(K, X_unit) + rng.normal(0.0, noise_px, (n_points, 2))
    x2 = project(K, X_unit @ R2.T + t_unit) + rng.normal(0.0, noise_px, (n_points, 2))
    return TwoViewScene(
        K1=K, K2=K.copy(), R=R2, t=t_unit, points3D=X_unit, x1=x1, x2=x2,
        F=fundamental_from_pose(K, K, R2, t_unit), size1=size, size2=size,
    )


def through_lens(x: np.ndarray, K: np.ndarray, k1: float) -> np.ndarray:
    """Pinhole pixels x [N, 2] of a camera K seen through COLMAP's SIMPLE_RADIAL lens k1 (focal-
    normalised, centred on the principal point)."""
    f, c = K[0, 0], K[:2, 2]
    y = (np.asarray(x, float) - c) / f
    return c + f * y * (1.0 + k1 * np.einsum("ni,ni->n", y, y))[:, None]


@dataclass(frozen=True)
class LensPair:
    """A two-view scene seen through one SIMPLE_RADIAL lens per image, noise and outliers added."""

    scene: TwoViewScene  # the pinhole geometry (its x1, x2 are noise-free)
    x1: np.ndarray  # [N, 2] observed pixels (inside both images)
    x2: np.ndarray
    k1: tuple[float, float]
    outlier: np.ndarray  # [N] bool


def random_lens_pair(rng: np.random.Generator, *, k1: tuple[float, float], noise_px: float = 0.5,
                     outlier_ratio: float = 0.1, n_points: int = 400, focal_range=(0.7, 1.5),
                     kind: Kind = "general") -> LensPair:
    """`random_two_view` (principal points at the centres) through the lenses `k1`; a fraction of the
    matches replaced by uniform outliers; points that leave an image dropped."""
    sc = random_two_view(rng, kind=kind, n_points=n_points, focal_range=focal_range, pp_offset=0.0)
    x1 = through_lens(sc.x1, sc.K1, k1[0]) + rng.normal(0, noise_px, sc.x1.shape)
    x2 = through_lens(sc.x2, sc.K2, k1[1]) + rng.normal(0, noise_px, sc.x2.shape)
    out = rng.random(len(x1)) < outlier_ratio
    x1[out] = rng.uniform([0, 0], sc.size1, (int(out.sum()), 2))
    x2[out] = rng.uniform([0, 0], sc.size2, (int(out.sum()), 2))
    inside = ((x1 >= 0) & (x1 <= sc.size1)).all(1) & ((x2 >= 0) & (x2 <= sc.size2)).all(1)
    return LensPair(sc, x1[inside], x2[inside], tuple(k1), out[inside])


@dataclass(frozen=True)
class ViewCamera:
    """One camera of a multi-view scene: size, intrinsics, cam_from_world (R, t)."""

    name: str
    size: tuple[int, int]
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray


@dataclass(frozen=True)
class MultiViewScene:
    cameras: list[ViewCamera]
    points3D: np.ndarray  # [N, 3] world
    x: dict[str, np.ndarray]  # per camera name: [N, 2] pixels of every point (noise added)
    visible: dict[str, np.ndarray]  # per camera name: [N] bool, in front and inside the image

    def fundamental(self, a: ViewCamera, b: ViewCamera) -> np.ndarray:
        """The exact F of image a -> image b (x_b^T F x_a = 0)."""
        R = b.R @ a.R.T
        return fundamental_from_pose(a.K, b.K, R, b.t - R @ a.t)


def random_multi_view(rng: np.random.Generator, *, n_images: int = 8, size: tuple[int, int] = (1536, 1024),
                      focal_range: tuple[float, float] = (0.9, 1.5), crop: tuple[float, float] | None = None,
                      noise_px: float = 0.0, n_points: int = 3000) -> MultiViewScene:
    """Cameras spread over a wide cap around a box of points, each looking at its own point of it
    (optical axes skew: focal lengths identifiable), focal lengths log-uniform in `focal_range` x
    the width. With `crop` = (lo, hi), each image is then cut to its own window of lo..hi of each
    side at a random position and kept at that size, as edited photos are: the focal stays, the
    principal point moves off the centre of the new image."""
    w, h = size
    X = rng.uniform([-2.0, -1.5, -1.5], [2.0, 1.5, 1.5], (n_points, 3))
    cameras, x, visible = [], {}, {}
    for i in range(n_images):
        az, el, dist = rng.uniform(-1.2, 1.2), rng.uniform(-0.2, 0.7), rng.uniform(6.0, 9.0)
        C = dist * np.array([np.sin(az) * np.cos(el), -np.sin(el), -np.cos(az) * np.cos(el)])
        R = aimed_camera(C, rng.uniform(-1.2, 1.2, 3), roll=rng.uniform(-0.4, 0.4))
        f = w * float(np.exp(rng.uniform(np.log(focal_range[0]), np.log(focal_range[1]))))
        pp, wi, hi = np.array([w / 2.0, h / 2.0]), w, h
        if crop is not None:
            wi, hi = int(w * rng.uniform(*crop)), int(h * rng.uniform(*crop))
            x0, y0 = rng.integers(0, w - wi + 1), rng.integers(0, h - hi + 1)
            pp = pp - np.array([x0, y0])
        K = intrinsics(f, pp)
        t = -R @ C
        Xc = X @ R.T + t
        name = f"{i:04d}.jpg"
        xi = project(K, Xc) + rng.normal(0.0, noise_px, (n_points, 2))
        cameras.append(ViewCamera(name, (wi, hi), K, R, t))
        x[name] = xi
        visible[name] = (Xc[:, 2] > 0.1) & (xi >= 0).all(1) & (xi <= (wi, hi)).all(1)
    return MultiViewScene(cameras, X, x, visible)

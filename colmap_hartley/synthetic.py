"""Synthetic two-view scenes with exact ground truth, for tests, benchmarks and the paper's experiment.

Pure numpy. Conventions are COLMAP's: pixel coordinates with the centre of the top-left pixel at
(0.5, 0.5); `cam2_from_cam1` = (R, t) maps camera-1 coordinates to camera-2 coordinates,
X2 = R X1 + t, with |t| = 1; the fundamental matrix satisfies x2^T F x1 = 0 (Hartley's Q).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from colmap_hartley.geometry import intrinsics, project, rotation, skew
from colmap_hartley.geometry import look_at as geometry_look_at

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


def look_at(centre: np.ndarray, target: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """Rotation cam_from_world of a camera at `centre` whose optical axis (+z) points at `target`,
    image y along world +y where it can (else +x), turned by `roll` about its axis."""
    z = np.asarray(target, float) - centre
    down = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 * np.linalg.norm(z) else np.array([1.0, 0.0, 0.0])
    return rotation_about(np.array([0.0, 0.0, 1.0]), roll) @ geometry_look_at(centre, target, -down)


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
        return look_at(C2, target, rng.uniform(-0.3, 0.3)), C2
    # Oblique: camera 2 looks at a point well off camera 1's axis, out of the plane of camera 1's axis
    # and the baseline, so that the optical axes are skew.
    normal = np.cross(np.array([0.0, 0.0, 1.0]), C2)
    normal /= np.linalg.norm(normal)
    target = scene_centre + normal * rng.uniform(0.1, 0.25) * depth * rng.choice([-1.0, 1.0])
    return look_at(C2, target, rng.uniform(-0.5, 0.5)), C2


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
    R2 = look_at(C2, target, roll=0.2)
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

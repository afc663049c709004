"""A built-in demo scene: rendered photographs of a small textured room with exactly known cameras.

The scene is a room corner (floor, back wall, left wall) with six boxes on the floor, every surface
covered with its own random texture of overlapping shapes so that SIFT finds thousands of features. The
images are rendered by ray casting in numpy (exact perspective, occlusion, 2x supersampling), so the truth
written to ``truth.json`` is exact, not estimated.

Why not ``pycolmap.synthesize_images``: it draws the same unwarped noise patch at every keypoint on a black
background, with no perspective or occlusion, at keypoint positions rounded to whole pixels; its cameras all
look exactly at the origin (the degenerate configuration for focal lengths from F). Here every camera has
its own focal length (0.8x to 2x the image width), stands at a distance proportional to it (a zoomed
camera steps back, so the scene keeps about the same size in the image), and is turned by a few degrees off
the common look-at point so that no two optical axes meet.

Conventions are COLMAP's: ``x = K (R X + t)`` with ``R, t`` = ``cam_from_world``, and the centre of the
top-left pixel at (0.5, 0.5).
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from colmap_hartley.solver import geometry

logger = logging.getLogger(__name__)

TRUTH_VERSION = 1
# Texels per world unit: the nearest camera sees about 100 image pixels per unit, so textures are sampled
# at about 1 texel per supersampled pixel (no aliasing, no blur).
_TEXELS_PER_UNIT = 200
_SUPERSAMPLE = 2
# Point the scene is framed around (world frame: z up, floor at z = 0, cameras on the -y side).
_SCENE_CENTRE = np.array([0.0, 0.3, 0.7])
# Distance from the scene centre of a camera whose focal length equals the image width; a camera with
# focal f stands at f / width times this, so the room fills its view whatever the zoom.
_DISTANCE_PER_UNIT_FOCAL = 6.5
# Perturbation candidates drawn per camera (see _place_cameras).
_PERTURB_CANDIDATES = 16
_LIGHT = np.array([0.35, -0.55, 0.76]) / np.linalg.norm([0.35, -0.55, 0.76])


@dataclass(frozen=True)
class CameraTruth:
    """True intrinsics and pose of one demo image (COLMAP conventions).

    Attributes:
        name: Image file name, relative to the image directory.
        width, height: Image size in pixels.
        focal: Focal length in pixels (``fx == fy``, no distortion: a PINHOLE / SIMPLE_PINHOLE camera).
        principal_point: ``(cx, cy)`` in pixels; the top-left pixel's centre is (0.5, 0.5).
        R: 3x3 rotation of ``cam_from_world``.
        t: Translation (3,) of ``cam_from_world``.
    """

    name: str
    width: int
    height: int
    focal: float
    principal_point: tuple[float, float]
    R: np.ndarray
    t: np.ndarray

    @property
    def K(self) -> np.ndarray:
        """The 3x3 calibration matrix."""
        return geometry.intrinsics(self.focal, self.principal_point)

    @property
    def center(self) -> np.ndarray:
        """The projection centre in world coordinates, ``-R^T t``."""
        return -self.R.T @ self.t

    def project(self, points_world: np.ndarray) -> np.ndarray:
        """Project world points (N, 3) to pixels (N, 2) in COLMAP's convention."""
        return geometry.project(self.K, np.asarray(points_world, float) @ self.R.T + self.t)

    def to_dict(self) -> dict:
        """JSON-serialisable form, as written to ``truth.json``."""
        return {
            "width": self.width,
            "height": self.height,
            "focal": self.focal,
            "principal_point": list(self.principal_point),
            "K": self.K.tolist(),
            "cam_from_world": {"R": self.R.tolist(), "t": self.t.tolist()},
            "center": self.center.tolist(),
        }

    @classmethod
    def from_dict(cls, name: str, d: dict) -> CameraTruth:
        """Inverse of :meth:`to_dict`."""
        return cls(
            name=name,
            width=int(d["width"]),
            height=int(d["height"]),
            focal=float(d["focal"]),
            principal_point=(float(d["principal_point"][0]), float(d["principal_point"][1])),
            R=np.array(d["cam_from_world"]["R"], float),
            t=np.array(d["cam_from_world"]["t"], float),
        )


@dataclass(frozen=True)
class DemoScene:
    """Where a demo scene was written, and its truth.

    Attributes:
        root: The output directory.
        image_dir: ``root / "images"``, holding the rendered images.
        truth_path: ``root / "truth.json"``.
        cameras: Truth per image, keyed by image name (sorted).
    """

    root: Path
    image_dir: Path
    truth_path: Path
    cameras: dict[str, CameraTruth]


@dataclass(frozen=True)
class Face:
    """A textured planar rectangle ``origin + a * u + b * v`` for ``u, v`` in [0, 1]."""

    origin: np.ndarray
    axis_u: np.ndarray
    axis_v: np.ndarray
    texture: np.ndarray  # float32 (rows, cols, 3) RGB in [0, 1]; columns run along axis_u


def load_truth(path: Path) -> dict[str, CameraTruth]:
    """Read the per-image truth from a ``truth.json`` written by :func:`make_demo_scene`."""
    data = json.loads(Path(path).read_text())
    if data.get("version") != TRUTH_VERSION:
        raise ValueError(f"Unknown truth.json version {data.get('version')!r} in {path}")
    return {name: CameraTruth.from_dict(name, d) for name, d in sorted(data["images"].items())}


def make_demo_scene(
    out_dir: Path,
    *,
    seed: int = 0,
    num_images: int = 6,
    width: int = 640,
    height: int = 480,
    focal_range: tuple[float, float] = (0.8, 2.0),
    perturb_deg: tuple[float, float] = (4.0, 8.0),
) -> DemoScene:
    """Render the demo scene into ``out_dir/images/`` and write ``out_dir/truth.json``.

    Args:
        out_dir: Output directory (created if missing; existing demo files are overwritten).
        seed: Seeds the textures, the focal assignment and the camera perturbations.
        num_images: Number of images (>= 2).
        width, height: Image size in pixels.
        focal_range: Focal lengths are spread evenly over this range, in units of the image width, and
            shuffled over the cameras.
        perturb_deg: Each camera's rotation is turned away from the exact look-at by an angle drawn
            uniformly from this range (degrees) about a random axis. ``(0, 0)`` gives the degenerate
            configuration where all optical axes meet at the scene centre.

    Returns:
        The paths and the per-image truth.
    """
    if num_images < 2:
        raise ValueError(f"num_images must be >= 2, got {num_images}")
    lo, hi = perturb_deg
    if not 0 <= lo <= hi:
        raise ValueError(f"perturb_deg must be an interval 0 <= lo <= hi, got {perturb_deg}")
    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    image_dir = out_dir / "images"
    image_dir.mkdir(parents=True, exist_ok=True)
    # Separate streams, so that changing the number of images does not change the textures.
    tex_rng, cam_rng = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(2))

    faces = _build_scene(tex_rng)
    cameras = _place_cameras(cam_rng, num_images, width, height, focal_range, perturb_deg)
    # Images of an earlier, larger demo in the same place would be reconstructed with no truth.
    names = {cam.name for cam in cameras}
    for stale in sorted(image_dir.glob("view_*.png")):
        if stale.stem[5:].isdigit() and stale.name not in names:
            logger.info("Removing %s left from an earlier demo scene", stale)
            stale.unlink()
    for cam in cameras:
        image = render(faces, cam)
        if not cv2.imwrite(str(image_dir / cam.name), cv2.cvtColor(image, cv2.COLOR_RGB2BGR)):
            raise OSError(f"Could not write {image_dir / cam.name}")

    truth = {
        "version": TRUTH_VERSION,
        "convention": "COLMAP: x = K (R X + t), R, t = cam_from_world; top-left pixel centre at (0.5, 0.5)",
        "camera_model": "PINHOLE (fx = fy = focal, no distortion)",
        "seed": seed,
        "images": {cam.name: cam.to_dict() for cam in cameras},
    }
    truth_path = out_dir / "truth.json"
    truth_path.write_text(json.dumps(truth, indent=2))
    logger.info(
        "Demo scene: %d images %dx%d, focal %.0f-%.0f px, in %s (%.1f s)",
        num_images,
        width,
        height,
        min(c.focal for c in cameras),
        max(c.focal for c in cameras),
        out_dir,
        time.perf_counter() - t0,
    )
    return DemoScene(
        root=out_dir,
        image_dir=image_dir,
        truth_path=truth_path,
        cameras={c.name: c for c in sorted(cameras, key=lambda c: c.name)},
    )


def principal_point_epipolar_distance(cam1: CameraTruth, cam2: CameraTruth) -> float:
    """Distance in pixels of image 2's principal point from the epipolar line of image 1's.

    It is zero exactly when the two optical axes meet (or are parallel), the configuration in which the
    two focal lengths cannot be recovered from F; a few pixels or less means near-degenerate.
    """
    cam2_from_cam1_R = cam2.R @ cam1.R.T
    cam2_from_cam1_t = cam2.t - cam2_from_cam1_R @ cam1.t
    tx = np.array(
        [
            [0.0, -cam2_from_cam1_t[2], cam2_from_cam1_t[1]],
            [cam2_from_cam1_t[2], 0.0, -cam2_from_cam1_t[0]],
            [-cam2_from_cam1_t[1], cam2_from_cam1_t[0], 0.0],
        ]
    )
    F = np.linalg.inv(cam2.K).T @ tx @ cam2_from_cam1_R @ np.linalg.inv(cam1.K)
    line = F @ np.array([*cam1.principal_point, 1.0])
    return float(abs(line @ np.array([*cam2.principal_point, 1.0])) / np.hypot(line[0], line[1]))


# --------------------------------------------------------------------------------------------------
# Scene


def make_texture(rng: np.random.Generator, size_u: float, size_v: float) -> np.ndarray:
    """A random texture of overlapping shapes for a face of the given size in world units."""
    cols = max(16, int(round(size_u * _TEXELS_PER_UNIT)))
    rows = max(16, int(round(size_v * _TEXELS_PER_UNIT)))
    # Each face has its own hue, so that a person can tell the surfaces apart; the shapes vary mostly in
    # brightness, which is what SIFT sees.
    hue = rng.uniform(0, 180)
    base = cv2.cvtColor(np.uint8([[[hue, 90, 170]]]), cv2.COLOR_HSV2RGB)[0, 0].astype(float)
    canvas = np.empty((rows, cols, 3), np.uint8)
    canvas[:] = base.astype(np.uint8)
    # About one shape per 15x15 texels: dense enough for thousands of SIFT keypoints per image, with
    # occlusions between shapes giving corners at many scales. Parameters drawn in bulk (speed).
    n = rows * cols // 225
    tints = 0.7 * base + 0.3 * rng.uniform(0, 255, (n, 3))
    colours = np.clip(tints * rng.uniform(0.25, 1.45, (n, 1)), 0, 255).astype(int)
    centres = np.stack([rng.integers(0, cols, n), rng.integers(0, rows, n)], axis=1)
    radii = np.clip(rng.lognormal(np.log(7.0), 0.6, n), 2, 45).astype(int)
    kinds = rng.integers(0, 4, n)
    shape = rng.uniform(0, 1, n)  # aspect of rectangles and ellipses
    angles = rng.uniform(0, 180, n)
    offsets = rng.normal(0, 1, (n, 3, 2))
    for k in range(n):
        colour = tuple(int(c) for c in colours[k])
        (x, y), r = (int(v) for v in centres[k]), int(radii[k])
        if kinds[k] == 0:
            cv2.circle(canvas, (x, y), r, colour, -1, cv2.LINE_AA)
        elif kinds[k] == 1:
            h = int(np.clip(r * (0.4 + 2.1 * shape[k]), 2, 60))
            cv2.rectangle(canvas, (x - r, y - h), (x + r, y + h), colour, -1)
        elif kinds[k] == 2:
            axes = (r, int(np.clip(r * (0.3 + 0.7 * shape[k]), 2, 45)))
            cv2.ellipse(canvas, (x, y), axes, float(angles[k]), 0, 360, colour, -1, cv2.LINE_AA)
        else:
            pts = (np.array([x, y]) + r * offsets[k]).astype(np.int32)
            cv2.fillPoly(canvas, [pts], colour, cv2.LINE_AA)
    # A slight blur so that the texture is band-limited before it is resampled by the renderer.
    return cv2.GaussianBlur(canvas, (0, 0), 0.8).astype(np.float32) / 255.0


def _box_faces(
    rng: np.random.Generator, centre_xy: tuple[float, float], size: tuple[float, float, float], yaw_deg: float
) -> list[Face]:
    """Top and four side faces of a box standing on the floor."""
    sx, sy, sz = size
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    ex = np.array([c, s, 0.0]) * sx
    ey = np.array([-s, c, 0.0]) * sy
    ez = np.array([0.0, 0.0, sz])
    corner = np.array([centre_xy[0], centre_xy[1], 0.0]) - ex / 2 - ey / 2
    sides = [
        (corner, ex, ez),
        (corner + ey, ex, ez),
        (corner, ey, ez),
        (corner + ex, ey, ez),
        (corner + ez, ex, ey),
    ]
    return [
        Face(o, a, b, make_texture(rng, np.linalg.norm(a), np.linalg.norm(b))) for o, a, b in sides
    ]


def _build_scene(rng: np.random.Generator) -> list[Face]:
    """The room corner and its six boxes (fixed layout; textures from ``rng``)."""
    faces = []
    for origin, a, b in [
        ((-3.0, -3.0, 0.0), (6.0, 0.0, 0.0), (0.0, 5.5, 0.0)),  # floor
        ((-3.0, 2.5, 0.0), (6.0, 0.0, 0.0), (0.0, 0.0, 2.5)),  # back wall
        ((-3.0, -1.0, 0.0), (0.0, 3.5, 0.0), (0.0, 0.0, 2.5)),  # left wall
    ]:
        a, b = np.array(a), np.array(b)
        faces.append(Face(np.array(origin), a, b, make_texture(rng, np.linalg.norm(a), np.linalg.norm(b))))
    # Boxes of several sizes and heights: depth structure, so that no plane explains most matches.
    faces += _box_faces(rng, (-1.3, 0.9), (1.2, 1.0, 1.1), 20.0)
    faces += _box_faces(rng, (1.2, 1.4), (0.9, 0.8, 1.8), -15.0)
    faces += _box_faces(rng, (0.4, -0.9), (1.1, 1.4, 0.6), 40.0)
    faces += _box_faces(rng, (-1.6, -1.7), (0.7, 0.7, 0.9), -30.0)
    faces += _box_faces(rng, (1.9, -1.2), (0.6, 0.9, 1.3), 10.0)
    faces += _box_faces(rng, (-0.2, 1.9), (0.8, 0.5, 0.8), 60.0)
    return faces


def _place_cameras(
    rng: np.random.Generator,
    num_images: int,
    width: int,
    height: int,
    focal_range: tuple[float, float],
    perturb_deg: tuple[float, float],
) -> list[CameraTruth]:
    """Cameras on an arc in front of the room, each looking near the scene centre."""
    focal_factors = rng.permutation(np.linspace(*focal_range, num_images))
    # An arc of +-35 deg around the -y axis: neighbours ~15 deg apart, enough parallax for triangulation,
    # not so much that SIFT stops matching across the arc.
    azimuths = np.radians(np.linspace(-35.0, 35.0, num_images) + rng.uniform(-3, 3, num_images))
    elevations = np.radians(rng.uniform(18.0, 35.0, num_images))
    cameras = []
    digits = max(2, len(str(num_images - 1)))  # names sort in the order of the arc
    for i in range(num_images):
        az, el = azimuths[i], elevations[i]
        direction = np.array([np.sin(az) * np.cos(el), -np.cos(az) * np.cos(el), np.sin(el)])
        center = _SCENE_CENTRE + direction * _DISTANCE_PER_UNIT_FOCAL * focal_factors[i]
        # Exact look-at (camera z toward the centre, camera y pointing down in the world).
        R_look = geometry.look_at(center, center - direction, up=np.array([0.0, 0.0, 1.0]))
        # Turn the camera off the look-at so that the optical axes do not meet (non-degenerate F). A
        # random turn can still leave a pair nearly degenerate by chance, so draw a few candidates and
        # keep the one that is best conditioned against the cameras placed so far.
        best, best_score = None, -np.inf
        for _ in range(_PERTURB_CANDIDATES if perturb_deg[1] > 0 else 1):
            angle = np.radians(rng.uniform(*perturb_deg))
            R = _turned(R_look, rng.normal(size=3), angle) if angle > 0 else R_look
            cam = CameraTruth(
                name=f"view_{i:0{digits}d}.png",
                width=width,
                height=height,
                focal=float(focal_factors[i] * width),
                principal_point=(width / 2.0, height / 2.0),
                R=R,
                t=-R @ center,
            )
            score = min((_pair_conditioning(cam, other) for other in cameras), default=0.0)
            if score > best_score:
                best, best_score = cam, score
        cameras.append(best)
    return cameras


def _turned(R: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    """R turned by `angle` radians about `axis` (camera frame)."""
    return geometry.rotation(axis / np.linalg.norm(axis) * angle) @ R


def _pair_conditioning(cam1: CameraTruth, cam2: CameraTruth) -> float:
    """Principal-point-to-epipolar-line distance of a pair, in both directions (the smaller)."""
    return min(principal_point_epipolar_distance(cam1, cam2), principal_point_epipolar_distance(cam2, cam1))


# --------------------------------------------------------------------------------------------------
# Renderer


def _sky(ray_matrix: np.ndarray, w: int, h: int) -> np.ndarray:
    """A smooth, featureless background: colour per pixel (h * w, 3) from the world ray's elevation."""
    u = np.arange(w, dtype=np.float32) + 0.5
    v = (np.arange(h, dtype=np.float32) + 0.5)[:, None]
    d = [ray_matrix[k, 0] * u + ray_matrix[k, 1] * v + ray_matrix[k, 2] for k in range(3)]
    up = d[2] / np.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2)
    weight = np.clip(0.5 + 0.5 * up, 0.0, 1.0).reshape(-1, 1)
    return (1 - weight) * np.float32([0.86, 0.88, 0.90]) + weight * np.float32([0.62, 0.74, 0.90])


def _candidate_pixels(face: Face, R: np.ndarray, t: np.ndarray, K: np.ndarray, w: int, h: int) -> np.ndarray:
    """Flat indices of the pixels that may see ``face``: its projected bounding box.

    All pixels if the face reaches behind the camera (its projection is then unbounded).
    """
    corners = face.origin + np.array([[0, 0], [1, 0], [0, 1], [1, 1]]) @ np.stack([face.axis_u, face.axis_v])
    x_cam = corners @ R.T + t
    if np.any(x_cam[:, 2] <= 1e-6):
        return np.arange(w * h)
    x = x_cam @ K.T
    x = x[:, :2] / x[:, 2:3]
    # Pixel (i, j) has its centre at (i + 0.5, j + 0.5): keep those whose centre lies in the box.
    c0, r0 = np.maximum(np.floor(x.min(axis=0) - 0.5), 0).astype(int)
    c1, r1 = np.minimum(np.ceil(x.max(axis=0) + 0.5), [w, h]).astype(int)
    if c0 >= c1 or r0 >= r1:
        return np.empty(0, int)
    return (np.arange(r0, r1)[:, None] * w + np.arange(c0, c1)[None, :]).ravel()


def _sample(texture: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples (N, 3) of ``texture`` at texel coordinates ``x, y`` (N,), centres at integers."""
    # cv2.remap wants maps shorter than 32767 in each dimension: lay the samples out in rows of 1024.
    n = x.size
    pad = -n % 1024
    map_x = np.pad(x.astype(np.float32), (0, pad)).reshape(-1, 1024)
    map_y = np.pad(y.astype(np.float32), (0, pad)).reshape(-1, 1024)
    out = cv2.remap(texture, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(-1, 3)[:n]


def render(faces: list[Face], cam: CameraTruth, supersample: int = _SUPERSAMPLE) -> np.ndarray:
    """Ray-cast ``faces`` into an RGB uint8 image of ``cam``'s size.

    Rays go through supersampled pixel centres, then 2x2 (etc.) blocks are averaged; with COLMAP's
    convention the block average of pixel ``(i, j)`` is exactly the low-resolution pixel ``(i, j)``.
    """
    s = supersample
    w, h = cam.width * s, cam.height * s
    K = np.diag([s, s, 1.0]) @ cam.K
    ray_matrix = cam.R.T @ np.linalg.inv(K)  # pixel (u, v, 1) -> world direction with z_cam = 1
    center = cam.center

    depth = np.full(w * h, np.inf)
    image = _sky(ray_matrix, w, h)
    for face in faces:
        idx = _candidate_pixels(face, cam.R, cam.t, K, w, h)
        if idx.size == 0:
            continue
        # Rays through the candidate pixels' centres only (a full-frame ray array costs more than all
        # the faces together).
        pix = np.stack([idx % w + 0.5, idx // w + 0.5, np.ones(idx.size)], axis=1)
        rays = pix @ ray_matrix.T
        normal = np.cross(face.axis_u, face.axis_v)
        with np.errstate(divide="ignore", invalid="ignore"):
            # Ray parameter = depth along the camera's z axis, since every ray has z_cam = 1.
            lam = ((face.origin - center) @ normal) / (rays @ normal)
        hit = np.isfinite(lam) & (lam > 1e-6) & (lam < depth[idx])
        idx, lam, rays = idx[hit], lam[hit], rays[hit]
        rel = center + lam[:, None] * rays - face.origin
        fu = rel @ face.axis_u / (face.axis_u @ face.axis_u)
        fv = rel @ face.axis_v / (face.axis_v @ face.axis_v)
        inside = (fu >= 0) & (fu <= 1) & (fv >= 0) & (fv <= 1)
        idx, fu, fv = idx[inside], fu[inside], fv[inside]
        if idx.size == 0:
            continue
        rows, cols = face.texture.shape[:2]
        # cv2.remap addresses texel centres at integers; face coordinate 0 is the texture's left edge.
        colour = _sample(face.texture, fu * cols - 0.5, fv * rows - 0.5)
        # Two-sided Lambert shading, constant per face, so that surfaces of different orientation differ.
        shade = 0.55 + 0.45 * abs(float(normal @ _LIGHT) / np.linalg.norm(normal))
        image[idx] = colour * shade
        depth[idx] = lam[inside]

    image = image.reshape(h, w, 3)
    if s > 1:
        image = cv2.resize(image, (cam.width, cam.height), interpolation=cv2.INTER_AREA)
    return np.clip(image * 255.0 + 0.5, 0, 255).astype(np.uint8)

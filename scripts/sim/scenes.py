"""Scene shapes and camera paths of the simulation bench, with exact truth (pure numpy).

World frame: z up, metres. A scene is a set of textured rectangles (`Surface`); its 3D points are drawn on
them in clusters (SIFT finds features where the texture is, not uniformly). A camera path gives every view
its centre and the point it looks at; `cam_from_world` rotations follow COLMAP's convention
(x = K (R X + t), camera +z forward, +y down in the image).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SHAPES = ("room", "facade", "courtyard", "turntable", "street", "nearly_planar")
SPECIAL = ("identical", "rotation", "planar")
STRATA = SHAPES + SPECIAL


@dataclass(frozen=True)
class Surface:
    origin: np.ndarray  # [3] a corner
    u: np.ndarray  # [3] one edge (its length is the side)
    v: np.ndarray  # [3] the other edge
    normal: np.ndarray  # [3] unit, towards the side that can be seen

    @property
    def area(self) -> float:
        return float(np.linalg.norm(np.cross(self.u, self.v)))


def rect(origin, u, v, facing) -> Surface:
    """A rectangle whose normal points towards `facing` (a point on its visible side)."""
    origin, u, v = (np.asarray(a, float) for a in (origin, u, v))
    n = np.cross(u, v)
    n /= np.linalg.norm(n)
    if np.dot(np.asarray(facing, float) - (origin + 0.5 * (u + v)), n) < 0:
        n = -n
    return Surface(origin, u, v, n)


def box(centre, size) -> list[Surface]:
    """The five visible faces of a box standing on z = centre_z - size_z / 2 (no bottom)."""
    c, (sx, sy, sz) = np.asarray(centre, float), size
    lo = c - np.array([sx, sy, sz]) / 2
    ex, ey, ez = np.array([sx, 0, 0.0]), np.array([0, sy, 0.0]), np.array([0, 0, sz])
    out = [rect(lo + ez, ex, ey, c + 10 * ez), rect(lo, ex, ez, c - 10 * ey), rect(lo + ey, ex, ez, c + 10 * ey),
           rect(lo, ey, ez, c - 10 * ex), rect(lo + ex, ey, ez, c + 10 * ex)]
    return out


def sample_points(rng: np.random.Generator, surfaces: list[Surface], n: int) -> tuple[np.ndarray, np.ndarray]:
    """`n` points in texture clusters over the surfaces (by area), with their surface normals."""
    area = np.array([s.area for s in surfaces])
    n_clusters = max(8, n // 40)
    which = rng.choice(len(surfaces), size=n_clusters, p=area / area.sum())
    centres = rng.uniform(0, 1, (n_clusters, 2))
    spread = rng.uniform(0.02, 0.12, n_clusters)
    member = rng.integers(0, n_clusters, n)
    uv = np.clip(centres[member] + rng.normal(0, 1, (n, 2)) * spread[member, None], 0, 1)
    # A third of the points anywhere: texture is not only in clusters.
    anywhere = rng.random(n) < 0.33
    uv[anywhere] = rng.uniform(0, 1, (int(anywhere.sum()), 2))
    s_idx = which[member]
    P0 = np.array([s.origin for s in surfaces])[s_idx]
    U = np.array([s.u for s in surfaces])[s_idx]
    V = np.array([s.v for s in surfaces])[s_idx]
    N = np.array([s.normal for s in surfaces])[s_idx]
    return P0 + uv[:, :1] * U + uv[:, 1:] * V, N


def look_at(centre: np.ndarray, target: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """cam_from_world rotation of a camera at `centre` looking at `target`, world z up in the image."""
    z = np.asarray(target, float) - centre
    z /= np.linalg.norm(z)
    up = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.95 else np.array([0.0, 1.0, 0.0])
    x = np.cross(z, up)  # image right
    x /= np.linalg.norm(x)
    y = np.cross(z, x)  # image down
    R = np.stack([x, y, z])
    c, s = np.cos(roll), np.sin(roll)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]) @ R


def turned(R: np.ndarray, rng: np.random.Generator, deg: float) -> np.ndarray:
    """R turned by `deg` degrees about a random axis."""
    w = rng.normal(size=3)
    w *= np.deg2rad(deg) / np.linalg.norm(w)
    theta = np.linalg.norm(w)
    k = w / theta
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return (np.eye(3) + np.sin(theta) * Kx + (1 - np.cos(theta)) * Kx @ Kx) @ R


@dataclass(frozen=True)
class Rig:
    """Where the views are: a scene, and per view its rotation and centre."""

    surfaces: list[Surface]
    R: list[np.ndarray]  # cam_from_world
    C: list[np.ndarray]  # centres (world)
    scale: float  # a typical viewing distance (for the scene's relief and noise in metres)


def _room(rng, n):
    W, D, H = rng.uniform(5, 9), rng.uniform(5, 9), rng.uniform(2.5, 3.5)
    inside = np.array([0, D / 2, H / 2])
    s = [rect([-W / 2, 0, 0], [W, 0, 0], [0, D, 0], inside), rect([-W / 2, D, 0], [W, 0, 0], [0, 0, H], inside),
         rect([-W / 2, 0, 0], [0, D, 0], [0, 0, H], inside), rect([W / 2, 0, 0], [0, D, 0], [0, 0, H], inside)]
    for _ in range(rng.integers(2, 6)):
        size = rng.uniform(0.3, 1.2, 3)
        s += box([rng.uniform(-W / 3, W / 3), rng.uniform(D / 3, 0.85 * D), size[2] / 2], size)
    R, C = [], []
    for _ in range(n):
        c = np.array([rng.uniform(-W / 3, W / 3), rng.uniform(0.3, D / 3), rng.uniform(1.0, 1.9)])
        target = np.array([rng.uniform(-W / 4, W / 4), rng.uniform(0.55 * D, 0.9 * D), rng.uniform(0.3, 1.5)])
        R.append(turned(look_at(c, target, rng.uniform(-0.1, 0.1)), rng, 2.0))
        C.append(c)
    return Rig(s, R, C, D / 2)


def _facade(rng, n, relief=True):
    W, H = rng.uniform(12, 30), rng.uniform(6, 15)
    front = np.array([0, -10.0, H / 2])
    s = [rect([-W / 2, 0, 0], [W, 0, 0], [0, 0, H], front), rect([-W / 2, -8, 0], [W, 0, 0], [0, 8, 0], front)]
    if relief:
        for _ in range(rng.integers(4, 12)):
            size = np.array([rng.uniform(0.8, 3), rng.uniform(0.2, 1.5), rng.uniform(0.5, 2.5)])
            s += box([rng.uniform(-W / 2.5, W / 2.5), -size[1] / 2 + 0.01, rng.uniform(1, H - 1)], size)
    dist = rng.uniform(8, 18)
    span = rng.uniform(0.3, 1.0) * W
    R, C = [], []
    for i in range(n):
        x = -span / 2 + span * (i + rng.uniform(-0.3, 0.3)) / max(n - 1, 1)
        c = np.array([x, -dist * rng.uniform(0.8, 1.2), rng.uniform(1.4, 2.0)])
        target = np.array([x + rng.uniform(-0.3, 0.3) * dist, 0, rng.uniform(0.3, 0.7) * H])
        R.append(turned(look_at(c, target, rng.uniform(-0.1, 0.1)), rng, 2.0))
        C.append(c)
    return Rig(s, R, C, dist)


def _courtyard(rng, n):
    L, H = rng.uniform(15, 30), rng.uniform(6, 14)
    m = np.array([0, 0, H / 2])
    s = [rect([-L / 2, -L / 2, 0], [L, 0, 0], [0, L, 0], m + [0, 0, 5])]
    for a in range(4):
        ang = a * np.pi / 2
        d, e = np.array([np.cos(ang), np.sin(ang), 0]), np.array([-np.sin(ang), np.cos(ang), 0])
        s.append(rect(d * L / 2 - e * L / 2, e * L, [0, 0, H], m))
        for _ in range(rng.integers(1, 4)):
            size = np.array([rng.uniform(1, 3), rng.uniform(1, 3), rng.uniform(0.5, 2)])
            c = d * (L / 2 - size[0] / 2) + e * rng.uniform(-L / 3, L / 3) + np.array([0, 0, rng.uniform(1, H - 1)])
            s += box(c, size)
    R, C = [], []
    start = rng.uniform(0, 2 * np.pi)
    for i in range(n):
        # Walking around the middle, each view on one or two walls.
        t = start + 2 * np.pi * (i + rng.uniform(-0.3, 0.3)) / max(n, 3) * rng.uniform(0.4, 1.0)
        c = np.array([np.cos(t), np.sin(t), 0]) * rng.uniform(0.1, 0.3) * L + [0, 0, rng.uniform(1.4, 1.9)]
        look = t + np.pi + rng.uniform(-0.6, 0.6)
        target = np.array([np.cos(look), np.sin(look), 0]) * L / 2 + [0, 0, rng.uniform(0.3, 0.7) * H]
        R.append(turned(look_at(c, target, rng.uniform(-0.1, 0.1)), rng, 2.0))
        C.append(c)
    return Rig(s, R, C, L / 2)


def _turntable(rng, n):
    s = []
    for _ in range(rng.integers(3, 7)):
        size = rng.uniform(0.15, 0.6, 3)
        s += box([rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), size[2] / 2], size)
    s.append(rect([-1.5, -1.5, 0], [3, 0, 0], [0, 3, 0], [0, 0, 5]))
    radius, height = rng.uniform(2.0, 4.0), rng.uniform(0.3, 1.5)
    arc = rng.uniform(0.5, 2 * np.pi)
    R, C = [], []
    for i in range(n):
        t = arc * (i + rng.uniform(-0.2, 0.2)) / max(n, 2)
        c = np.array([radius * np.cos(t), radius * np.sin(t), height])
        # A turntable: every view fixates the object, to within a degree or two.
        R.append(turned(look_at(c, [0, 0, 0.3], 0.0), rng, rng.uniform(0.0, 2.0)))
        C.append(c)
    return Rig(s, R, C, radius)


def _street(rng, n):
    Wd, Lg, H = rng.uniform(8, 16), rng.uniform(40, 80), rng.uniform(6, 15)
    mid = np.array([0, Lg / 2, H / 2])
    s = [rect([-Wd / 2, 0, 0], [0, Lg, 0], [0, 0, H], mid), rect([Wd / 2, 0, 0], [0, Lg, 0], [0, 0, H], mid),
         rect([-Wd / 2, 0, 0], [Wd, 0, 0], [0, Lg, 0], mid + [0, 0, 5])]
    step = rng.uniform(0.5, 2.0)
    R, C = [], []
    for i in range(n):
        c = np.array([rng.uniform(-0.5, 0.5), 2 + i * step, rng.uniform(1.5, 1.8)])
        target = c + np.array([rng.uniform(-0.15, 0.15), 20, rng.uniform(-1, 2)])
        R.append(turned(look_at(c, target, rng.uniform(-0.05, 0.05)), rng, 1.0))
        C.append(c)
    return Rig(s, R, C, Wd)


def _plane(rng, n, relief: float):
    W = rng.uniform(10, 20)
    s = [rect([-W / 2, -W / 2, 0], [W, 0, 0], [0, W, 0], [0, 0, 10])]
    for _ in range(int(relief > 0) * rng.integers(3, 8)):
        h = relief * rng.uniform(0.3, 1.0)
        s += box([rng.uniform(-W / 3, W / 3), rng.uniform(-W / 3, W / 3), h / 2], [rng.uniform(0.5, 2),
                                                                                 rng.uniform(0.5, 2), h])
    dist = rng.uniform(6, 14)
    R, C = [], []
    for _ in range(n):
        c = np.array([rng.uniform(-W / 4, W / 4), rng.uniform(-W / 4, W / 4) - dist * 0.4, dist])
        target = np.array([rng.uniform(-W / 5, W / 5), rng.uniform(-W / 5, W / 5), 0])
        R.append(turned(look_at(c, target, rng.uniform(-0.5, 0.5)), rng, 3.0))
        C.append(c)
    return Rig(s, R, C, dist)


def _rotation(rng, n):
    rig = _room(rng, 1)
    c = rig.C[0]
    R = [rig.R[0]] + [turned(rig.R[0], rng, rng.uniform(5, 25)) for _ in range(n - 1)]
    return Rig(rig.surfaces, R, [c] * n, rig.scale)


def make_rig(stratum: str, rng: np.random.Generator, n: int) -> Rig:
    """The scene and the views of one collection of `stratum`."""
    if stratum == "room":
        return _room(rng, n)
    if stratum == "facade":
        return _facade(rng, n)
    if stratum == "courtyard":
        return _courtyard(rng, n)
    if stratum == "turntable":
        return _turntable(rng, n)
    if stratum == "street":
        return _street(rng, n)
    if stratum == "nearly_planar":
        return _plane(rng, n, relief=rng.uniform(0.02, 0.1))
    if stratum == "planar":
        return _plane(rng, n, relief=0.0)
    if stratum == "rotation":
        return _rotation(rng, n)
    if stratum == "identical":
        rig = _room(rng, 1)
        return Rig(rig.surfaces, rig.R * n, rig.C * n, rig.scale)
    raise ValueError(f"unknown stratum {stratum!r}")

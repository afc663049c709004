"""A model's observations, their reprojection residuals, and the trim of the outliers among them."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pycolmap

__all__ = ["Observations", "TrimStats", "observations", "residuals", "trim_outliers"]


@dataclass
class Observations:
    image_ids: np.ndarray  # [M]
    point_ids: np.ndarray  # [M]
    xy: np.ndarray  # [M, 2]
    # image -> its observations in the whole model, where these are a subset of its tracks
    # (`subsample_tracks`); None: these are all of them
    full_counts: dict[int, int] | None = None

    def share(self, rec: pycolmap.Reconstruction) -> dict[int, float] | None:
        """camera -> the share of its observations in the whole model that these hold (None: all): the
        factor from a covariance on these to one on the whole model."""
        if self.full_counts is None:
            return None
        kept: dict[int, int] = {}
        total: dict[int, int] = {}
        for iid, n in zip(*np.unique(self.image_ids, return_counts=True)):
            cid = rec.images[int(iid)].camera_id
            kept[cid] = kept.get(cid, 0) + int(n)
            total[cid] = total.get(cid, 0) + self.full_counts[int(iid)]
        return {c: kept[c] / total[c] for c in kept}

    @property
    def subsampled(self) -> bool:
        return self.full_counts is not None


@dataclass
class TrimStats:
    """What `trim_outliers` took out (report.json: model_selection.outliers_removed)."""

    observations: int
    removed: int
    sigma_px: float | None  # the robust sigma (None: nothing trimmed)
    bound_px: float | None
    points_before: int
    points_after: int


def observations(rec: pycolmap.Reconstruction) -> Observations:
    """Every (image, point3D, keypoint xy) of the registered images, in a fixed order."""
    im_ids, pt_ids, xys = [], [], []
    for image_id in sorted(rec.reg_image_ids()):
        image = rec.images[image_id]
        pts = image.get_observation_points2D()
        if not pts:
            continue
        im_ids.append(np.full(len(pts), image_id, dtype=np.int64))
        pt_ids.append(np.fromiter((p.point3D_id for p in pts), dtype=np.int64, count=len(pts)))
        xys.append(np.array([p.xy for p in pts], dtype=np.float64))
    if not im_ids:
        return Observations(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 2)))
    return Observations(np.concatenate(im_ids), np.concatenate(pt_ids), np.concatenate(xys))


def residuals(rec: pycolmap.Reconstruction, obs: Observations) -> np.ndarray:
    """Reprojection residuals [M, 2] (pixels) of `obs` in `rec`; NaN where the point is gone or behind."""
    out = np.full((len(obs.image_ids), 2), np.nan)
    for image_id in np.unique(obs.image_ids):
        sel = np.flatnonzero(obs.image_ids == image_id)
        image = rec.images[int(image_id)]
        ok = np.array([rec.exists_point3D(int(p)) for p in obs.point_ids[sel]])
        sel = sel[ok]
        if not len(sel):
            continue
        X = np.array([rec.points3D[int(p)].xyz for p in obs.point_ids[sel]])
        T = image.cam_from_world().matrix()
        Xc = X @ T[:, :3].T + T[:, 3]
        front = Xc[:, 2] > 1e-12
        proj = np.asarray(rec.cameras[image.camera_id].img_from_cam(Xc, check_cheirality=False))
        r = proj - obs.xy[sel]
        r[~front] = np.nan
        out[sel] = r
    return out


def _delete_observations(rec: pycolmap.Reconstruction, obs: Observations, bad: np.ndarray) -> None:
    """Delete the observations `obs[bad]` from `rec` (in place)."""
    index = {}  # (image, point3D) -> point2D indices
    for iid in np.unique(obs.image_ids[bad]):
        for j, p in enumerate(rec.images[int(iid)].points2D):
            if p.has_point3D():
                index.setdefault((int(iid), int(p.point3D_id)), []).append(j)
    for iid, pid in zip(obs.image_ids[bad], obs.point_ids[bad]):
        points2D = rec.images[int(iid)].points2D
        for j in index[(int(iid), int(pid))]:
            if points2D[j].point3D_id == pid:  # still there: deleting a short track took its others
                rec.delete_observation(int(iid), j)
                break


def trim_outliers(rec: pycolmap.Reconstruction, alpha: float) -> tuple[pycolmap.Reconstruction, TrimStats]:
    """A copy of `rec` without the observations whose reprojection error exceeds the (1 - alpha)
    quantile of a Gaussian error of the model's robust sigma: sqrt(-2 ln alpha) sigma, the chi-square
    bound with 2 dof, where sigma = median error / sqrt(2 ln 2) (the Rayleigh median, unmoved by the
    tail). Points left with fewer than two observations go (COLMAP's `delete_observation`)."""
    rec = pycolmap.Reconstruction(rec)
    obs = observations(rec)
    norm = np.hypot(*residuals(rec, obs).T)
    points_before = rec.num_points3D()
    if alpha <= 0 or not np.isfinite(norm).any():
        return rec, TrimStats(int(len(norm)), 0, None, None, points_before, points_before)
    sigma = float(np.nanmedian(norm) / math.sqrt(2 * math.log(2)))
    bound = sigma * math.sqrt(-2 * math.log(alpha))
    bad = ~(norm <= bound)  # NaN (point behind the camera) counts as an outlier
    _delete_observations(rec, obs, bad)
    return rec, TrimStats(int(len(norm)), int(bad.sum()), sigma, bound, points_before, rec.num_points3D())


def noise_variance(rec: pycolmap.Reconstruction, num_intrinsics: int, obs: Observations | None = None) -> float:
    """RSS / dof of the model's reprojection errors (px^2), points and poses counted as parameters (3 per
    point, 6 per frame, less the gauge's 7) with `num_intrinsics`; `obs`: `observations(rec)` if given."""
    res = residuals(rec, obs if obs is not None else observations(rec))
    ok = np.isfinite(res[:, 0])
    frames = sum(1 for f in rec.frames.values() if f.has_pose)
    dof = 2 * int(ok.sum()) - (3 * rec.num_points3D() + 6 * frames - 7) - num_intrinsics
    return float(np.sum(res[ok] ** 2)) / max(dof, 1)

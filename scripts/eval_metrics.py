"""Metrics of scripts/evaluate.py: pure numpy, no pycolmap.

Conventions: a pose is (R, t) with x_cam = R X_world + t (COLMAP's cam_from_world, the same as the
datasets' gt.json); the camera centre is C = -R^T t. Angles are in degrees.
"""

from __future__ import annotations

import itertools
import math

import numpy as np

AUC_THRESHOLDS = (5.0, 10.0, 20.0)
_trapezoid = getattr(np, "trapezoid", None) or np.trapz  # numpy < 2 has only trapz


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of the rotation matrix R (degrees). atan2 of sin and cos rather than arccos of the
    trace: arccos near 1 resolves no angle below sqrt(2 eps) (1e-6 degrees), atan2 any."""
    s = np.linalg.norm([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2.0
    c = (np.trace(R) - 1.0) / 2.0
    return float(np.degrees(np.arctan2(s, c)))


def vector_angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na < 1e-12 or nb < 1e-12:
        return float("nan")
    return float(np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b)), np.dot(a, b))))


def centre(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    return -np.asarray(R).T @ np.asarray(t)


def relative_pose(Ri, ti, Rj, tj):
    """cam_j_from_cam_i of two cam_from_world poses."""
    R = Rj @ Ri.T
    return R, tj - R @ ti


def relative_pose_error(gt_i, gt_j, est_i, est_j) -> tuple[float, float]:
    """(rotation error, translation-direction angle) of the relative pose j-from-i, degrees.

    The translation angle is the full angle between the two directions (0-180): a reconstruction
    fixes the sign of the baseline, so there is no two-fold ambiguity as in an essential matrix.
    """
    Rg, tg = relative_pose(*gt_i, *gt_j)
    Re, te = relative_pose(*est_i, *est_j)
    return rotation_angle_deg(Re.T @ Rg), vector_angle_deg(te, tg)


def pose_auc(errors, thresholds=AUC_THRESHOLDS) -> list[float]:
    """Area under the recall-error curve up to each threshold, normalised to [0, 1].

    The standard definition of SuperGlue / LightGlue / PoseLib's posebench / GLOMAP's evaluation:
    recall(e) = fraction of pairs with error <= e; failed pairs carry an infinite error (they
    count in the denominator and never in the recall).
    """
    errors = np.asarray([e if e is not None and np.isfinite(e) else np.inf for e in errors], dtype=float)
    if errors.size == 0:
        return [float("nan")] * len(thresholds)
    errors = np.sort(errors)
    recall = (np.arange(len(errors)) + 1) / len(errors)
    errors = np.r_[0.0, errors]
    recall = np.r_[0.0, recall]
    out = []
    for t in thresholds:
        last = int(np.searchsorted(errors, t))
        r = np.r_[recall[:last], recall[last - 1]]
        e = np.r_[errors[:last], t]
        out.append(float(_trapezoid(r, x=e) / t))
    return out


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (s, R, t) minimising sum ||dst - (s R src + t)||^2 (Umeyama 1991). src, dst: [n, 3]."""
    src, dst = np.asarray(src, float), np.asarray(dst, float)
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    var_s = (xs**2).sum() / len(src)
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    s = float(np.trace(np.diag(D) @ S) / var_s) if var_s > 0 else 1.0
    t = mu_d - s * R @ mu_s
    return s, R, t


def aligned_pose_errors(gt: dict, est: dict) -> dict | None:
    """Per-image rotation (deg) and centre errors after aligning est centres to gt centres.

    ``gt``, ``est``: name -> (R, t), cam_from_world. Only names in both count; needs >= 3.
    Centre errors are in ground-truth units and, relative, in % of the ground-truth camera
    spread (RMS distance of the gt centres to their centroid over ALL gt images given).
    """
    names = sorted(n for n in est if n in gt)
    if len(names) < 3:
        return None
    Cg = np.array([centre(*gt[n]) for n in names])
    Ce = np.array([centre(*est[n]) for n in names])
    all_gt = np.array([centre(*gt[n]) for n in gt])
    spread = float(np.sqrt(((all_gt - all_gt.mean(0)) ** 2).sum(1).mean())) if len(all_gt) > 1 else float("nan")
    s, Ra, ta = umeyama(Ce, Cg)
    rot, cen = {}, {}
    for n, cg, ce in zip(names, Cg, Ce):
        Re = est[n][0] @ Ra.T  # est rotation expressed in the gt world frame
        rot[n] = rotation_angle_deg(Re.T @ gt[n][0])
        cen[n] = float(np.linalg.norm(s * Ra @ ce + ta - cg))
    return {"rotation_deg": rot, "centre": cen, "gt_spread": spread,
            "centre_rel_pct": {n: 100.0 * v / spread for n, v in cen.items()} if spread > 0 else {},
            "scale": s}


def pair_errors(gt: dict, est: dict, names: list[str]) -> list[dict]:
    """For every pair of ``names`` (sorted): rotation error, translation angle and their max
    (inf when either image is not in ``est``)."""
    out = []
    for a, b in itertools.combinations(sorted(names), 2):
        if a not in gt or b not in gt:
            continue
        if a in est and b in est:
            r, t = relative_pose_error(gt[a], gt[b], est[a], est[b])
            e = max(r, t) if np.isfinite(t) else math.inf
        else:
            r = t = e = math.inf
        out.append({"pair": [a, b], "rotation_deg": r, "translation_deg": t, "error_deg": e})
    return out


def stats(values) -> dict:
    """median / max / mean of the finite values (None when there are none)."""
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], dtype=float)
    if v.size == 0:
        return {"median": None, "max": None, "mean": None, "n": 0}
    return {"median": float(np.median(v)), "max": float(np.max(v)), "mean": float(np.mean(v)), "n": int(v.size)}

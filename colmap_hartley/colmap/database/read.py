"""The readers: images with their cameras, keypoints, verified pairs and the snapshot of them (read-only)."""

from __future__ import annotations

import logging
import os
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from colmap_hartley.colmap.database.connection import READ_TIMEOUT, connect_ro
from colmap_hartley.colmap.database.errors import DatabaseError
from colmap_hartley.colmap.database.records import (
    ImageRecord,
    PairMatches,
    Snapshot,
    TwoViewConfig,
    model_name,
    pair_id_to_image_pair,
)

logger = logging.getLogger(__name__)

__all__ = ["image_cameras", "names_with_features", "read_images", "read_keypoints", "read_pair_graph",
           "read_snapshot", "read_verified_pairs"]


def read_images(db_path: str | os.PathLike[str]) -> dict[str, ImageRecord]:
    """All images of the database with their cameras, keyed by image name."""
    conn = connect_ro(Path(db_path), READ_TIMEOUT)
    try:
        rows = conn.execute(
            "SELECT images.name, images.image_id, images.camera_id, cameras.width, cameras.height, "
            "cameras.model, cameras.params, cameras.prior_focal_length "
            "FROM images JOIN cameras ON images.camera_id = cameras.camera_id ORDER BY images.name"
        ).fetchall()
    finally:
        conn.close()
    out: dict[str, ImageRecord] = {}
    for name, image_id, camera_id, width, height, model, params, prior in rows:
        out[name] = ImageRecord(
            name=name,
            image_id=int(image_id),
            camera_id=int(camera_id),
            width=int(width),
            height=int(height),
            model=model_name(model),
            params=tuple(float(x) for x in np.frombuffer(params or b"", dtype="<f8")),
            has_prior_focal_length=bool(prior),
        )
    return out


def image_cameras(db_path: str | os.PathLike[str]) -> dict[str, int]:
    """name -> camera id of the images in the database; none when there is no file yet."""
    p = Path(db_path)
    if not p.exists():
        return {}
    conn = connect_ro(p, READ_TIMEOUT)
    try:
        return dict(conn.execute("SELECT name, camera_id FROM images"))
    finally:
        conn.close()


def names_with_features(db_path: str | os.PathLike[str]) -> set[str]:
    """Names of the images that have keypoints (rows > 0) and descriptors."""
    conn = connect_ro(Path(db_path), READ_TIMEOUT)
    try:
        rows = conn.execute("SELECT images.name FROM images JOIN keypoints USING (image_id) "
                            "JOIN descriptors USING (image_id) WHERE keypoints.rows > 0").fetchall()
    finally:
        conn.close()
    return {r[0] for r in rows}


def read_keypoints(db_path: str | os.PathLike[str], names: Iterable[str]) -> dict[str, np.ndarray]:
    """Keypoint positions of the named images: float64 [N, 2] in COLMAP pixel coordinates.

    COLMAP's convention is kept: the centre of the top-left pixel is (0.5, 0.5). Row i is
    keypoint index i, the index used by matches and by ``Image.points2D``. An image without
    keypoints maps to an empty [0, 2] array; an unknown name raises :class:`DatabaseError`.
    """
    names = list(names)
    conn = connect_ro(Path(db_path), READ_TIMEOUT)
    try:
        out: dict[str, np.ndarray] = {}
        for name in names:
            row = conn.execute("SELECT image_id FROM images WHERE name = ?", (name,)).fetchone()
            if row is None:
                raise DatabaseError(f"image {name!r} is not in database {db_path} (re-run feature extraction)")
            kp = conn.execute("SELECT rows, cols, data FROM keypoints WHERE image_id = ?", row).fetchone()
            if kp is None or not kp[0]:
                out[name] = np.zeros((0, 2), dtype=np.float64)
                continue
            nrows, ncols, data = kp
            arr = np.frombuffer(data, dtype="<f4").reshape(nrows, ncols)
            out[name] = arr[:, :2].astype(np.float64)
    finally:
        conn.close()
    return out


def _matches_blob(rows: int, cols: int, data: bytes | None) -> np.ndarray:
    if not rows or data is None:
        return np.zeros((0, 2), dtype=np.int64)
    return np.frombuffer(data, dtype="<u4").reshape(rows, cols)[:, :2].astype(np.int64)


def read_pair_graph(db_path: str | os.PathLike[str]) -> list[tuple[str, str, int, str]]:
    """Every verified pair as (name1, name2, inliers, configuration name), without the matches
    themselves: what the split into scenes needs. Empty when nothing was verified."""
    names = {v: k for k, v in TwoViewConfig.__dict__.items() if not k.startswith("_")}
    conn = connect_ro(Path(db_path), READ_TIMEOUT)
    try:
        id_to_name = dict(conn.execute("SELECT image_id, name FROM images"))
        rows = conn.execute("SELECT pair_id, rows, config FROM two_view_geometries").fetchall()
    finally:
        conn.close()
    out = []
    for pair_id, n, config in rows:
        id1, id2 = pair_id_to_image_pair(int(pair_id))
        if id1 in id_to_name and id2 in id_to_name:
            a, b = sorted((id_to_name[id1], id_to_name[id2]))
            out.append((a, b, int(n or 0), names.get(config, "UNDEFINED")))
    return sorted(out)


def read_verified_pairs(
    db_path: str | os.PathLike[str],
    min_inliers: int,
    *,
    include_watermarks: bool = False,
) -> list[PairMatches]:
    """Matched image pairs with at least ``min_inliers`` correspondences, sorted by (name1, name2).

    For a pair that has a two-view geometry row, its INLIER matches and config are used (a pair
    that failed verification, with 0 inliers, is therefore dropped). For a pair with raw matches
    but no two-view geometry (e.g. matching with verification skipped), the raw matches are
    returned with ``verified_config = TwoViewConfig.UNDEFINED``. WATERMARK pairs (matches on a
    logo or timestamp, not on the scene) are left out unless ``include_watermarks``.
    """
    conn = connect_ro(Path(db_path), READ_TIMEOUT)
    try:
        id_to_name = dict(conn.execute("SELECT image_id, name FROM images"))
        geoms = conn.execute("SELECT pair_id, rows, cols, data, config, F FROM two_view_geometries").fetchall()
        verified_ids = {g[0] for g in geoms}
        raw = [
            (pid, rows, cols, data, TwoViewConfig.UNDEFINED, None)
            for pid, rows, cols, data in conn.execute("SELECT pair_id, rows, cols, data FROM matches")
            if pid not in verified_ids
        ]
    finally:
        conn.close()
    out: list[PairMatches] = []
    for pair_id, rows, cols, data, config, f_blob in [*geoms, *raw]:
        if (rows or 0) < min_inliers:
            continue
        if config == TwoViewConfig.WATERMARK and not include_watermarks:
            continue
        id1, id2 = pair_id_to_image_pair(int(pair_id))
        if id1 not in id_to_name or id2 not in id_to_name:
            logger.warning("skipping pair %d: image id(s) not in the images table", pair_id)
            continue
        m = _matches_blob(rows, cols, data)
        F = None
        if f_blob is not None and len(f_blob) == 72:
            F = np.frombuffer(f_blob, dtype="<f8").reshape(3, 3).copy()
            if not np.any(F):
                F = None
        name1, name2 = id_to_name[id1], id_to_name[id2]
        if name2 < name1:  # order by name, not by the run-dependent id
            name1, name2, m = name2, name1, m[:, ::-1]
            F = None if F is None else F.T
        # Rows sorted: RANSAC samples by position, and COLMAP's order (by image id) varies from run to run.
        m = m[np.lexsort((m[:, 1], m[:, 0]))]
        out.append(
            PairMatches(name1, name2, np.ascontiguousarray(m), int(config), int(len(m)), F)
        )
    out.sort(key=lambda pm: (pm.name1, pm.name2))
    return out


def read_snapshot(db_path: str | os.PathLike[str], *, min_matches: int) -> Snapshot:
    """The database's images, keypoints and the pairs with at least `min_matches` verified matches."""
    images = read_images(db_path)
    return Snapshot(Path(db_path), images, read_keypoints(db_path, images),
                    read_verified_pairs(db_path, min_inliers=min_matches))

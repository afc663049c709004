"""Feature extraction and matching through pycolmap, on the CPU, only where work is missing.

Verified against pycolmap 4.2.1 on this project's machines (2 cores, no GPU):

* ``extract_features(db, image_dir, image_names=[...])`` imports the named images that are not in
  the database yet and extracts SIFT for them; images that already have keypoints AND
  descriptors are skipped by COLMAP itself (``IMAGE_EXISTS``). It creates the database when
  missing.
* An unreadable file (not an image) is skipped by COLMAP with a glog warning
  (``BITMAP_ERROR``) and never enters the database. A TRUNCATED JPEG, however, is decoded
  partially and imported with a handful of keypoints from the grey remainder: a 5 kB head of a
  1536x1024 JPEG gave 75 keypoints. :func:`ensure_features` therefore checks every JPEG for its
  end-of-image marker first and skips truncated ones with a logged warning.
* ``CameraMode.SINGLE`` refuses images whose size differs from the first one
  (``CAMERA_SINGLE_DIM_ERROR``, image skipped); a later SINGLE run would create a second camera
  unless ``ImageReaderOptions.existing_camera_id`` is set, which is done here.
* Timing, one 1536x1024 fountain image, one thread, CPU: COLMAP defaults (``first_octave=-1``,
  i.e. the image upsampled 2x, ``max_num_features=8192``) 2.6 s and 10.4-12.1k keypoints
  (``max_num_features`` counts before the up-to-2 orientations per point are added);
  ``max_num_features=4096`` 2.2 s, 6.4-7.5k keypoints; ``first_octave=0`` 0.45 s, 3.8-4.4k
  keypoints (with 4096 or 8192: the cap is not reached). Upsampling is what costs.
* The ``match_*`` functions skip pairs that already have matches, and run geometric
  verification (``TwoViewGeometryOptions``) on the new ones; a pair of two cameras that both
  have ``has_prior_focal_length`` is verified as CALIBRATED (E), otherwise UNCALIBRATED (F).
  Vocabulary-tree matching needs a tree file (there is no network to download one).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Iterable
from pathlib import Path

import pycolmap

from .database import check_database, read_images

logger = logging.getLogger(__name__)

__all__ = [
    "IMAGE_EXTENSIONS",
    "ensure_features",
    "ensure_matches",
    "is_truncated_jpeg",
    "list_images",
]

#: File name endings treated as images (case-insensitive); other files are ignored.
IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".pgm", ".ppm", ".pnm", ".webp")

_CAMERA_MODES = {
    "per_image": pycolmap.CameraMode.PER_IMAGE,
    "single": pycolmap.CameraMode.SINGLE,
    "per_folder": pycolmap.CameraMode.PER_FOLDER,
}


def list_images(image_path: str | os.PathLike[str]) -> list[str]:
    """Image names under ``image_path`` as COLMAP names them: relative, '/'-separated, sorted."""
    root = Path(image_path)
    if not root.is_dir():
        raise FileNotFoundError(f"image folder not found: {root}")
    names = []
    for p in root.rglob("*"):
        if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS and not p.name.startswith("."):
            names.append(p.relative_to(root).as_posix())
    return sorted(names)


def typical_max_side(image_path: str | os.PathLike[str], sample: int = 5) -> int | None:
    """The median longer side (pixels) of up to `sample` images of the folder (None if none reads)."""
    import cv2

    sides = []
    for name in list_images(image_path)[:sample]:
        im = cv2.imread(str(Path(image_path) / name), cv2.IMREAD_UNCHANGED)
        if im is not None:
            sides.append(max(im.shape[:2]))
    return int(sorted(sides)[len(sides) // 2]) if sides else None


def is_truncated_jpeg(path: str | os.PathLike[str]) -> bool:
    """True if ``path`` is a JPEG whose main image has no end-of-image marker (cut off).

    Walks the marker segments up to the first start-of-scan (so an EXIF thumbnail's own EOI is
    not mistaken for the image's), then looks for FF D9 after it. Entropy-coded data cannot
    contain FF D9 (byte stuffing), and data appended after the EOI (e.g. motion photos) does not
    matter. Non-JPEG files return False.
    """
    data = Path(path).read_bytes()
    if data[:2] != b"\xff\xd8":
        return False
    pos = 2
    while pos + 4 <= len(data):
        if data[pos] != 0xFF:
            return True  # broken header
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker == 0xDA:  # start of scan
            return data.find(b"\xff\xd9", pos) < 0
        if 0xD0 <= marker <= 0xD7 or marker == 0x01:  # markers without a length
            pos += 2
            continue
        pos += 2 + int.from_bytes(data[pos + 2 : pos + 4], "big")
    return True  # ran out of data before the first scan


def ensure_features(
    db_path: str | os.PathLike[str],
    image_path: str | os.PathLike[str],
    *,
    camera_mode: str = "per_image",
    camera_model: str = "SIMPLE_RADIAL",
    max_num_features: int = 8192,
    first_octave: int = -1,
    max_image_size: int = -1,
    num_threads: int = 2,
    image_names: Iterable[str] | None = None,
    on_progress: Callable[[int, int], None] | None = None,
    batch_size: int = 4,
) -> list[str]:
    """Import missing images and extract SIFT (CPU) for images that have no keypoints yet.

    ``camera_mode``: "per_image" (one camera per image: the case of unknown, different cameras),
    "single" (one camera for all; images of another size are skipped by COLMAP) or
    "per_folder". New cameras start at COLMAP's guess ``f = 1.2 * max(w, h)`` with
    ``has_prior_focal_length`` False (no EXIF) and the image centre as principal point.
    ``first_octave=0`` is about 5x faster than COLMAP's default -1 on 1536x1024 images at about
    a third of the keypoints. ``image_names`` restricts the work to these names (default: every
    image file under ``image_path``). Truncated JPEGs are skipped with a warning; files COLMAP
    cannot read are reported after extraction. Creates the database if it does not exist.
    Returns the names that could not be processed. ``on_progress(done, total)`` is called after
    every ``batch_size`` images (pycolmap's extractor reports no progress of its own, so the images
    go to it in batches when a callback is given).
    """
    if camera_mode not in _CAMERA_MODES:
        raise ValueError(f"camera_mode must be one of {sorted(_CAMERA_MODES)}, got {camera_mode!r}")
    db_path = Path(db_path)
    names = list_images(image_path) if image_names is None else sorted(set(image_names))
    skipped: list[str] = []
    good: list[str] = []
    for name in names:
        file = Path(image_path) / name
        if not file.is_file() or file.stat().st_size == 0:
            logger.warning("skipping %s: missing or empty file", name)
            skipped.append(name)
        elif is_truncated_jpeg(file):
            logger.warning("skipping %s: truncated JPEG (no end-of-image marker)", name)
            skipped.append(name)
        else:
            good.append(name)

    records = {}
    if db_path.exists():
        check_database(db_path)
        records = read_images(db_path)
    with_keypoints = _names_with_features(db_path) if records else set()
    todo = [n for n in good if n not in with_keypoints]
    if not todo:
        logger.info("features: all %d images already extracted", len(good))
        return skipped

    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = num_threads
    extraction.use_gpu = False
    extraction.max_image_size = max_image_size
    extraction.sift.max_num_features = max_num_features
    extraction.sift.first_octave = first_octave
    logger.info("extracting SIFT for %d image(s) (%d already done)", len(todo), len(good) - len(todo))
    # Import first, in name order, so that image ids do not depend on which extraction thread
    # finished first (they did: results changed from run to run with two threads).
    new = [n for n in todo if n not in records]
    if new:
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = camera_model
        if camera_mode == "single" and len({r.camera_id for r in records.values()}) == 1:
            reader.existing_camera_id = next(iter({r.camera_id for r in records.values()}))
        if not db_path.exists():
            pycolmap.Database.open(str(db_path)).close()
        pycolmap.import_images(str(db_path), str(image_path), _CAMERA_MODES[camera_mode], image_names=new,
                               options=reader)
    batches = [todo] if on_progress is None else [todo[i:i + batch_size] for i in range(0, len(todo), batch_size)]
    for k, names_k in enumerate(batches):
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = camera_model
        if camera_mode == "single":
            # Join the camera already used by the database's images instead of creating a new one.
            cams = {r.camera_id for r in read_images(db_path).values()} if db_path.exists() else set()
            if len(cams) == 1:
                reader.existing_camera_id = next(iter(cams))
        pycolmap.extract_features(
            str(db_path),
            str(image_path),
            image_names=names_k,
            camera_mode=_CAMERA_MODES[camera_mode],
            reader_options=reader,
            extraction_options=extraction,
            device=pycolmap.Device.cpu,
        )
        if on_progress is not None:
            on_progress(sum(len(b) for b in batches[:k + 1]), len(todo))
    done = _names_with_features(db_path)
    for name in todo:
        if name not in done:
            logger.warning("skipping %s: COLMAP could not read it or extract features (see its log)", name)
            skipped.append(name)
    return sorted(skipped)


def _names_with_features(db_path: Path) -> set[str]:
    """Names of images that have both keypoints and descriptors (rows > 0)."""
    import sqlite3

    conn = sqlite3.connect(f"{db_path.resolve().as_uri()}?mode=ro", uri=True)
    try:
        rows = conn.execute(
            "SELECT images.name FROM images JOIN keypoints USING (image_id) "
            "JOIN descriptors USING (image_id) WHERE keypoints.rows > 0"
        ).fetchall()
    finally:
        conn.close()
    return {r[0] for r in rows}


def ensure_matches(
    db_path: str | os.PathLike[str],
    *,
    strategy: str = "auto",
    exhaustive_max_images: int = 60,
    sequential_overlap: int = 10,
    vocab_tree_path: str | os.PathLike[str] | None = None,
    num_threads: int = 2,
    max_num_matches: int = 32768,
    min_num_inliers: int = 15,
    max_error: float = 4.0,
    seed: int | None = 0,
    verification_options: pycolmap.TwoViewGeometryOptions | None = None,
    on_progress: Callable[[int, int], None] | None = None,
    chunks: int = 10,
    min_chunk_pairs: int = 150,
) -> str:
    """Match and geometrically verify the pairs that have no matches yet; return the strategy used.

    ``strategy``: "exhaustive" (all pairs), "sequential" (each image with the next
    ``sequential_overlap`` images in name order, plus quadratic overlap: for videos and walks),
    "vocabtree" (needs ``vocab_tree_path``), or "auto": exhaustive up to
    ``exhaustive_max_images`` images, then vocabtree when a tree file is given, else sequential.
    Verification estimates F/E/H with RANSAC (``max_error`` px, ``min_num_inliers``) as COLMAP
    does; pass ``verification_options`` to override all of it. With ``on_progress(done, total)``
    exhaustive matching goes to COLMAP as ``chunks`` lists of image pairs (the same pairs, matched
    and verified the same way; pycolmap's matchers report no progress of their own). Each call
    costs about 0.2 s of set-up (fountain_p11: 1.9 s in one call, 5.5 s in 20), so a chunk holds at
    least ``min_chunk_pairs`` pairs.
    """
    db_path = Path(db_path)
    check_database(db_path)
    n = len(read_images(db_path))
    if strategy == "auto":
        if n <= exhaustive_max_images:
            strategy = "exhaustive"
        elif vocab_tree_path is not None:
            strategy = "vocabtree"
        else:
            strategy = "sequential"
            logger.warning(
                "%d images: matching sequentially (name order, overlap %d); pass a vocabulary "
                "tree for unordered collections", n, sequential_overlap,
            )
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = num_threads
    matching.use_gpu = False
    matching.max_num_matches = max_num_matches
    if verification_options is None:
        verification_options = pycolmap.TwoViewGeometryOptions()
        verification_options.min_num_inliers = min_num_inliers
        verification_options.ransac.max_error = max_error
        if seed is not None:
            verification_options.ransac.random_seed = int(seed)
    if seed is not None:
        pycolmap.set_random_seed(int(seed))
    common = dict(matching_options=matching, verification_options=verification_options, device=pycolmap.Device.cpu)
    logger.info("matching %d images (%s)", n, strategy)
    if strategy == "exhaustive" and on_progress is not None:
        names = sorted(read_images(db_path))
        pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1:]]
        step = max(min_chunk_pairs, -(-len(pairs) // chunks))
        import tempfile

        with tempfile.TemporaryDirectory() as tmp:
            for lo in range(0, len(pairs), step):
                listing = Path(tmp) / f"pairs{lo}.txt"
                listing.write_text("".join(f"{a} {b}\n" for a, b in pairs[lo:lo + step]))
                pairing = pycolmap.ImportedPairingOptions()
                pairing.match_list_path = str(listing)
                pycolmap.match_image_pairs(str(db_path), pairing_options=pairing, **common)
                on_progress(min(lo + step, len(pairs)), len(pairs))
    elif strategy == "exhaustive":
        pycolmap.match_exhaustive(str(db_path), **common)
    elif strategy == "sequential":
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = sequential_overlap
        pairing.quadratic_overlap = True
        pairing.loop_detection = False  # needs a vocabulary tree
        pairing.num_threads = num_threads
        pycolmap.match_sequential(str(db_path), pairing_options=pairing, **common)
    elif strategy == "vocabtree":
        if vocab_tree_path is None or not Path(vocab_tree_path).is_file():
            raise FileNotFoundError(f"vocabulary tree file not found: {vocab_tree_path}")
        pairing = pycolmap.VocabTreePairingOptions()
        pairing.vocab_tree_path = str(vocab_tree_path)
        pairing.num_threads = num_threads
        pycolmap.match_vocabtree(str(db_path), pairing_options=pairing, **common)
    else:
        raise ValueError(f"strategy must be auto, exhaustive, sequential or vocabtree, got {strategy!r}")
    return strategy

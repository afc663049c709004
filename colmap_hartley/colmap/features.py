"""SIFT feature extraction through pycolmap, on the CPU, only for images that have none yet.

Verified against pycolmap 4.2.1 on this project's machines (2 cores, no GPU):

* ``extract_features(db, image_dir, image_names=[...])`` imports the named images that are not in
  the database yet and extracts SIFT for them; images that already have keypoints AND
  descriptors are skipped by COLMAP itself (``IMAGE_EXISTS``). It creates the database when
  missing.
* An unreadable file (not an image) is skipped by COLMAP with a glog error (``BITMAP_ERROR``)
  and never enters the database. A TRUNCATED JPEG, however, is decoded partially and imported
  with a handful of keypoints from the grey remainder ("SIFT" in docs/measurements.md).
  :func:`extract` therefore checks every file's header (and a JPEG's end-of-image marker) first
  and skips what is not an image, each reported once (`Extraction.skipped`, with its reason).
* A file name that is not UTF-8 (os.listdir's surrogate escapes, as unzipping a Windows ZIP
  leaves them) cannot be passed to pycolmap or stored in the database: it is skipped.
* ``CameraMode.SINGLE`` refuses images whose size differs from the first one
  (``CAMERA_SINGLE_DIM_ERROR``, image skipped); a later SINGLE run would create a second camera
  unless ``ImageReaderOptions.existing_camera_id`` is set, which is done here.

Timings of the SIFT settings: docs/measurements.md, "SIFT".
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Literal

import pycolmap

from colmap_hartley.colmap import database, polling
from colmap_hartley.files import printable_name
from colmap_hartley.statuses import describe
from colmap_hartley.validation import OptionError, check_fields

logger = logging.getLogger(__name__)

__all__ = [
    "IMAGE_EXTENSIONS",
    "CameraMode",
    "Extraction",
    "FeatureOptions",
    "SkipReason",
    "SkippedImage",
    "extract",
    "is_truncated_jpeg",
    "feature_settings",
    "list_images",
    "usable_name",
]

#: File name endings treated as images (case-insensitive); other files are ignored.
IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".pgm", ".ppm", ".pnm", ".webp")


class CameraMode(StrEnum):
    """Cameras made for imported images (COLMAP's ``CameraMode``)."""

    PER_IMAGE = "per_image"  # one camera per image: photos of unknown origin may all differ
    SINGLE = "single"  # one camera for all (images of another size are skipped by COLMAP)


_PYCOLMAP_CAMERA_MODES = {CameraMode.PER_IMAGE: pycolmap.CameraMode.PER_IMAGE,
                          CameraMode.SINGLE: pycolmap.CameraMode.SINGLE}


@dataclass(kw_only=True)
class FeatureOptions:
    """SIFT extraction and the cameras of imported images."""

    camera_mode: CameraMode = CameraMode.PER_IMAGE
    camera_model: str = "SIMPLE_RADIAL"
    # "auto": COLMAP's -1 (upsampled, ~4x slower) up to `upsample_max_side`, else 0 (docs/measurements.md, "SIFT").
    first_octave: int | Literal["auto"] = "auto"
    upsample_max_side: int = 1200
    # "auto" with at most `few_images` images (0: never): -1 and the larger cap, as every match of two views counts.
    few_images: int = 3
    few_images_max_num_features: int = 16384
    # The cap bounds matching (quadratic in the count); large images at first octave 0 stay near it ("SIFT").
    max_num_features: int = 4096
    max_image_size: int = 3200

    def __post_init__(self):
        check_fields(self, positive=("upsample_max_side", "few_images_max_num_features", "max_num_features",
                                     "max_image_size"), non_negative=("few_images",))
        models = [m for m in pycolmap.CameraModelId.__members__ if m != "INVALID"]
        if self.camera_model not in models:
            raise OptionError(f"camera_model: {self.camera_model!r} is not a COLMAP camera model ({', '.join(models)})")


class SkipReason(StrEnum):
    """Why an image file was not used."""

    NAME_NOT_UTF8 = "name not UTF-8"
    EMPTY = "empty"
    NOT_AN_IMAGE = "not an image"
    TRUNCATED = "truncated"
    UNREADABLE = "unreadable"  # COLMAP could not read it or extract features


@dataclass
class SkippedImage:
    reason: SkipReason
    detail: str = ""

    @property
    def text(self) -> str:
        return describe(self.reason, self.detail)


_SKIP_DETAILS = {
    SkipReason.NAME_NOT_UTF8: "COLMAP's database stores UTF-8 names (unzipping a Windows ZIP leaves such names); "
                              "rename the file",
    SkipReason.EMPTY: "the file has no bytes",
    SkipReason.NOT_AN_IMAGE: "no JPEG, PNG, TIFF, BMP, PNM or WebP header",
    SkipReason.TRUNCATED: "a JPEG without its end-of-image marker (cut off)",
    SkipReason.UNREADABLE: "COLMAP could not read it or extract features (--verbose shows COLMAP's log)",
}


def _skip(reason: SkipReason) -> SkippedImage:
    return SkippedImage(reason, _SKIP_DETAILS[reason])


@dataclass
class Extraction:
    """What the extraction stage did."""

    # names extracted now, by the SIFT settings used (first octave, feature cap)
    settings: dict[tuple[int, int], list[str]] = field(default_factory=dict)
    extracted: list[str] = field(default_factory=list)  # names extracted now
    # files that could not be used, by their printable name (files.printable_name), sorted
    skipped: dict[str, SkippedImage] = field(default_factory=dict)
    already: int = 0  # images that had features before this run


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


def feature_settings(options: FeatureOptions, *, num_images: int, max_side: int | None) -> tuple[int, int]:
    """SIFT's first octave and feature cap for an image whose longer side is `max_side` pixels (None:
    unknown) in a collection of `num_images`: as configured, or for "auto" by the image's own size
    (see `FeatureOptions`), so that a folder mixing sizes extracts each image as it needs."""
    if options.first_octave != "auto":
        return int(options.first_octave), options.max_num_features
    if num_images <= options.few_images:
        return -1, max(options.max_num_features, options.few_images_max_num_features)
    octave = -1 if max_side is None or max_side <= options.upsample_max_side else 0
    return octave, options.max_num_features


def usable_name(name: str) -> bool:
    """Whether pycolmap and the database can take the file name (UTF-8)."""
    try:
        name.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


# The first bytes of the formats COLMAP reads (JPEG, PNG, TIFF and BigTIFF, BMP, PNM, WebP).
_MAGIC = (b"\xff\xd8\xff", b"\x89PNG\r\n\x1a\n", b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+", b"BM",
          *(b"P%d" % i for i in range(1, 8)))


def _is_image_header(head: bytes) -> bool:
    return head.startswith(_MAGIC) or (head[:4] == b"RIFF" and head[8:12] == b"WEBP")


def _unusable(file: Path, name: str) -> SkipReason | None:
    if not usable_name(name):
        return SkipReason.NAME_NOT_UTF8
    if not file.is_file() or file.stat().st_size == 0:
        return SkipReason.EMPTY
    with open(file, "rb") as fh:
        if not _is_image_header(fh.read(12)):
            return SkipReason.NOT_AN_IMAGE
    return SkipReason.TRUNCATED if is_truncated_jpeg(file) else None


def _usable_files(image_path: Path, names: Iterable[str]) -> tuple[list[str], dict[str, SkippedImage]]:
    """(good, skipped): files COLMAP must not be handed, by their printable name and why."""
    good, skipped = [], {}
    for name in names:
        why = _unusable(image_path / name, name)
        if why is None:
            good.append(name)
        else:
            skipped[printable_name(name)] = _skip(why)
    return good, skipped


def _reader_options(options: FeatureOptions, cameras: set[int]) -> pycolmap.ImageReaderOptions:
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = options.camera_model
    if options.camera_mode is CameraMode.SINGLE and len(cameras) == 1:
        # Join the camera the database's images already use instead of creating a second one.
        reader.existing_camera_id = next(iter(cameras))
    return reader


def extract(
    db_path: str | os.PathLike[str],
    image_path: str | os.PathLike[str],
    options: FeatureOptions,
    *,
    num_threads: int,
    image_names: Iterable[str] | None = None,
    on_progress: Callable[[int, int], None] | None = None,
    lock_timeout: float,
) -> Extraction:
    """Import missing images and extract SIFT (CPU) for images that have no keypoints yet.

    New cameras start at COLMAP's guess ``f = 1.2 * max(w, h)`` with ``has_prior_focal_length``
    False (no EXIF) and the image centre as principal point. ``image_names`` restricts the work to
    these names (default: every image file under ``image_path``). Files that are not images,
    truncated JPEGs and names that are not UTF-8 are never handed to COLMAP, and files COLMAP
    could not read are found after extraction: all in `Extraction.skipped`, for the caller to
    report (once). Creates the database
    if it does not exist; the caller has checked an existing one. ``on_progress(done, total)``
    follows the extracted images while one extractor call per SIFT setting runs (`polling`); Ctrl-C
    cancels it.

    COLMAP's calls run under :func:`database.exclusive_use` (a second colmap-hartley run on the
    database waits up to ``lock_timeout`` seconds instead of colliding with this one's writing threads)
    and :func:`database.call_colmap` (another program's short lock is waited for).
    """
    db_path, image_path = Path(db_path), Path(image_path)
    result = Extraction()
    names = list_images(image_path) if image_names is None else sorted(set(image_names))
    # Images whose features the database holds already are not read again, nor judged.
    have = database.names_with_features(db_path) if db_path.exists() else set()
    good, result.skipped = _usable_files(image_path, [n for n in names if n not in have])
    good = sorted(good + [n for n in names if n in have])
    database.create_database(db_path)  # whole, or not at all
    # What is still to do is decided inside the lock: a run that waited for another finds it done.
    with database.exclusive_use(db_path, lock_timeout):
        settings = _extract_missing(db_path, image_path, options, good, num_images=len(names),
                                    num_threads=num_threads, on_progress=on_progress,
                                    lock_timeout=lock_timeout)
    done = database.names_with_features(db_path)
    for key, group in settings.items():
        result.settings[key] = [n for n in group if n in done]
    for name in sorted(n for group in settings.values() for n in group):
        if name in done:
            result.extracted.append(name)
        else:
            skip = _skip(SkipReason.UNREADABLE)
            if options.camera_mode is CameraMode.SINGLE:  # COLMAP's CAMERA_SINGLE_DIM_ERROR
                skip.detail = "COLMAP could not read it, or its size is not the one camera's (camera_mode single)"
            result.skipped[printable_name(name)] = skip
    result.skipped = dict(sorted(result.skipped.items()))
    result.already = len(good) - len(result.extracted) - sum(n in result.skipped for n in good)
    return result


def _extract_missing(db_path: Path, image_path: Path, options: FeatureOptions, good: list[str], *, num_images: int,
                     num_threads: int, on_progress: Callable[[int, int], None] | None,
                     lock_timeout: float) -> dict[tuple[int, int], list[str]]:
    """Import and extract the images of `good` that have no features yet; returns them by the SIFT
    settings (first octave, feature cap) each was extracted with."""
    in_db = database.image_cameras(db_path)
    done = database.names_with_features(db_path) if in_db else set()
    todo = [n for n in good if n not in done]
    if not todo:
        logger.info("features: all %d images already extracted", len(good))
        return {}

    def colmap(call):
        return database.call_colmap(call, db_path, timeout=lock_timeout)

    mode = _PYCOLMAP_CAMERA_MODES[options.camera_mode]
    # Imported first, in name order: image ids independent of the extraction threads, and each image's size known.
    new = [n for n in todo if n not in in_db]
    if new:
        reader = _reader_options(options, set(in_db.values()))
        colmap(lambda: pycolmap.import_images(str(db_path), str(image_path), mode, image_names=new, options=reader))
    records = database.read_images(db_path)
    settings: dict[tuple[int, int], list[str]] = {}
    for name in todo:
        rec = records.get(name)
        side = None if rec is None else max(rec.width, rec.height)
        settings.setdefault(feature_settings(options, num_images=num_images, max_side=side), []).append(name)
    logger.info("extracting SIFT for %d image(s) (%d already done): %s", len(todo), len(good) - len(todo),
                "; ".join(f"{len(v)} at first octave {o}, up to {n} features" for (o, n), v in settings.items()))
    reader = _reader_options(options, set(database.image_cameras(db_path).values()))
    finished = 0
    for (octave, max_num_features), group in sorted(settings.items()):
        extraction = pycolmap.FeatureExtractionOptions()
        extraction.num_threads = num_threads
        extraction.use_gpu = False
        extraction.max_image_size = options.max_image_size
        extraction.sift.max_num_features = max_num_features
        extraction.sift.first_octave = octave
        ids = [records[n].image_id for n in group if n in records]

        def call(token, group=group, extraction=extraction):
            pycolmap.extract_features(str(db_path), str(image_path), image_names=group, camera_mode=mode,
                                      reader_options=reader, extraction_options=extraction,
                                      device=pycolmap.Device.cpu, cancellation_token=token)

        def count(db, ids=ids, before=finished):
            return before + sum(bool(db.exists_keypoints(i)) for i in ids)

        colmap(lambda call=call, count=count: polling.run_polled(
            call, db_path, count=count, total=len(todo),
            on_progress=on_progress))
        finished += len(group)
    return settings

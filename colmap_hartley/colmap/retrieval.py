"""Image retrieval from the collection's own visual vocabulary (pycolmap 4.2.1; no downloaded tree).

For a collection too large for exhaustive matching, with no vocabulary-tree file from the user, a
vocabulary is trained on the collection's own SIFT descriptors (faiss k-means in COLMAP's
``VisualIndex``: words and a 64-bit Hamming embedding per word), written next to the database
(``<db>.vocab.bin``, described by ``<db>.vocab.json``) and reused by later runs; COLMAP's
vocabulary-tree matcher then matches every image with its ``num_neighbors`` most similar images.
Everything goes through image ids, never a text pair list, so names with spaces work.

Facts checked against pycolmap 4.2.1 and COLMAP's source (retrieval/visual_index.cc,
controllers/pairing.cc):

* ``VisualIndex.write`` after ``build`` writes exactly the file ``VocabTreePairingOptions.vocab_tree_path``
  takes; the matcher indexes every database image into it itself, so the file holds only the
  vocabulary and stays valid when images are added.
* ``VisualIndex.query`` returns nothing from Python in 4.2.1 (its result vector is a converted copy):
  rankings are read through ``VocabTreePairGenerator.all_pairs()``, the matcher's own code path.
* A query returns the image itself first: ``num_images = k + 1`` gives k others. Pairs already
  matched are skipped, so the pairs matched are the union of everyone's top k.
* COLMAP's build defaults (65536 words, 100 iterations, 3 rounds) are for a generic tree trained once
  on millions of images; here they would take hours. The defaults below were measured on mixed66
  (docs/measurements.md, "Retrieval and scenes").
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import pycolmap

from colmap_hartley import files
from colmap_hartley.validation import OptionError, check_fields

logger = logging.getLogger(__name__)

__all__ = ["RetrievalOptions", "Vocabulary", "auto_num_words", "ensure_vocabulary", "pairing_options",
           "rank_images", "top_scale_indices", "vocabulary_paths"]

#: Changes when the way a vocabulary is built changes, so that an old file is not reused.
BUILD_VERSION = 1


@dataclass(kw_only=True)
class RetrievalOptions:
    """The vocabulary built from the collection, and how images are retrieved with it."""

    num_neighbors: int = 15  # images each image is matched with: the strong pairs and most weak ones
    # Visual words; "auto": indexed descriptors / `descriptors_per_word` as a power of two in [256, 4096].
    num_words: int | Literal["auto"] = "auto"
    descriptors_per_word: int = 64  # training sample per word (faiss: >= 39 useful, 256 used at most)
    # k-means iterations and restarts: retrieval needs a partition of descriptor space, not a converged one.
    num_iterations: int = 3
    num_rounds: int = 1
    num_nearest_words: int = 5  # query-side multiple assignment (COLMAP's 5; 1 and 10 were worse)
    num_checks: int = 64  # faiss nprobe: with <= 4096 words, half or more of the 2 sqrt(W) cells
    # Train, index and query on each image's largest-scale features only: the ones that repeat across zoom.
    max_num_features: int = 1024
    # Where the vocabulary is written and reused; "" = next to the database (<db>.vocab.bin).
    vocabulary_path: str = ""

    def __post_init__(self):
        check_fields(self, positive=("num_neighbors", "descriptors_per_word", "num_iterations", "num_rounds",
                                     "num_nearest_words", "num_checks", "max_num_features"))
        if isinstance(self.num_words, int) and self.num_words < 2:
            raise OptionError(f"num_words: must be 2 or more, or 'auto', got {self.num_words!r}")

    def build_key(self, num_words: int, seed: int) -> dict:
        """What a vocabulary file depends on; a file is reused only when this matches."""
        return {"build_version": BUILD_VERSION, "num_words": int(num_words), "max_num_features": self.max_num_features,
                "descriptors_per_word": self.descriptors_per_word, "num_iterations": self.num_iterations,
                "num_rounds": self.num_rounds, "seed": int(seed)}


@dataclass
class Vocabulary:
    """A vocabulary file and how it was made (the content of its ``.json`` description)."""

    path: str
    num_words: int
    num_descriptors_sampled: int
    num_descriptors_total: int
    num_images: int
    seconds: float
    key: dict
    reused: bool = False

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


def auto_num_words(num_descriptors: int, descriptors_per_word: int = 64, *, min_words: int = 256,
                   max_words: int = 4096) -> int:
    """Visual words for ``num_descriptors`` indexed descriptors: the largest power of two trainable with
    ``descriptors_per_word`` samples each, within [min_words, max_words]. The upper clip bounds k-means
    (quadratic in the words at a fixed sample per word)."""
    per_word = max(1, num_descriptors // max(1, descriptors_per_word))
    return int(min(max_words, max(min_words, 2 ** int(np.floor(np.log2(per_word))))))


def vocabulary_paths(db_path: str | os.PathLike[str], options: RetrievalOptions) -> tuple[Path, Path]:
    """The vocabulary file and its description: ``<db>.vocab.bin`` and ``<db>.vocab.json`` by default."""
    if options.vocabulary_path:
        vocab = Path(options.vocabulary_path)
        return vocab, vocab.with_name(vocab.name + ".json")
    db_path = Path(db_path)
    return db_path.with_name(db_path.name + ".vocab.bin"), db_path.with_name(db_path.name + ".vocab.json")


def top_scale_indices(keypoints: np.ndarray, num: int) -> np.ndarray:
    """Indices (ascending) of the ``num`` largest-scale keypoints, chosen as COLMAP's
    ``ExtractTopScaleFeatures`` does: scale = mean norm of the two affine columns (rows x, y, a11,
    a12, a21, a22), or the scale column of 4-column keypoints."""
    kp = np.asarray(keypoints, dtype=np.float64)
    if len(kp) <= num:
        return np.arange(len(kp))
    scale = kp[:, 2] if kp.shape[1] < 6 else 0.5 * (np.hypot(kp[:, 2], kp[:, 4]) + np.hypot(kp[:, 3], kp[:, 5]))
    return np.sort(np.argsort(-scale, kind="stable")[:num])


def _even_quota(counts: np.ndarray, budget: int) -> np.ndarray:
    """An integer quota per image, at most its count, summing to ``budget`` (water filling): what
    small images cannot fill goes to the others, so that no image dominates the vocabulary."""
    quota = np.zeros_like(counts)
    while budget > int(quota.sum()):
        open_ = quota < counts
        if not open_.any():
            break
        remaining = budget - int(quota.sum())
        share = max(1, remaining // int(open_.sum()))
        add = np.minimum(counts - quota, share) * open_
        if add.sum() > remaining:  # the last round: one each, in order
            add = np.zeros_like(counts)
            add[np.flatnonzero(open_)[:remaining]] = 1
        quota += add
    return quota


def _indexed_counts(db: pycolmap.Database, images, cap: int) -> np.ndarray:
    return np.array([min(db.num_descriptors_for_image(im.image_id), cap) for im in images], dtype=np.int64)


def _sample_descriptors(db: pycolmap.Database, budget: int, options: RetrievalOptions,
                        seed: int) -> tuple[np.ndarray, int, int]:
    """Up to ``budget`` of the descriptors retrieval indexes (each image's largest-scale
    ``max_num_features``), spread evenly over the images in name order; the same database and seed give
    the same sample. Returns (float32 N x 128, indexed descriptors in all, images)."""
    rng = np.random.default_rng(seed)
    images = sorted(db.read_all_images(), key=lambda im: im.name)
    counts = _indexed_counts(db, images, options.max_num_features)
    total = int(counts.sum())
    if total == 0:
        raise ValueError("the database holds no descriptors: extract features first")
    parts = []
    for im, q in zip(images, _even_quota(counts, min(budget, total))):
        if q == 0:
            continue
        d = db.read_descriptors(im.image_id)
        if d.type != pycolmap.FeatureExtractorType.SIFT:
            raise ValueError(f"{im.name}: descriptors of type {d.type}; the vocabulary is for SIFT")
        data = d.data
        if len(data) > options.max_num_features:
            data = data[top_scale_indices(db.read_keypoints(im.image_id), options.max_num_features)]
        pick = rng.choice(len(data), size=int(q), replace=False) if q < len(data) else slice(None)
        parts.append(np.asarray(data[pick], dtype=np.float32))
    return np.concatenate(parts), total, len(images)


def _num_words(options: RetrievalOptions, num_descriptors: int) -> int:
    if options.num_words == "auto":
        return auto_num_words(num_descriptors, options.descriptors_per_word)
    return int(options.num_words)


def _build(db: pycolmap.Database, vocab: Path, options: RetrievalOptions, num_words: int, *, seed: int,
           num_threads: int) -> Vocabulary:
    t0 = time.perf_counter()
    sample, total, num_images = _sample_descriptors(db, options.descriptors_per_word * num_words, options, seed)
    num_words = min(num_words, len(sample))  # a tiny collection: no more words than samples
    index = pycolmap.VisualIndex.create(128, 64)
    index.build(pycolmap.VisualIndex.BuildOptions(num_visual_words=int(num_words),
                                                  num_iterations=options.num_iterations,
                                                  num_rounds=options.num_rounds, num_threads=num_threads),
                pycolmap.FeatureDescriptorsFloat(pycolmap.FeatureExtractorType.SIFT, sample))
    # Written under a temporary name and renamed: an interrupted build leaves no file taken for a vocabulary.
    tmp = files.temp_name(vocab)
    try:
        index.write(str(tmp))
        if not tmp.is_file() or tmp.stat().st_size == 0:
            raise OSError(f"COLMAP wrote no vocabulary to {tmp}")
        os.replace(tmp, vocab)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise files.WriteFailed(f"could not write the vocabulary {vocab}: {files.reason(exc)}", vocab) from exc
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return Vocabulary(path=str(vocab), num_words=int(index.num_visual_words()),
                      num_descriptors_sampled=int(len(sample)), num_descriptors_total=total, num_images=num_images,
                      seconds=round(time.perf_counter() - t0, 3), key=options.build_key(num_words, seed))


def ensure_vocabulary(db_path: str | os.PathLike[str], options: RetrievalOptions, *, seed: int = 0,
                      num_threads: int = 1) -> Vocabulary:
    """The vocabulary of ``db_path``: reused when its description says it was built with these options
    and the file reads back, else built (from the database's descriptors) and written.

    A vocabulary quantises SIFT space and every image is indexed again when matching, so it is not
    rebuilt when images are added; delete the two files to force a rebuild.
    """
    vocab, info_path = vocabulary_paths(db_path, options)
    with pycolmap.Database.open(str(db_path)) as db:
        num_words = _num_words(options, int(_indexed_counts(db, db.read_all_images(), options.max_num_features).sum()))
        key = options.build_key(num_words, seed)
        if vocab.is_file() and info_path.is_file():
            try:
                stored = json.loads(info_path.read_text(encoding="utf-8"))
                if stored.get("key") == key:
                    pycolmap.VisualIndex.read(str(vocab))  # raises on a damaged file
                    logger.info("reusing the vocabulary %s (%d words)", vocab, stored["num_words"])
                    return Vocabulary(**{**stored, "reused": True})
                logger.info("the vocabulary %s was built with other options: building it again", vocab)
            except Exception as error:  # an unreadable description or file: build again
                logger.warning("the vocabulary %s cannot be used (%s): building it again", vocab, error)
        logger.info("building a vocabulary of %d visual words from the collection's own descriptors", num_words)
        info = _build(db, vocab, options, num_words, seed=seed, num_threads=num_threads)
    files.write_text(info_path, json.dumps(info.to_json(), indent=1), what="the vocabulary's description")
    logger.info("vocabulary: %d words from %d of %d descriptors (%d images) in %.1f s: %s", info.num_words,
                info.num_descriptors_sampled, info.num_descriptors_total, info.num_images, info.seconds, vocab)
    return info


def pairing_options(vocabulary_path: str | os.PathLike[str], options: RetrievalOptions, *,
                    num_images: int) -> pycolmap.VocabTreePairingOptions:
    """COLMAP's vocabulary-tree pairing with this vocabulary: ``num_images`` per query, itself included."""
    po = pycolmap.VocabTreePairingOptions()
    po.vocab_tree_path = str(vocabulary_path)
    po.num_images = int(num_images)
    po.num_nearest_neighbors = options.num_nearest_words
    po.num_checks = options.num_checks
    po.max_num_features = options.max_num_features
    po.num_images_after_verification = 0  # spatial re-ranking: +0.06 recall for 3.5x the retrieval time
    po.num_threads = 1  # with two, pycolmap 4.2.1 ranks ties differently from run to run ("Retrieval and scenes")
    return po


def rank_images(db_path: str | os.PathLike[str], vocabulary_path: str | os.PathLike[str], options: RetrievalOptions,
                *, num_images: int | None = None) -> dict[str, list[str]]:
    """Per image (by name), the other images by retrieval score, best first (``num_images`` of them,
    default ``num_neighbors``): COLMAP's own index and query, matching nothing."""
    k = options.num_neighbors if num_images is None else num_images
    with pycolmap.Database.open(str(db_path)) as db:
        names = {im.image_id: im.name for im in db.read_all_images()}
        generator = pycolmap.VocabTreePairGenerator(
            pairing_options(vocabulary_path, options, num_images=k + 1), db)
        pairs = generator.all_pairs()
        del generator  # before the database closes
    ranked: dict[str, list[str]] = {n: [] for n in names.values()}
    for a, b in pairs:
        if a != b and len(ranked[names[a]]) < k:
            ranked[names[a]].append(names[b])
    return ranked

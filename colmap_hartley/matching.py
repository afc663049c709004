"""Feature matching and geometric verification through pycolmap, on the CPU, for pairs not matched yet.

Verified against pycolmap 4.2.1: the ``match_*`` functions skip pairs that already have matches, and
run geometric verification (``TwoViewGeometryOptions``) on the new ones; a pair of two cameras that
both have ``has_prior_focal_length`` is verified as CALIBRATED (E), otherwise UNCALIBRATED (F).
Vocabulary-tree matching needs a tree file (there is no network to download one).
"""

from __future__ import annotations

import logging
import os
import sqlite3
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

import pycolmap

from colmap_hartley.validation import check_fields

logger = logging.getLogger(__name__)

__all__ = ["MatchingOptions", "Strategy", "match"]


class Strategy(StrEnum):
    AUTO = "auto"  # exhaustive up to `exhaustive_max_images`, then a vocabulary tree if given, else sequential
    EXHAUSTIVE = "exhaustive"  # every pair
    SEQUENTIAL = "sequential"  # each image with the next `sequential_overlap` in name order: videos, walks
    VOCABTREE = "vocabtree"  # the most similar images by a vocabulary tree (`vocab_tree_path`)


@dataclass(kw_only=True)
class MatchingOptions:
    strategy: Strategy = Strategy.AUTO
    exhaustive_max_images: int = 60
    sequential_overlap: int = 10
    vocab_tree_path: str = ""
    # COLMAP's defaults for matching and verification (verification with 4 px: our own robust F,
    # for the focal lengths, uses the tighter `fundamental.max_error`).
    max_num_matches: int = 32768
    verification_min_inliers: int = 15
    verification_max_error: float = 4.0

    def __post_init__(self):
        check_fields(self, positive=("exhaustive_max_images", "sequential_overlap", "max_num_matches",
                                     "verification_min_inliers", "verification_max_error"))


def _image_names(db_path: Path) -> list[str]:
    conn = sqlite3.connect(f"{db_path.resolve().as_uri()}?mode=ro", uri=True)
    try:
        return sorted(r[0] for r in conn.execute("SELECT name FROM images"))
    finally:
        conn.close()


def resolve_strategy(options: MatchingOptions, num_images: int) -> Strategy:
    """The strategy "auto" stands for with this many images."""
    if options.strategy is not Strategy.AUTO:
        return options.strategy
    if num_images <= options.exhaustive_max_images:
        return Strategy.EXHAUSTIVE
    if options.vocab_tree_path:
        return Strategy.VOCABTREE
    logger.warning("%d images: matching sequentially (name order, overlap %d); pass a vocabulary tree for "
                   "unordered collections", num_images, options.sequential_overlap)
    return Strategy.SEQUENTIAL


def match(
    db_path: str | os.PathLike[str],
    options: MatchingOptions,
    *,
    num_threads: int,
    seed: int,
    on_progress: Callable[[int, int], None] | None = None,
    chunks: int = 10,
    min_chunk_pairs: int = 150,
) -> Strategy:
    """Match and geometrically verify the pairs that have no matches yet; return the strategy used.

    With ``on_progress(done, total)`` exhaustive matching goes to COLMAP as ``chunks`` lists of image
    pairs (the same pairs, matched and verified the same way; pycolmap's matchers report no
    progress of their own); each call costs about 0.2 s of set-up, so a chunk holds at least
    ``min_chunk_pairs`` pairs (docs/measurements.md). The caller has checked the database.
    """
    db_path = Path(db_path)
    names = _image_names(db_path)
    strategy = resolve_strategy(options, len(names))
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = num_threads
    matching.use_gpu = False
    matching.max_num_matches = options.max_num_matches
    verification = pycolmap.TwoViewGeometryOptions()
    verification.min_num_inliers = options.verification_min_inliers
    verification.ransac.max_error = options.verification_max_error
    verification.ransac.random_seed = int(seed)
    pycolmap.set_random_seed(int(seed))
    common = dict(matching_options=matching, verification_options=verification, device=pycolmap.Device.cpu)
    logger.info("matching %d images (%s)", len(names), strategy)
    if strategy is Strategy.EXHAUSTIVE and on_progress is not None:
        pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1:]]
        step = max(min_chunk_pairs, -(-len(pairs) // chunks))
        with tempfile.TemporaryDirectory() as tmp:
            for lo in range(0, len(pairs), step):
                listing = Path(tmp) / f"pairs{lo}.txt"
                listing.write_text("".join(f"{a} {b}\n" for a, b in pairs[lo:lo + step]))
                pairing = pycolmap.ImportedPairingOptions()
                pairing.match_list_path = str(listing)
                pycolmap.match_image_pairs(str(db_path), pairing_options=pairing, **common)
                on_progress(min(lo + step, len(pairs)), len(pairs))
    elif strategy is Strategy.EXHAUSTIVE:
        pycolmap.match_exhaustive(str(db_path), **common)
    elif strategy is Strategy.SEQUENTIAL:
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = options.sequential_overlap
        pairing.quadratic_overlap = True
        pairing.loop_detection = False  # needs a vocabulary tree
        pairing.num_threads = num_threads
        pycolmap.match_sequential(str(db_path), pairing_options=pairing, **common)
    else:
        if not Path(options.vocab_tree_path).is_file():
            raise FileNotFoundError(f"vocabulary tree file not found: {options.vocab_tree_path!r}")
        pairing = pycolmap.VocabTreePairingOptions()
        pairing.vocab_tree_path = str(options.vocab_tree_path)
        pairing.num_threads = num_threads
        pycolmap.match_vocabtree(str(db_path), pairing_options=pairing, **common)
    return strategy

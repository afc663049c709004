"""Feature matching and geometric verification through pycolmap, on the CPU, for pairs not matched yet.

Verified against pycolmap 4.2.1: the ``match_*`` functions skip pairs that already have matches, and
run geometric verification (``TwoViewGeometryOptions``) on the new ones; a pair of two cameras that
both have ``has_prior_focal_length`` is verified as CALIBRATED (E), otherwise UNCALIBRATED (F).
A collection larger than exhaustive matching serves is matched by retrieval from its own
vocabulary (`retrieval`) unless the user gives a vocabulary-tree file.

Progress: one matcher call, its matched pairs counted while it runs (`polling`); Ctrl-C cancels it.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path

import pycolmap

from colmap_hartley.colmap import database, polling, retrieval
from colmap_hartley.colmap.retrieval import RetrievalOptions
from colmap_hartley.validation import check_fields

logger = logging.getLogger(__name__)

__all__ = ["Matched", "MatchingOptions", "Strategy", "match"]


class Strategy(StrEnum):
    AUTO = "auto"  # exhaustive up to `exhaustive_max_images`, then the user's tree if given, else retrieval
    EXHAUSTIVE = "exhaustive"  # every pair
    RETRIEVAL = "retrieval"  # each image with its most similar images by the collection's own vocabulary
    SEQUENTIAL = "sequential"  # each image with the next `sequential_overlap` in name order: videos, walks
    VOCABTREE = "vocabtree"  # the most similar images by the user's vocabulary tree (`vocab_tree_path`)


@dataclass(kw_only=True)
class MatchingOptions:
    strategy: Strategy = Strategy.AUTO
    exhaustive_max_images: int = 60
    sequential_overlap: int = 10
    vocab_tree_path: str = ""
    retrieval: RetrievalOptions = field(default_factory=RetrievalOptions)
    # COLMAP's defaults (its 4 px verification; our own F for the focal lengths uses `fundamental.max_error`).
    max_num_matches: int = 32768
    verification_min_inliers: int = 15
    verification_max_error: float = 4.0

    def __post_init__(self):
        check_fields(self, positive=("exhaustive_max_images", "sequential_overlap", "max_num_matches",
                                     "verification_min_inliers", "verification_max_error"))


def resolve_strategy(options: MatchingOptions, num_images: int) -> Strategy:
    """The strategy "auto" stands for with this many images."""
    if options.strategy is not Strategy.AUTO:
        return options.strategy
    if num_images <= options.exhaustive_max_images:
        return Strategy.EXHAUSTIVE
    if options.vocab_tree_path:
        return Strategy.VOCABTREE
    return Strategy.RETRIEVAL


@dataclass
class Matched:
    """What the matching stage did: the strategy, and the vocabulary retrieval used (None without)."""

    strategy: Strategy
    vocabulary: retrieval.Vocabulary | None = None

    def to_json(self) -> dict:
        return {"strategy": self.strategy.value,
                "vocabulary": None if self.vocabulary is None else self.vocabulary.to_json()}


def match(
    db_path: str | os.PathLike[str],
    options: MatchingOptions,
    *,
    num_threads: int,
    seed: int,
    on_progress: Callable[[int, int | None], None] | None = None,
    lock_timeout: float,
) -> Matched:
    """Match and geometrically verify the pairs that have no matches yet; return what was done.

    ``on_progress(done, total)`` follows the matched pairs while the one matcher call runs (see the
    module); ``total`` is None where the pairs are not known beforehand (sequential, retrieval).
    The call runs under :func:`database.exclusive_use` and :func:`database.call_colmap` (waiting up to
    ``lock_timeout`` seconds for another run or program). The caller has checked the database.
    """
    db_path = Path(db_path)
    names = sorted(database.image_cameras(db_path))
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
    result, total = Matched(strategy), None
    with database.exclusive_use(db_path, lock_timeout):
        if strategy is Strategy.EXHAUSTIVE:
            total = len(names) * (len(names) - 1) // 2

            def call(token):
                pycolmap.match_exhaustive(str(db_path), cancellation_token=token, **common)
        elif strategy is Strategy.SEQUENTIAL:
            pairing = pycolmap.SequentialPairingOptions()
            pairing.overlap = options.sequential_overlap
            pairing.quadratic_overlap = True
            pairing.loop_detection = False  # needs a vocabulary tree
            pairing.num_threads = num_threads

            def call(token):
                pycolmap.match_sequential(str(db_path), pairing_options=pairing, cancellation_token=token, **common)
        else:
            k = options.retrieval.num_neighbors
            if strategy is Strategy.RETRIEVAL:
                result.vocabulary = database.call_colmap(
                    lambda: retrieval.ensure_vocabulary(db_path, options.retrieval, seed=seed, num_threads=num_threads),
                    db_path, timeout=lock_timeout)
                tree = result.vocabulary.path
            elif not Path(options.vocab_tree_path).is_file():
                raise FileNotFoundError(f"vocabulary tree file not found: {options.vocab_tree_path!r}")
            else:
                tree = options.vocab_tree_path
            pairing = retrieval.pairing_options(tree, options.retrieval, num_images=k + 1)

            def call(token):
                pycolmap.match_vocabtree(str(db_path), pairing_options=pairing, cancellation_token=token, **common)
        logger.info("matching %d images (%s)", len(names), strategy)
        database.call_colmap(lambda: polling.run_polled(call, db_path, count=lambda db: db.num_matched_image_pairs(),
                                                        total=total, on_progress=on_progress),
                             db_path, timeout=lock_timeout)
    return result

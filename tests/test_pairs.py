"""The pairs stage's budget: each image's strongest pairs."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from colmap_hartley.calibrate.pairs import strongest_per_image


@dataclass
class _P:
    name1: str
    name2: str
    num_inliers: int


def test_each_image_keeps_its_strongest_pairs_and_the_order_is_kept():
    pairs = [_P("a", "b", 100), _P("a", "c", 50), _P("a", "d", 10), _P("b", "c", 5), _P("c", "d", 7)]
    assert strongest_per_image(pairs, 0) == pairs
    kept = strongest_per_image(pairs, 1)
    # a: a-b; b: a-b; c: a-c; d: a-d (10 > 7)
    assert kept == [pairs[0], pairs[1], pairs[2]]
    assert strongest_per_image(pairs, 2) == [pairs[0], pairs[1], pairs[2], pairs[3], pairs[4]]


@pytest.mark.parametrize("seed", range(10))
def test_random_graphs_every_image_keeps_min_of_budget_and_degree(seed):
    rng = np.random.default_rng(seed)
    names = [f"im{i:02d}" for i in range(30)]
    pairs = [_P(a, b, int(rng.integers(15, 3000))) for i, a in enumerate(names) for b in names[i + 1:]
             if rng.random() < 0.3]
    for budget in (1, 3, 6):
        kept = strongest_per_image(pairs, budget)
        assert len(kept) <= budget * len(names)
        for n in names:
            mine = sorted((p for p in pairs if n in (p.name1, p.name2)), key=lambda p: -p.num_inliers)
            have = [p for p in kept if n in (p.name1, p.name2)]
            assert len(have) >= min(budget, len(mine))
            assert all(p in have for p in mine[:budget])

"""The split of a collection into scenes (pure: graphs of verified pairs with known membership)."""

from __future__ import annotations

import numpy as np
import pytest

from colmap_hartley.scenes import Link, SceneOptions, connected_components, split_scenes
from colmap_hartley.validation import OptionError


def _clique(prefix: str, n: int, inliers: int) -> tuple[list[str], list[Link]]:
    names = [f"{prefix}{i}" for i in range(n)]
    return names, [Link(a, b, inliers) for i, a in enumerate(names) for b in names[i + 1:]]


def test_one_weak_bridge_does_not_glue_two_scenes():
    a, pa = _clique("a", 5, 300)
    b, pb = _clique("b", 6, 300)
    bridge = [Link("a0", "b0", 40)]
    split = split_scenes(a + b, pa + pb + bridge)
    assert [s.images for s in split.scenes] == [b, a]
    assert not split.left_out
    assert split.rejected_links == [{"scenes": [0, 1], "pairs": [["a0", "b0", 40]],
                                     "why": split.rejected_links[0]["why"]}]
    # two pairs from the same image on one side are still one image there
    split = split_scenes(a + b, pa + pb + bridge + [Link("a0", "b1", 30)])
    assert [len(s.images) for s in split.scenes] == [6, 5]


def test_corroborated_weak_links_and_strong_pairs_merge():
    a, pa = _clique("a", 5, 300)
    b, pb = _clique("b", 6, 300)
    split = split_scenes(a + b, pa + pb + [Link("a0", "b0", 40), Link("a1", "b1", 25)])
    assert [len(s.images) for s in split.scenes] == [11] and not split.rejected_links
    assert split_scenes(a + b, pa + pb + [Link("a0", "b0", 150)]).scenes[0].num_strong_pairs == 10 + 15 + 1
    # a scene held together by weak pairs only (a sparse ring) stays whole
    ring = [f"r{i}" for i in range(8)]
    split = split_scenes(ring, [Link(ring[i], ring[(i + 1) % 8], 40) for i in range(8)])
    assert [len(s.images) for s in split.scenes] == [8] and split.scenes[0].num_pairs == 8


def test_single_images_join_one_group_and_every_left_out_image_says_why():
    a, pa = _clique("a", 4, 300)
    b, pb = _clique("b", 4, 300)
    extra = [Link("a0", "x", 20), Link("b0", "x", 60),  # x joins the group it is linked to most strongly
             Link("a1", "weak", 9),  # below min_inliers
             Link("a2", "logo", 500, "WATERMARK"),  # a watermark never joins
             Link("p", "q", 200)]  # a two-image scene of its own
    names = a + b + ["x", "weak", "logo", "alone", "blank", "p", "q"]
    split = split_scenes(names, pa + pb + extra, num_keypoints={"blank": 0})
    assert [s.images for s in split.scenes] == [[*b, "x"], a, ["p", "q"]]
    assert set(split.left_out) == {"weak", "logo", "alone", "blank"}
    assert "best: 9 with a1" in split.left_out["weak"]
    assert "no verified pair" in split.left_out["logo"] and "no verified pair" in split.left_out["alone"]
    assert "no keypoints" in split.left_out["blank"]
    # x links two groups of 4 through one image each: it joined one, it did not merge them
    split = split_scenes(["p", "q"], [Link("p", "q", 200)], SceneOptions(min_scene_size=3))
    assert not split.scenes and "min_scene_size" in split.left_out["p"]


@pytest.mark.parametrize("seed", range(20))
def test_random_collections_of_places_never_merge_through_false_pairs(seed):
    """Several places, each a random connected graph of real pairs (strong and weak), plus false
    pairs between places: one between each two places or none, weak (<= 40 inliers), between
    images that have a strong pair in their own place (two independent false pairs between the
    same two places would count as corroborated: the rule's limit). No scene mixes places; a place whose own pairs are
    all strong comes out whole. (A lone image with weak real pairs joins where its pairs are
    strongest; a stronger false pair would take it: see the next test.)"""
    rng = np.random.default_rng(seed)
    places, links = [], []
    for p in range(int(rng.integers(2, 6))):
        n = int(rng.integers(3, 15))
        names = [f"p{p}_{i}" for i in range(n)]
        order = rng.permutation(n)
        for i in range(1, n):  # a random spanning tree, mostly strong
            j = int(rng.integers(0, i))
            links.append(Link(names[order[i]], names[order[j]], int(rng.choice([20, 60, 150, 400]))))
        for _ in range(n):  # extra pairs
            i, j = rng.choice(n, 2, replace=False)
            links.append(Link(names[i], names[j], int(rng.integers(15, 500))))
        places.append(names)
    core = {n for lk in links if lk.inliers >= 100 for n in (lk.name1, lk.name2)}
    anchored = [[n for n in names if n in core] for names in places]
    for p in range(len(places)):
        for q in range(p + 1, len(places)):
            if anchored[p] and anchored[q] and rng.random() < 0.7:
                links.append(Link(str(rng.choice(anchored[p])), str(rng.choice(anchored[q])),
                                  int(rng.integers(15, 41))))
    split = split_scenes([n for names in places for n in names], links)
    found = sorted(sorted(s.images) for s in split.scenes)
    # a place whose own graph is only weakly connected may split further, never merge with another
    for scene in found:
        assert len({n.split("_")[0] for n in scene}) == 1, scene
    strong_only = [names for names in places if all(
        lk.inliers >= 100 for lk in links if lk.name1 in names and lk.name2 in names)]
    for names in strong_only:
        assert sorted(names) in found


def test_a_lone_image_joins_where_its_pairs_are_strongest():
    a, pa = _clique("a", 4, 300)
    b, pb = _clique("b", 4, 300)
    split = split_scenes(a + b + ["x"], pa + pb + [Link("a0", "x", 20), Link("a1", "x", 20), Link("b0", "x", 30)])
    assert [s.images for s in split.scenes] == [[*a, "x"], b]


def test_connected_components_are_sorted_largest_first():
    assert connected_components("abcdef", [("a", "b"), ("c", "d"), ("d", "e")]) == [["c", "d", "e"], ["a", "b"],
                                                                                      ["f"]]


def test_options_are_checked():
    with pytest.raises(OptionError, match="min_inliers"):
        SceneOptions(min_inliers=0)
    with pytest.raises(OptionError, match="enabled"):
        SceneOptions(enabled="yes")

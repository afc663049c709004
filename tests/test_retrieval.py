"""Retrieval from the collection's own vocabulary, and a folder of two places through `init`.

Two rooms of the demo scene, rendered with different textures (seeds 0 and 1, five 320x240 views
each), under names with spaces in a folder with a space, in one database with a space.
"""

from __future__ import annotations

import inspect
import json
import shutil
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from colmap_hartley import pipeline
from colmap_hartley.colmap import database, features, matching, retrieval
from colmap_hartley.options import load_options
from colmap_hartley.report import CollectionReport
from colmap_hartley.summary import format_summary
from colmap_hartley.validation import OptionError


def test_auto_num_words_is_a_clipped_power_of_two():
    assert retrieval.auto_num_words(322_061) == 4096
    assert retrieval.auto_num_words(100_000) == 1024
    assert retrieval.auto_num_words(1_000) == 256
    assert retrieval.auto_num_words(10**9) == 4096
    assert retrieval.auto_num_words(0) == 256
    for n in (5_000, 70_000, 300_000):
        w = retrieval.auto_num_words(n)
        assert w & (w - 1) == 0 and (n / w >= 64 or w == 256)


@pytest.mark.parametrize("function", [features.extract, matching.match])
def test_lock_timeout_comes_from_the_caller(function):
    """No default: the one default is `InitOptions.lock_timeout`."""
    parameter = inspect.signature(function).parameters["lock_timeout"]
    assert parameter.kind is inspect.Parameter.KEYWORD_ONLY and parameter.default is inspect.Parameter.empty


def test_top_scale_indices_choose_as_colmap_does():
    kp = np.zeros((5, 6))
    kp[:, 2] = kp[:, 5] = [1.0, 4.0, 2.0, 8.0, 3.0]  # a11 = a22 = scale
    assert retrieval.top_scale_indices(kp, 2).tolist() == [1, 3]
    assert retrieval.top_scale_indices(kp, 9).tolist() == [0, 1, 2, 3, 4]


@pytest.mark.parametrize("budget", [0, 1, 7, 600, 2060, 5000])
def test_even_quota_fills_small_images_first_and_sums_to_the_budget(budget):
    counts = np.array([10, 1000, 1000, 0, 50])
    q = retrieval._even_quota(counts, min(budget, int(counts.sum())))
    assert q.sum() == min(budget, counts.sum()) and (q <= counts).all() and (q >= 0).all()
    if budget >= 600:
        assert q[0] == 10 and q[4] == 50 and abs(int(q[1]) - int(q[2])) <= 1
    assert q[3] == 0


def test_options_are_checked():
    with pytest.raises(OptionError, match="num_words"):
        retrieval.RetrievalOptions(num_words="many")
    with pytest.raises(OptionError, match="num_neighbors"):
        retrieval.RetrievalOptions(num_neighbors=0)
    assert matching.resolve_strategy(matching.MatchingOptions(), 61) is matching.Strategy.RETRIEVAL
    assert matching.resolve_strategy(matching.MatchingOptions(), 60) is matching.Strategy.EXHAUSTIVE
    tree = matching.MatchingOptions(vocab_tree_path="t.bin")
    assert matching.resolve_strategy(tree, 61) is matching.Strategy.VOCABTREE


@pytest.fixture(scope="module")
def two_rooms(tmp_path_factory):
    from colmap_hartley import demo

    root = tmp_path_factory.mktemp("rooms")
    images = root / "my photos"
    images.mkdir()
    room = {}
    for seed, label in ((0, "room a"), (1, "room b")):
        scene = demo.make_demo_scene(root / label, seed=seed, num_images=5, width=320, height=240)
        for i, name in enumerate(sorted(scene.cameras)):
            dst = f"{label} view {i}.png" if seed == 0 else f"IMG {9 - i:04d} ({label}).png"
            shutil.copy(scene.image_dir / name, images / dst)
            room[dst] = label
    db = root / "data base.db"
    features.extract(db, images, load_options().features, num_threads=2, lock_timeout=30.0)
    return db, images, room


def _opts(**kw) -> retrieval.RetrievalOptions:
    # All features: the two rendered rooms share their geometry (room corner, boxes) and differ in
    # their textures, which live at small scales; the largest-scale 1024 see mostly the shared
    # structure here. Real places differ in structure too.
    kw.setdefault("max_num_features", 100_000)
    return retrieval.RetrievalOptions(num_words=256, num_neighbors=3, **kw)


@pytest.mark.slow
def test_vocabulary_is_written_next_to_the_database_and_reused(two_rooms, tmp_path):
    src, _, _ = two_rooms
    db = tmp_path / "copy of db.db"
    shutil.copy(src, db)
    info = retrieval.ensure_vocabulary(db, _opts())
    path, desc = retrieval.vocabulary_paths(db, _opts())
    assert Path(info.path) == path and path.is_file() and desc.is_file() and not info.reused
    assert info.num_words == 256 and info.num_images == 10
    assert info.num_descriptors_sampled == min(256 * 64, info.num_descriptors_total)
    assert json.loads(desc.read_text())["key"] == _opts().build_key(256, 0)
    mtime = path.stat().st_mtime_ns
    again = retrieval.ensure_vocabulary(db, _opts())
    assert again.reused and path.stat().st_mtime_ns == mtime
    # other build options: built again in place; a damaged file: built again
    other = retrieval.ensure_vocabulary(db, _opts(), seed=1)
    assert not other.reused and other.key["seed"] == 1
    path.write_bytes(path.read_bytes()[:100])
    repaired = retrieval.ensure_vocabulary(db, _opts(), seed=1)
    assert not repaired.reused and path.stat().st_size > 1000
    assert not [p for p in db.parent.iterdir() if ".tmp" in p.name]
    # the largest-scale subset only: fewer descriptors, another key
    top = retrieval.ensure_vocabulary(db, _opts(max_num_features=64))
    assert not top.reused and top.num_descriptors_total <= 10 * 64


def test_retrieval_ranks_the_own_room_first(two_rooms, tmp_path):
    src, _, room = two_rooms
    db = tmp_path / "db.db"
    shutil.copy(src, db)
    info = retrieval.ensure_vocabulary(db, _opts())
    ranked = retrieval.rank_images(db, info.path, _opts(), num_images=9)
    assert set(ranked) == set(room)
    # the same ranking on every run (pycolmap's threaded query is not: a rerun would match other pairs)
    assert all(retrieval.rank_images(db, info.path, _opts(), num_images=3)
               == {n: o[:3] for n, o in ranked.items()} for _ in range(4))
    own_top3 = 0
    for name, others in ranked.items():
        assert name not in others and len(others) == 9
        assert room[others[0]] == room[name], (name, others)
        own_top3 += sum(room[o] == room[name] for o in others[:3])
    assert own_top3 >= 0.8 * 30


def test_matching_by_retrieval_pairs_within_rooms(two_rooms, tmp_path):
    src, _, room = two_rooms
    db = tmp_path / "db.db"
    shutil.copy(src, db)
    options = load_options(overrides={"matching": {"strategy": "retrieval", "retrieval": {
        "num_words": 256, "num_neighbors": 3, "max_num_features": 100_000}}}).matching
    done = matching.match(db, options, num_threads=2, seed=0, lock_timeout=30.0)
    assert done.strategy is matching.Strategy.RETRIEVAL and done.vocabulary is not None
    graph = database.read_pair_graph(db)
    # each image met at most its 3 neighbours and was met by others: far fewer than 45 pairs
    assert 0 < len(graph) <= 10 * 3
    assert all(room[a] == room[b] for a, b, n, _ in graph if n >= 15)
    again = matching.match(db, options, num_threads=2, seed=0, lock_timeout=30.0)
    assert again.vocabulary.reused and database.read_pair_graph(db) == graph


@pytest.mark.slow
def test_a_folder_of_two_places_gives_a_model_each(two_rooms, tmp_path):
    """The multi-scene path of `init`: one model per room in OUTPUT/scene<i>, the collection's
    report says which photos went where; nothing registered across rooms."""
    src, images, room = two_rooms
    db = tmp_path / "db.db"
    shutil.copy(src, db)
    options = load_options(overrides={"export": {"render": False}})
    report = pipeline.init(db, image_path=images, output=tmp_path / "out", options=options, progress=False)
    assert isinstance(report, CollectionReport)
    data = json.loads((tmp_path / "out" / "report.json").read_text())
    assert len(data["scenes"]) == 2 and data["matching"]["strategy"] == "exhaustive"
    seen = set()
    for scene in data["scenes"]:
        assert len({room[n] for n in scene["images"]}) == 1
        assert scene["registered_images"] == len(scene["images"]) == 5
        sub = json.loads((tmp_path / "out" / scene["report"]).read_text())
        assert set(sub["images"]) == set(scene["images"]) and sub["scene"] == scene["scene"]
        model = (tmp_path / "out" / scene["folder"] / "sparse" / "0")
        assert (model / "images.bin").is_file() and (tmp_path / "out" / scene["folder"] / "points.ply").is_file()
        seen |= set(scene["images"])
    assert seen == set(room) and not data["left_out"]
    assert {n: v["scene"] for n, v in data["images"].items()} == {
        n: i for i, s in enumerate(data["scenes"]) for n in s["images"]}
    assert report.registered_images == 10 and report.num_images == 10
    assert next(iter(data)) == "summary"
    summary = data["summary"]
    assert (summary["scenes"], summary["images"], summary["registered"]) == (2, 10, 10)
    assert all(pycolmap.Reconstruction(m).num_reg_images() == 5 for m in summary["models"])
    for scene in data["scenes"]:
        assert (tmp_path / "out" / scene["folder"] / "pairs.json").is_file()
        assert (tmp_path / "out" / scene["folder"] / "focals.png").is_file()
    text = format_summary(report)
    assert "scene 0 (5 images, scene0/):" in text and "scene 1 (5 images, scene1/):" in text
    assert text.count("model: 5 of 5 images registered") == 2
    # a rerun into the same folder replaces the scenes' outputs
    again = pipeline.init(db, output=tmp_path / "out", options=options, progress=False)
    assert again.registered_images == 10

"""Split a matched collection into scenes: the groups of images that verified pairs join.

A folder often holds several places. Each group becomes its own model (calibration, seed and
mapping run per group); an image in no group is reported with the reason. Pure Python: the pairs
come from `database.read_pair_graph`.

Which pairs join images:

* a pair is an edge when COLMAP verified it with at least `min_inliers` inliers (15: the mapper's
  own ``min_num_matches``, so the pairs mapping would use anyway) and its configuration is not
  WATERMARK (a translation at the image border: a time stamp or a logo, the classical glue between
  unrelated photos), DEGENERATE or UNDEFINED;
* a false pair between two places (repetitive texture, the same poster in two streets) is weak and
  alone: on mixed66 the 74 cross-scene pairs reached at most 11 inliers, 4 below the edge bar, while
  same-scene pairs reach 2205. So *core* groups are formed from strong edges (`strong_inliers`:
  COLMAP's bar for an initial pair, 100), and two groups of several images merge through weak edges
  only when the link is corroborated: `min_link_pairs` pairs or more, between `min_link_images`
  different images or more on each side. A single image joins the one group it is linked to most
  strongly (it cannot chain two groups). A link not followed is reported (``rejected_links``).

A wrongly cut real bridge costs two models where one was possible; a followed false bridge costs
calibration pooled across places and one seed for both, which is worse.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable
from dataclasses import dataclass, field

from colmap_hartley.validation import check_fields

__all__ = ["Link", "Scene", "SceneOptions", "SceneSplit", "connected_components", "split_scenes"]

#: Verified configurations that never join images.
NOT_EDGES = frozenset({"WATERMARK", "DEGENERATE", "UNDEFINED"})


@dataclass(kw_only=True)
class SceneOptions:
    enabled: bool = True  # False: the whole database is one scene, as COLMAP's mapper sees it
    min_inliers: int = 15  # a verified pair is an edge from this many inliers
    strong_inliers: int = 100  # edges this strong form core groups without further evidence
    min_link_pairs: int = 2  # two groups merge through weaker edges with this many pairs, ...
    min_link_images: int = 2  # ... between at least this many different images on each side
    min_scene_size: int = 2  # smaller groups are not reconstructed (two images make a model here)

    def __post_init__(self):
        check_fields(self, positive=("min_inliers", "strong_inliers", "min_link_pairs", "min_link_images",
                                     "min_scene_size"))


@dataclass(frozen=True)
class Link:
    """A verified pair as the split sees it."""

    name1: str
    name2: str
    inliers: int
    config: str = "UNCALIBRATED"  # COLMAP's TwoViewGeometry configuration name


@dataclass
class Scene:
    images: list[str]
    num_pairs: int  # edges inside the scene
    num_strong_pairs: int

    def to_json(self) -> dict:
        return {"images": self.images, "num_pairs": self.num_pairs, "num_strong_pairs": self.num_strong_pairs}


@dataclass
class SceneSplit:
    scenes: list[Scene]  # largest first
    left_out: dict[str, str]  # image name -> why it is in no scene
    # links not followed: {"scenes": [i, j] (None: a group that is no scene), "pairs": [[a, b, inliers]], "why"}
    rejected_links: list[dict] = field(default_factory=list)

    def to_json(self) -> dict:
        return {"scenes": [s.to_json() for s in self.scenes], "left_out": self.left_out,
                "rejected_links": self.rejected_links}


def connected_components(nodes: Iterable, edges: Iterable[tuple]) -> list[list]:
    """Connected components (union-find), each sorted, largest first, then by first member."""
    parent = {n: n for n in nodes}

    def find(x):
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for a, b in edges:
        ra, rb = find(a), find(b)
        if ra != rb:
            parent[max(ra, rb)] = min(ra, rb)
    groups = defaultdict(list)
    for n in parent:
        groups[find(n)].append(n)
    return sorted((sorted(g) for g in groups.values()), key=lambda g: (-len(g), g[0]))


def _merges(edges: list[Link], group_of: dict[str, int], o: SceneOptions) -> tuple[list[tuple[int, int]], dict]:
    """One round of the weak-link rule (module docstring): the group pairs to merge, and the links
    between groups of several images that are not followed, with why."""
    sizes: dict[int, int] = defaultdict(int)
    for g in group_of.values():
        sizes[g] += 1
    links = defaultdict(list)
    for p in edges:
        ga, gb = group_of[p.name1], group_of[p.name2]
        if ga != gb:
            links[(min(ga, gb), max(ga, gb))].append(p)
    merge, rejected, joins, singles = [], {}, {}, []
    for (ga, gb), ps in links.items():
        if sizes[ga] == 1 and sizes[gb] == 1:
            singles.append((ga, gb))
        elif sizes[ga] == 1 or sizes[gb] == 1:
            single, group = (ga, gb) if sizes[ga] == 1 else (gb, ga)
            weight = sum(p.inliers for p in ps)
            if weight > joins.get(single, (0, None))[0]:
                joins[single] = (weight, group)  # against the groups as they were: no chaining
        else:
            side_a = {p.name1 if group_of[p.name1] == ga else p.name2 for p in ps}
            side_b = {p.name1 if group_of[p.name1] == gb else p.name2 for p in ps}
            need = min(o.min_link_images, sizes[ga], sizes[gb])
            if len(ps) >= o.min_link_pairs and len(side_a) >= need and len(side_b) >= need:
                merge.append((ga, gb))
            else:
                rejected[(ga, gb)] = {
                    "pairs": sorted(([p.name1, p.name2, p.inliers] for p in ps), key=lambda r: -r[2]),
                    "why": f"{len(ps)} weak pair(s) between {len(side_a)} and {len(side_b)} image(s) of groups of "
                           f"{sizes[ga]} and {sizes[gb]} images (a merge needs {o.min_link_pairs} pairs between "
                           f"{need} different images on each side, or one pair of >= {o.strong_inliers} inliers)"}
    merge += [(single, group) for single, (_, group) in joins.items()]
    # Single images linked only to single images pair up when nothing else is left to do, so that an
    # image prefers a real group.
    return merge or singles, rejected


def split_scenes(names: Iterable[str], links: Iterable[Link], options: SceneOptions | None = None, *,
                 num_keypoints: dict[str, int] | None = None) -> SceneSplit:
    """Group the images `names` into scenes by the verified pairs `links` (any inlier count; see the
    module for the rule). `num_keypoints` lets the report say "no keypoints" where that is why."""
    o = options or SceneOptions()
    names = sorted(set(names))
    known = set(names)
    links = [p for p in links if p.name1 in known and p.name2 in known and p.name1 != p.name2]
    edges = [p for p in links if p.inliers >= o.min_inliers and p.config not in NOT_EDGES]
    core = connected_components(names, [(p.name1, p.name2) for p in edges if p.inliers >= o.strong_inliers])
    group_of = {n: i for i, g in enumerate(core) for n in g}
    while True:
        merge, rejected = _merges(edges, group_of, o)
        if not merge:
            break
        merged = connected_components(sorted(set(group_of.values())), merge)
        new_id = {g: i for i, comp in enumerate(merged) for g in comp}
        group_of = {n: new_id[g] for n, g in group_of.items()}
    members: dict[int, list[str]] = defaultdict(list)
    for n in names:
        members[group_of[n]].append(n)
    groups = sorted(members.values(), key=lambda g: (-len(g), g[0]))
    best: dict[str, tuple[int, str]] = {}
    for p in links:
        if p.config in NOT_EDGES:
            continue
        for a, b in ((p.name1, p.name2), (p.name2, p.name1)):
            if p.inliers > best.get(a, (0, ""))[0]:
                best[a] = (p.inliers, b)
    scenes, left_out = [], {}
    for g in groups:
        inside = set(g)
        pairs_in = [p for p in edges if p.name1 in inside and p.name2 in inside]
        if len(g) >= o.min_scene_size:
            scenes.append(Scene(g, len(pairs_in), sum(p.inliers >= o.strong_inliers for p in pairs_in)))
            continue
        for n in g:
            left_out[n] = _why_left_out(n, len(g), best.get(n), num_keypoints, o, rejected, group_of)
    scene_of = {n: i for i, s in enumerate(scenes) for n in s.images}
    first = {}
    for n, g in group_of.items():
        first.setdefault(g, n)
    rejected_links = [{"scenes": [scene_of.get(first[ga]), scene_of.get(first[gb])], **info}
                      for (ga, gb), info in rejected.items()]
    return SceneSplit(scenes, left_out, rejected_links)


def _why_left_out(name, group_size, best, num_keypoints, o, rejected, group_of) -> str:
    if num_keypoints is not None and num_keypoints.get(name, 1) == 0:
        return "no keypoints (an unreadable or featureless image)"
    if best is None:
        return "no verified pair with any other image"
    inliers, other = best
    if inliers < o.min_inliers:
        return f"no pair with {o.min_inliers} or more verified inliers (best: {inliers} with {other})"
    for (ga, gb), info in rejected.items():
        if group_of[name] in (ga, gb):
            return f"its only links were not followed: {info['why']}"
    return f"in a group of {group_size} image(s), fewer than min_scene_size = {o.min_scene_size}"

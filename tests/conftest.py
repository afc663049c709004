"""Shared fixtures: the built-in demo scene, and the real image sets of ../shared/datasets."""

import json
import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# CI clones the repository next to a copy of shared/; COLMAP_HARTLEY_DATASETS points elsewhere.
DATASETS = Path(os.environ.get("COLMAP_HARTLEY_DATASETS", REPO.parent / "shared" / "datasets"))


def dataset(name: str) -> Path:
    """The folder of a real image set, or a skip with the reason."""
    path = DATASETS / name
    if not (path / "gt.json").exists():
        pytest.skip(f"real image set {name!r} not found at {path} (set COLMAP_HARTLEY_DATASETS to "
                    "the datasets folder of the workplace's shared/ to run this test)")
    return path


def true_focals(path: Path) -> dict[str, float]:
    images = json.loads((path / "gt.json").read_text())["images"]
    return {n: v["K"][0][0] for n, v in images.items() if v is not None}


@pytest.fixture(scope="session")
def demo_scene(tmp_path_factory):
    from colmap_hartley import demo

    return demo.make_demo_scene(tmp_path_factory.mktemp("demo"), seed=0, num_images=6)

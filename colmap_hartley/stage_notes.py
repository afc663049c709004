"""What each stage's line on the console says it did (`timing.StageLine.note`): a few words, counts
and names; the explanations are in report.json and under --verbose."""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import pycolmap

    from colmap_hartley.calibrate.focal_lengths import Calibration
    from colmap_hartley.colmap.database import Snapshot
    from colmap_hartley.colmap.features import Extraction
    from colmap_hartley.colmap.mapping import MappingResult
    from colmap_hartley.colmap.matching import Matched
    from colmap_hartley.initial_pair import SeedChoice
    from colmap_hartley.scenes import SceneSplit
    from colmap_hartley.selection.stage import Selection
    from colmap_hartley.stages import Written

__all__ = ["note_calibrate", "note_export", "note_extract", "note_map", "note_match", "note_prepare", "note_read",
           "note_seed", "note_select", "note_split", "note_write"]


def _n(count: int, word: str) -> str:
    return f"{count} {word}{'' if count == 1 else 's'}"


def note_prepare(db_path: Path, backup: Path | None) -> str:
    return f"new database {db_path}" if backup is None else f"backup {backup}"


def note_extract(result: Extraction) -> str:
    parts = []
    if result.extracted:
        parts.append(_n(len(result.extracted), "image"))
    if result.already:
        parts.append(f"{result.already} had features")
    if result.skipped:
        parts.append(f"{len(result.skipped)} skipped")
    return ", ".join(parts) or "no images"


def note_match(result: Matched) -> str:
    return str(result.strategy.value)


def note_read(snap: Snapshot) -> str:
    return f"{_n(len(snap.images), 'image')}, {_n(len(snap.pairs), 'verified pair')}"


def note_split(split: SceneSplit) -> str:
    sizes = [len(s.images) for s in split.scenes]
    text = "one scene" if len(sizes) == 1 else f"{len(sizes)} scenes of {', '.join(map(str, sizes))} images"
    return text + (f", {len(split.left_out)} left out" if split.left_out else "")


def note_calibrate(calib: Calibration) -> str:
    counts = Counter(str(f.status.value) for f in calib.images.values())
    return "focal lengths " + ", ".join(f"{n} {status}" for status, n in counts.most_common())


def note_seed(choice: SeedChoice) -> str:
    s = choice.seed
    if s is None:
        return "no pair fits; COLMAP's mapper chooses its own"
    return f"{s.name1} + {s.name2}, {len(s.points3D)} points"


def note_write(db_path: Path, written: Written, model: Path | None) -> str:
    text = f"{_n(written.focals, 'focal length')} into {db_path}"
    if written.kept:
        text += f", {_n(written.kept, 'prior')} of yours kept"
    if written.priors:
        text += f", {written.priors} marked as priors"
    return text + (f", two-view model in {model}" if model is not None else "")


def note_map(result: MappingResult, num_images: int) -> str:
    best: pycolmap.Reconstruction | None = result.best
    if best is None:
        return "no model"
    text = f"{best.num_reg_images()}/{num_images} images registered, {best.num_points3D()} points"
    if len(result.models) > 1:
        text += f", {len(result.models)} models"
    if len(result.attempts) > 1:
        text += f" ({len(result.attempts)} tries)"
    if result.attempts and result.attempts[0][0] == "global mapper":
        text += ", COLMAP's global mapper"
    return text


def note_select(selection: Selection | None) -> str:
    if selection is None:
        return "not run"
    if selection.skipped:
        return "skipped: " + selection.skipped
    return "; ".join(str(d.choice.value) for d in selection.decisions) or "nothing to decide"


def note_export(export: dict | None) -> str:
    if not export:
        return "report.json"
    names = [Path(export[k]).name for k in ("ply", "png") if export.get(k)]
    return ", ".join([*names, "report.json"])

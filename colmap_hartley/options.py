"""Options of `colmap-hartley init`, and presets read from TOML files (configs/).

A preset is a TOML file whose tables are the option groups below ([features], [matching], ...);
a key that is not an option is an error, with the list of the valid ones.
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from colmap_hartley.calibration import CalibrationOptions

Mapper = Literal["incremental", "global"]


@dataclass(kw_only=True)
class FeatureOptions:
    # One camera per image: photos of unknown origin may all differ. "single" shares one.
    camera_mode: Literal["per_image", "single"] = "per_image"
    camera_model: str = "SIMPLE_RADIAL"
    # COLMAP's default (-1) upsamples the image first: ~4x slower for ~2.6x the keypoints, which
    # a pair's F does not need on large images (fountain_p11, 1536x1024: same focal accuracy at 0.29
    # of plain COLMAP's time) but small ones do (temple_ring, 640x480: 8/16 registered at 0, 16/16
    # at -1; sacre_coeur, ~1070 px: 9/10 at 0, 10/10 at -1). "auto": -1 when the images' longer
    # side is at most `upsample_max_side`, else 0.
    first_octave: int | Literal["auto"] = "auto"
    upsample_max_side: int = 1200
    # With "auto", a collection of at most `few_images` images is upsampled and keeps up to
    # `few_images_max_num_features` keypoints whatever its size: with two views every match counts,
    # and extraction is cheap. Zoom set, adjacent pairs of good conditioning: focal error at most
    # 1.0 % this way, up to 10 % at first octave 0 and 4096 features. 0 turns this off.
    few_images: int = 3
    few_images_max_num_features: int = 16384
    # At first_octave 0 a 1536x1024 image gives ~4.7k keypoints, under the cap either way; the
    # cap bounds matching (quadratic in the count) on larger images.
    max_num_features: int = 4096
    max_image_size: int = 3200


@dataclass(kw_only=True)
class MatchingOptions:
    strategy: Literal["auto", "exhaustive", "sequential", "vocabtree"] = "auto"
    # "auto": exhaustive up to this many images, then sequential (or a vocabulary tree if given).
    exhaustive_max_images: int = 60
    sequential_overlap: int = 10
    vocab_tree_path: str = ""


@dataclass(kw_only=True)
class FundamentalOptions:
    method: Literal["magsac", "hartley-ransac"] = "magsac"
    # Sampson-distance inlier threshold in pixels (COLMAP verifies with 4 px; F for focal lengths
    # needs the tighter set).
    max_error: float = 1.0
    confidence: float = 0.9999
    max_iters: int = 10000
    # Pairs with fewer verified matches are not estimated.
    min_matches: int = 30


@dataclass(kw_only=True)
class InitialPairOptions:
    min_inliers: int = 50
    # Median triangulation angle (degrees) below which a pair is a poor seed. COLMAP asks 16 (then 4);
    # forward-moving sequences have no such pair, and 1 degree was enough to seed lund.
    min_triangulation_angle: float = 1.0
    # A pair whose homography explains this fraction of F's inliers is (nearly) planar or a rotation.
    max_homography_ratio: float = 0.85
    # Two-view bundle adjustment refines the focal lengths only of a pair this well conditioned;
    # with two views and noise it otherwise drifts (seen: 0.4-20 % at 0.5 px).
    refine_focal_min_conditioning: float = 0.1


@dataclass(kw_only=True)
class MappingOptions:
    mapper: Mapper = "incremental"
    # COLMAP's defaults are 30 and 10; forward-moving phone sequences need the lower values (field.md).
    abs_pose_min_num_inliers: int = 15
    min_model_size: int = 3
    refine_focal_length: bool = True
    multiple_models: bool = True
    # COLMAP's smallest triangulation angle (degrees). When the first mapping leaves more than
    # `retry_unregistered` of the images out, it is run again with `relaxed_tri_angle` (a camera
    # moving forward sees its points at fractions of a degree: lund 15/29 at 1.5, 29/29 at 0.5),
    # then with COLMAP choosing its own seed pair from our calibration; the most complete model wins.
    min_tri_angle: float = 1.5
    relaxed_tri_angle: float = 0.5
    retry_unregistered: float = 0.0


@dataclass(kw_only=True)
class ExportOptions:
    render: bool = True
    width: int = 1280
    height: int = 960


@dataclass(kw_only=True)
class InitOptions:
    features: FeatureOptions = field(default_factory=FeatureOptions)
    matching: MatchingOptions = field(default_factory=MatchingOptions)
    fundamental: FundamentalOptions = field(default_factory=FundamentalOptions)
    calibration: CalibrationOptions = field(default_factory=CalibrationOptions)
    initial_pair: InitialPairOptions = field(default_factory=InitialPairOptions)
    mapping: MappingOptions = field(default_factory=MappingOptions)
    export: ExportOptions = field(default_factory=ExportOptions)
    num_threads: int = 2
    seed: int = 0


class ConfigError(ValueError):
    """A preset file that cannot be used: the message names the file and the key."""


def _apply(obj, table: dict, where: str):
    fields = {f.name: f for f in dataclasses.fields(obj)}
    for key, value in table.items():
        if key not in fields:
            raise ConfigError(f"{where}: unknown key {key!r}; valid keys: {', '.join(sorted(fields))}")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current):
            if not isinstance(value, dict):
                raise ConfigError(f"{where}: {key!r} must be a table")
            _apply(current, value, f"{where}.{key}")
        else:
            if isinstance(current, tuple) and isinstance(value, list):
                value = tuple(value)
            if isinstance(current, bool) != isinstance(value, bool) or (
                    isinstance(current, (int, float)) and not isinstance(value, (int, float))
                    and not (key == "first_octave" and value == "auto")):
                raise ConfigError(f"{where}.{key}: expected {type(current).__name__}, got {value!r}")
            setattr(obj, key, type(current)(value) if isinstance(current, float) else value)


def load_options(path: str | Path | None = None, overrides: dict | None = None) -> InitOptions:
    """InitOptions from the defaults, then a TOML preset, then `overrides` (same nesting)."""
    options = InitOptions()
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"config file {p} does not exist (presets are in configs/)")
        try:
            table = tomllib.loads(p.read_text())
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{p}: not valid TOML: {exc}") from None
        _apply(options, table, str(p))
    if overrides:
        _apply(options, overrides, "command line")
    try:  # re-run validation of nested option classes
        options.calibration.__post_init__()
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    return options


def as_dict(options: InitOptions) -> dict:
    return dataclasses.asdict(options)

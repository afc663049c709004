"""Options of `colmap-hartley init`, and presets read from TOML files (configs/).

Each stage module owns its options (a kw_only dataclass, checked in ``__post_init__``); the
top-level `InitOptions` only nests them and holds what every stage uses: the one seed, the thread
count and how long to wait for a locked database.
A preset is a TOML file whose tables are the option groups ([features], [matching], ...); a key
that is not an option, or a value an option does not take, is an error naming the file and key.
"""

from __future__ import annotations

import dataclasses
import enum
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from colmap_hartley.calibrate.calibration_options import CalibrationOptions
from colmap_hartley.calibrate.distortion_options import DistortionOptions
from colmap_hartley.colmap.features import FeatureOptions
from colmap_hartley.colmap.mapping import MappingOptions
from colmap_hartley.colmap.matching import MatchingOptions
from colmap_hartley.export.render import ExportOptions
from colmap_hartley.initial_pair import InitialPairOptions
from colmap_hartley.scenes import SceneOptions
from colmap_hartley.selection.options import SelectionOptions
from colmap_hartley.solver.fundamental import FundamentalOptions
from colmap_hartley.validation import OptionError, check_fields

__all__ = ["ConfigError", "InitOptions", "as_dict", "load_options"]


@dataclass(kw_only=True)
class InitOptions:
    features: FeatureOptions = field(default_factory=FeatureOptions)
    matching: MatchingOptions = field(default_factory=MatchingOptions)
    scenes: SceneOptions = field(default_factory=SceneOptions)
    fundamental: FundamentalOptions = field(default_factory=FundamentalOptions)
    distortion: DistortionOptions = field(default_factory=DistortionOptions)
    calibration: CalibrationOptions = field(default_factory=CalibrationOptions)
    initial_pair: InitialPairOptions = field(default_factory=InitialPairOptions)
    mapping: MappingOptions = field(default_factory=MappingOptions)
    selection: SelectionOptions = field(default_factory=SelectionOptions)
    export: ExportOptions = field(default_factory=ExportOptions)
    num_threads: int = 2  # for COLMAP's extraction, matching and mapping
    seed: int = 0  # every random choice (RANSAC, bootstrap, COLMAP): runs are repeatable
    # Seconds to wait for a database another program holds (COLMAP's GUI, another tool or run) before
    # refusing with nothing written. A tool at work holds it for milliseconds and another run's
    # extraction or matching of a small set for seconds; a lock held this long will not go soon.
    lock_timeout: float = 30.0

    def __post_init__(self):
        check_fields(self, positive=("num_threads",), non_negative=("seed", "lock_timeout"))


class ConfigError(ValueError):
    """A preset or option value that cannot be used: one line naming the file (or flag) and the key."""


def _replaced(obj, table: dict, where: str):
    """A copy of the options dataclass `obj` with the values of `table` (nested tables for nested
    options), checked by the classes' own ``__post_init__``."""
    fields = {f.name: f for f in dataclasses.fields(obj)}
    changes = {}
    for key, value in table.items():
        if key not in fields:
            raise ConfigError(f"{where}: unknown key {key!r}; valid keys: {', '.join(sorted(fields))}")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current):
            if not isinstance(value, dict):
                raise ConfigError(f"{where}: {key!r} must be a table")
            changes[key] = _replaced(current, value, f"{where}.{key}")
        else:
            changes[key] = value
    try:
        return dataclasses.replace(obj, **changes)
    except OptionError as exc:
        raise ConfigError(f"{where}.{exc}") from None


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
        options = _replaced(options, table, str(p))
    if overrides:
        options = _replaced(options, overrides, "command line")
    return options


def _plain(value):
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def as_dict(options: InitOptions) -> dict:
    """The options as plain TOML/JSON values (enums as their strings, tuples as lists)."""
    return _plain(dataclasses.asdict(options))

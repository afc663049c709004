"""Options of `colmap-hartley init`, and presets read from TOML files: a path, or the name of a
preset shipped in the package (colmap_hartley/configs: default, few-images, large).

Each stage module owns its options (a kw_only dataclass, checked in ``__post_init__``); the
top-level `InitOptions` only nests them and holds what every stage uses: the one seed, the thread
count and how long to wait for a locked database.
A preset is a TOML file whose tables are the option groups ([features], [matching], ...); a key
that is not an option, or a value an option does not take, is an error naming the file and key,
and so is a file not saved as UTF-8 (TOML's encoding; a UTF-8 byte-order mark is accepted).
"""

from __future__ import annotations

import codecs
import dataclasses
import enum
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

from colmap_hartley.calibrate.calibration_options import CalibrationOptions
from colmap_hartley.calibrate.distortion_options import DistortionOptions
from colmap_hartley.colmap.database import WriteOptions
from colmap_hartley.colmap.features import FeatureOptions
from colmap_hartley.colmap.mapping import MappingOptions
from colmap_hartley.colmap.matching import MatchingOptions
from colmap_hartley.export.render import ExportOptions
from colmap_hartley.initial_pair import InitialPairOptions
from colmap_hartley.scenes import SceneOptions
from colmap_hartley.selection.options import SelectionOptions
from colmap_hartley.solver.fundamental import FundamentalOptions
from colmap_hartley.validation import OptionError, check_fields

__all__ = ["SEED_MAX", "ConfigError", "InitOptions", "as_dict", "load_options", "preset_names"]

#: COLMAP's random seed is a 32-bit signed integer.
SEED_MAX = 2**31 - 1


@dataclass(kw_only=True)
class InitOptions:
    features: FeatureOptions = field(default_factory=FeatureOptions)
    matching: MatchingOptions = field(default_factory=MatchingOptions)
    scenes: SceneOptions = field(default_factory=SceneOptions)
    fundamental: FundamentalOptions = field(default_factory=FundamentalOptions)
    distortion: DistortionOptions = field(default_factory=DistortionOptions)
    calibration: CalibrationOptions = field(default_factory=CalibrationOptions)
    initial_pair: InitialPairOptions = field(default_factory=InitialPairOptions)
    write: WriteOptions = field(default_factory=WriteOptions)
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
        if self.seed > SEED_MAX:
            raise OptionError(f"seed: must be at most {SEED_MAX} (COLMAP's random seed is a 32-bit integer), "
                              f"got {self.seed}")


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


def _presets():
    return resources.files("colmap_hartley") / "configs"


def preset_names() -> list[str]:
    """The presets shipped in the package, by the name `--config` takes."""
    return sorted(f.name.removesuffix(".toml") for f in _presets().iterdir() if f.name.endswith(".toml"))


def _preset_bytes(path: str | Path) -> tuple[bytes, str]:
    """The preset's bytes and how to name it: a file, else a shipped preset by its name."""
    p = Path(path)
    if p.is_file():
        return p.read_bytes(), str(p)
    name = str(path).removesuffix(".toml")
    if "/" not in name and name in preset_names():
        return (_presets() / f"{name}.toml").read_bytes(), f"preset {name}"
    raise ConfigError(f"config file {p} does not exist (presets shipped with colmap-hartley: "
                      f"{', '.join(preset_names())})")


def _preset_text(data: bytes, where: str) -> str:
    """TOML is UTF-8: a byte-order mark is dropped, UTF-16 or a legacy 8-bit encoding is one line."""
    if data.startswith(codecs.BOM_UTF8):
        data = data[len(codecs.BOM_UTF8):]
    elif data.startswith((codecs.BOM_UTF16_LE, codecs.BOM_UTF16_BE)) or b"\x00" in data[:256]:
        raise ConfigError(f"{where}: saved as UTF-16; a TOML preset must be saved as UTF-8")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data[:exc.start].count(b"\n") + 1
        raise ConfigError(f"{where}: not UTF-8 (byte 0x{data[exc.start]:02x} on line {line}: saved as Latin-1 or "
                          "Windows-1252?); a TOML preset must be saved as UTF-8") from None


def load_options(path: str | Path | None = None, overrides: dict | None = None) -> InitOptions:
    """InitOptions from the defaults, then a TOML preset (a file, or a shipped preset's name: see
    `preset_names`), then `overrides` (same nesting)."""
    options = InitOptions()
    if path is not None:
        data, where = _preset_bytes(path)
        try:
            table = tomllib.loads(_preset_text(data, where))
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{where}: not valid TOML: {exc}") from None
        options = _replaced(options, table, where)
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

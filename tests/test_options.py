"""Options: every bad value in a preset or on the command line is one line of error before anything is
written; the stage option classes check themselves; the defaults are written out in configs/."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import pytest

from colmap_hartley import cli, initial_pair
from colmap_hartley.calibrate import calibration_options
from colmap_hartley.colmap import features, mapping, matching
from colmap_hartley.export import render as export
from colmap_hartley.options import ConfigError, InitOptions, as_dict, load_options
from colmap_hartley.solver import fundamental
from colmap_hartley.validation import OptionError

# (table, key, bad value as TOML, words the message must hold)
BAD_PRESET_VALUES = [
    ("mapping", "mapper", '"glob"', "'incremental', 'global'"),
    ("matching", "strategy", '"x"', "'exhaustive'"),
    ("features", "first_octave", '"auto2"', "'auto'"),
    ("features", "max_num_features", "2.5", "an integer"),
    ("features", "camera_mode", '"per_frame"', "'per_image'"),
    ("features", "camera_model", '"PINHOLE_X"', "COLMAP camera model"),
    ("calibration", "share", '"sometimes"', "'always'"),
    ("calibration", "focal_bounds", "[1.0]", "a list of 2 numbers"),
    ("calibration", "min_ok_fraction", "1.5", "between 0 and 1"),
    ("fundamental", "max_error", "-1.0", "positive"),
    ("initial_pair", "max_candidates", "0", "positive"),
    ("export", "render", "1", "true or false"),
    (None, "seed", "-3", "zero or more"),
    (None, "num_threads", '"two"', "an integer"),
    ("calibration", "shareing", '"auto"', "unknown key 'shareing'"),
    ("mappings", "mapper", '"global"', "unknown key 'mappings'"),
]

BAD_FLAGS = [
    (["--mapper", "glob"], "invalid choice"),
    (["--share", "sometimes"], "invalid choice"),
    (["--camera_mode", "per_frame"], "invalid choice"),
    (["--num_threads", "two"], "invalid int value"),
    (["--num_threads", "0"], "num_threads"),
    (["--seed", "-1"], "seed"),
    (["--lock_timeout", "-1"], "lock_timeout"),
    (["--lock_timeout", "soon"], "invalid float value"),
    (["--no_such_flag"], "unrecognized arguments"),
]


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture
def database(tmp_path):
    """A valid COLMAP database file (empty): untouched by a run that stops at its options."""
    import pycolmap

    db = tmp_path / "project.db"
    pycolmap.Database.open(str(db)).close()
    return db


def _run(args: list[str]) -> int:
    try:
        return cli.main(args)
    except SystemExit as exc:  # argparse's own exit, with our one-line message
        return exc.code


def _assert_untouched(db: Path, before: str, tmp_path: Path) -> None:
    assert _digest(db) == before
    assert sorted(os.listdir(db.parent)) == sorted(["project.db", *[p.name for p in tmp_path.iterdir()
                                                                      if p.suffix == ".toml"]])


@pytest.mark.parametrize("table, key, value, words", BAD_PRESET_VALUES)
def test_bad_preset_value_is_one_line_and_nothing_written(tmp_path, capsys, database, table, key, value, words):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(f"[{table}]\n{key} = {value}\n" if table else f"{key} = {value}\n")
    before = _digest(database)
    for command in ("init", "calibrate"):
        code = _run([command, "--db", str(database), "--config", str(cfg), "-q"])
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 1
        assert len(err) == 1 and err[0].startswith("colmap-hartley: error:"), err
        assert words in err[0] and str(cfg) in err[0], err
        _assert_untouched(database, before, tmp_path)


@pytest.mark.parametrize("flags, words", BAD_FLAGS)
def test_bad_flag_is_one_line_and_nothing_written(tmp_path, capsys, database, flags, words):
    before = _digest(database)
    code = _run(["init", "--db", str(database), *flags, "-q"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1
    assert len(err) == 1 and err[0].startswith("colmap-hartley: error:") and words in err[0], err
    _assert_untouched(database, before, tmp_path)


@pytest.mark.parametrize("cls, field, bad", [
    (features.FeatureOptions, "first_octave", "auto2"),
    (matching.MatchingOptions, "strategy", "x"),
    (fundamental.FundamentalOptions, "confidence", 2.0),
    (calibration_options.CalibrationOptions, "share", "sometimes"),
    (initial_pair.InitialPairOptions, "min_inliers", 2.5),
    (mapping.MappingOptions, "mapper", "glob"),
    (export.ExportOptions, "width", 0),
])
def test_stage_options_check_themselves(cls, field, bad):
    with pytest.raises(OptionError, match=field):
        cls(**{field: bad})


def test_choices_become_enums_and_numbers_their_type():
    o = load_options(None, {"mapping": {"mapper": "global"}, "calibration": {"share": "never", "min_inliers": 20},
                            "fundamental": {"max_error": 2}, "features": {"first_octave": -1}})
    assert o.mapping.mapper is mapping.Mapper.GLOBAL
    assert o.calibration.share is calibration_options.ShareMode.NEVER
    assert isinstance(o.fundamental.max_error, float) and o.fundamental.max_error == 2.0
    assert o.features.first_octave == -1
    assert as_dict(o)["mapping"]["mapper"] == "global"
    with pytest.raises(ConfigError):
        load_options(Path("/no/such/preset.toml"))


def test_one_seed_and_one_thread_count():
    """The top-level options hold the seed and the thread count; no stage has its own."""
    names = {f for group in as_dict(InitOptions()).values() if isinstance(group, dict) for f in group}
    assert "seed" not in names and "num_threads" not in names

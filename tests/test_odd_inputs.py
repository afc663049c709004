"""Odd input that ended in a traceback or a wrong model: each is now a clear line before the first write,
or a correct result."""

from __future__ import annotations

import codecs
import hashlib
import os
import shutil
from pathlib import Path

import pycolmap
import pytest

from colmap_hartley import cli, pipeline, prepare
from colmap_hartley.colmap import database, features
from colmap_hartley.options import SEED_MAX, ConfigError, load_options, preset_names

NOT_UTF8 = os.fsdecode(b"caf\xe9.png")  # as os.listdir gives a Latin-1 name from a Windows ZIP


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _tree(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


def _one_error(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("colmap-hartley: error: "), err
    return err[0]


# ------------------------------------------------------------------------ a file name that is not UTF-8


def _with_latin1_name(demo_scene, folder: Path, names: list[str]) -> Path:
    folder.mkdir(parents=True)
    for name in names[:-1]:
        shutil.copy(demo_scene.image_dir / name, folder / name)
    shutil.copy(demo_scene.image_dir / names[-1], os.path.join(os.fsencode(folder), os.fsencode(NOT_UTF8)))
    return folder


def test_a_name_that_is_not_utf8_is_skipped_and_the_others_extracted(demo_scene, tmp_path):
    """pycolmap.import_images refused the whole list (TypeError): no photo was extracted."""
    images = _with_latin1_name(demo_scene, tmp_path / "images", ["view_03.png", "view_04.png", "view_05.png"])
    result = features.extract(tmp_path / "p.db", images, load_options().features, num_threads=2, lock_timeout=30.0)
    assert result.extracted == ["view_03.png", "view_04.png"]
    assert list(result.skipped) == ["caf\\xe9.png"]  # printable, and writable as JSON
    assert result.skipped["caf\\xe9.png"].reason is features.SkipReason.NAME_NOT_UTF8
    assert sorted(database.names_with_features(tmp_path / "p.db")) == ["view_03.png", "view_04.png"]


def test_a_folder_of_names_that_are_not_utf8_is_refused_before_any_write(tmp_path, capsys):
    images = tmp_path / "images"
    images.mkdir()
    (Path(os.fsdecode(os.path.join(os.fsencode(images), b"\xe9t\xe9.jpg")))).write_bytes(b"\xff\xd8\xff")
    code = cli.main(["init", "--database_path", str(tmp_path / "p.db"), "--image_path", str(images)])
    assert code == 1 and "UTF-8" in _one_error(capsys)
    assert _tree(tmp_path) == ["images", "images/" + os.fsdecode(b"\xe9t\xe9.jpg")]


@pytest.mark.slow
def test_a_run_with_a_name_that_is_not_utf8_reconstructs_the_others(demo_scene, tmp_path, capsys):
    names = sorted(demo_scene.cameras)
    images = _with_latin1_name(demo_scene, tmp_path / "images", names)
    code = cli.main(["init", "--database_path", str(tmp_path / "p.db"), "--image_path", str(images), "--no_render"])
    err = capsys.readouterr().err
    assert code == 0, err
    assert [ln for ln in err.splitlines() if "caf" in ln] == [
        "warning: skipped caf\\xe9.png: name not UTF-8: COLMAP's database stores UTF-8 names (unzipping a Windows "
        "ZIP leaves such names); rename the file"]
    rec = pycolmap.Reconstruction(str(tmp_path / "hartley" / "sparse" / "0"))
    assert rec.num_reg_images() == len(names) - 1


# ---------------------------------------------------------------------------------------- the seed


@pytest.mark.parametrize("seed", [str(SEED_MAX + 1), str(2**40), "-1"])
def test_a_seed_colmap_cannot_take_is_refused_before_any_write(demo_scene, tmp_path, capsys, seed):
    """2^31 passed the check and crashed in matching, after the database was made and features extracted."""
    code = cli.main(["init", "--database_path", str(tmp_path / "p.db"), "--image_path", str(demo_scene.image_dir),
                     "--seed", seed])
    assert code == 1 and "seed" in _one_error(capsys)
    assert _tree(tmp_path) == []
    assert load_options(None, {"seed": SEED_MAX}).seed == SEED_MAX


# ------------------------------------------------------------------------------ presets and their encodings


PRESET = "# caméra: a comment with an accent\n[features]\nmax_num_features = 1234\n"


@pytest.mark.parametrize("encoding, words", [("latin-1", "not UTF-8 (byte 0xe9 on line 1"),
                                             ("utf-16", "saved as UTF-16"), ("utf-16-le", "saved as UTF-16")])
def test_a_preset_not_saved_as_utf8_is_one_line(tmp_path, capsys, encoding, words):
    cfg = tmp_path / "preset.toml"
    cfg.write_bytes(PRESET.encode(encoding))
    with pytest.raises(ConfigError, match=words.replace("(", r"\(")):
        load_options(cfg)
    code = cli.main(["init", "--database_path", str(tmp_path / "p.db"), "--config", str(cfg)])
    line = _one_error(capsys)
    assert code == 1 and words in line and str(cfg) in line and "UTF-8" in line
    assert _tree(tmp_path) == ["preset.toml"]


def test_a_preset_with_a_byte_order_mark_loads(tmp_path):
    """Notepad's UTF-8 gave "Invalid statement (at line 1, column 1)"."""
    cfg = tmp_path / "preset.toml"
    cfg.write_bytes(codecs.BOM_UTF8 + PRESET.encode("utf-8"))
    assert load_options(cfg).features.max_num_features == 1234


def test_presets_are_shipped_in_the_package(tmp_path, monkeypatch):
    """`--config few-images` from any folder (it resolved from the repository's folder only)."""
    monkeypatch.chdir(tmp_path)
    assert preset_names() == ["default", "few-images", "large"]
    shipped = Path(pipeline.__file__).parent / "configs"
    assert load_options("few-images") == load_options(shipped / "few-images.toml")
    assert load_options("large.toml") == load_options(shipped / "large.toml")
    assert load_options("few-images").features.max_num_features == 16384
    (tmp_path / "mine.toml").write_text("seed = 7\n")
    assert load_options("mine.toml").seed == 7  # a path still works
    with pytest.raises(ConfigError, match="default, few-images, large"):
        load_options("fewimages")
    assert not (Path(pipeline.__file__).parents[1] / "configs").exists()  # one copy only


def test_the_package_data_holds_the_presets():
    import tomllib

    pyproject = tomllib.loads((Path(pipeline.__file__).parents[1] / "pyproject.toml").read_text())
    patterns = pyproject["tool"]["setuptools"]["package-data"]["colmap_hartley"]
    shipped = Path(pipeline.__file__).parent
    assert sorted(p.name for pattern in patterns for p in shipped.glob(pattern)) == \
        ["default.toml", "few-images.toml", "large.toml"]


# --------------------------------------------------- a database made by COLMAP on another folder


def _colmap_database(db: Path, image_path: Path, names: list[str]) -> Path:
    """A database as COLMAP makes it: the images named relative to `image_path`."""
    pycolmap.Database.open(str(db)).close()
    pycolmap.import_images(str(db), str(image_path), pycolmap.CameraMode.PER_IMAGE, image_names=names)
    return db


def test_a_database_made_on_the_parent_folder_is_refused_with_the_image_path_to_pass(demo_scene, tmp_path, capsys):
    """Every photo was imported again under its short name: 4 images became 8, every camera twice."""
    project = tmp_path / "project"
    images = project / "images"
    images.mkdir(parents=True)
    for name in sorted(demo_scene.cameras)[:4]:
        shutil.copy(demo_scene.image_dir / name, images / name)
    db = _colmap_database(project / "database.db", project, [f"images/{n}" for n in sorted(os.listdir(images))])
    before, tree = _digest(db), _tree(tmp_path)
    code = cli.main(["init", "--database_path", str(db), "--image_path", str(images)])
    line = _one_error(capsys)
    assert code == 1 and f"pass --image_path {project}" in line and "'images/view_00.png'" in line, line
    assert _digest(db) == before and _tree(tmp_path) == tree  # no backup, no output folder


def test_a_database_made_on_a_subfolder_is_refused_with_the_image_path_to_pass(demo_scene, tmp_path, capsys):
    images = tmp_path / "photos" / "day1"
    images.mkdir(parents=True)
    for name in sorted(demo_scene.cameras)[:3]:
        shutil.copy(demo_scene.image_dir / name, images / name)
    db = _colmap_database(tmp_path / "database.db", images, sorted(os.listdir(images)))
    before = _digest(db)
    code = cli.main(["calibrate", "--database_path", str(db), "--image_path", str(tmp_path / "photos")])
    line = _one_error(capsys)
    assert code == 1 and f"pass --image_path {images}" in line, line
    assert _digest(db) == before and not (tmp_path / "database.db.hartley-backup").exists()


def test_new_images_in_the_databases_own_folder_are_not_mistaken_for_a_move():
    db_names = {"a.jpg", "b.jpg"}
    assert prepare._relocated(db_names, ["a.jpg", "b.jpg", "sub/a.jpg"]) is None  # some names match
    assert prepare._relocated(db_names, ["c.jpg"]) is None
    assert prepare._relocated({"images/a.jpg"}, ["a.jpg"]) == ("images/a.jpg", "a.jpg")
    assert prepare._relocated({"a.jpg"}, ["x/y/a.jpg"]) == ("a.jpg", "x/y/a.jpg")


# ---------------------------------------------------------------------------- the database's folder


def test_the_databases_folder_is_made_only_after_every_check(demo_scene, tmp_path):
    output = tmp_path / "out"
    output.write_text("a file where the output folder should be")
    db = tmp_path / "new" / "sub" / "p.db"
    with pytest.raises(prepare.InitError):
        pipeline.init(db, image_path=demo_scene.image_dir, output=output, progress=False)
    assert not (tmp_path / "new").exists()
    assert prepare.prepare_database(db, demo_scene.image_dir, lock_timeout=1.0) is None
    assert db.parent.is_dir() and not db.exists()


def test_an_empty_database_file_says_image_path(tmp_path, capsys):
    db = tmp_path / "p.db"
    db.write_bytes(b"")
    code = cli.main(["init", "--database_path", str(db)])
    assert code == 1 and "--image_path" in _one_error(capsys)

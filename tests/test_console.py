"""The console: one plain line per stage, warnings in words, bars only on a terminal and never glued to a
log line, COLMAP's own log only under --verbose, and `calibrate` saying what it did."""

from __future__ import annotations

import fcntl
import io
import json
import logging
import os
import shutil
import struct
import sys
import termios

import pytest
from tqdm import tqdm

from colmap_hartley import cli, console
from colmap_hartley.console import CONSOLE, Verbosity
from colmap_hartley.timing import Timings


@pytest.fixture
def restore_logging():
    """configure() changes the package's logger and COLMAP's glog level: put them back after a test."""
    import pycolmap

    package = logging.getLogger("colmap_hartley")
    handlers, level, glog = list(package.handlers), package.level, pycolmap.logging.minloglevel
    yield
    package.handlers[:] = handlers
    package.setLevel(level)
    pycolmap.logging.minloglevel = glog


def _lines(text: str) -> list[str]:
    """What a terminal shows of each line: the last carriage-return segment."""
    return [ln.split("\r")[-1] for ln in text.split("\n") if ln.split("\r")[-1]]


def test_normal_lines_are_plain_and_module_lines_wait_for_verbose(capsys, restore_logging):
    console.configure(Verbosity.NORMAL)
    logging.getLogger(CONSOLE).info("extract   6 images, 5.2 s")
    logging.getLogger("colmap_hartley.colmap.features").info("extracting SIFT for 6 image(s)")
    logging.getLogger("colmap_hartley.pipeline").warning("skipped garbage.jpg: not an image")
    assert _lines(capsys.readouterr().err) == ["extract   6 images, 5.2 s",
                                               "warning: skipped garbage.jpg: not an image"]

    console.configure(Verbosity.VERBOSE)
    logging.getLogger("colmap_hartley.colmap.features").info("extracting SIFT for 6 image(s)")
    logging.getLogger("colmap_hartley.pipeline").debug("stage extract")
    assert _lines(capsys.readouterr().err) == ["INFO colmap_hartley.colmap.features: extracting SIFT for 6 image(s)",
                                               "DEBUG colmap_hartley.pipeline: stage extract"]

    console.configure(Verbosity.QUIET)
    logging.getLogger(CONSOLE).info("extract   6 images, 5.2 s")
    logging.getLogger("colmap_hartley.pipeline").warning("skipped garbage.jpg")
    assert _lines(capsys.readouterr().err) == ["warning: skipped garbage.jpg"]


def test_configure_again_does_not_print_twice(capsys, restore_logging):
    console.configure(Verbosity.NORMAL)
    console.configure(Verbosity.NORMAL)
    logging.getLogger(CONSOLE).info("read      6 images")
    assert _lines(capsys.readouterr().err) == ["read      6 images"]


def test_a_log_line_during_a_bar_is_a_line_of_its_own(capsys, restore_logging):
    """The bar is cleared before the line and drawn again after it (`features: 50%|...warning: ...` before)."""
    console.configure(Verbosity.NORMAL)
    bar = tqdm(total=4, desc="features", file=sys.stderr, mininterval=0, ncols=80)
    bar.update(2)
    logging.getLogger("colmap_hartley.pipeline").warning("skipped cut.jpg: truncated")
    bar.update(2)
    bar.close()
    err = capsys.readouterr().err
    assert "warning: skipped cut.jpg: truncated" in _lines(err)
    for line in err.split("\n"):
        for segment in line.split("\r"):
            assert "warning" not in segment or segment.startswith("warning"), repr(segment)


def _pty(columns: int):
    master, slave = os.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, columns, 0, 0))
    return master, os.fdopen(slave, "w")


def test_bars_on_a_terminal_only():
    assert not console.bars_enabled(Verbosity.NORMAL, io.StringIO())  # a redirected log
    master, tty = _pty(100)
    try:
        assert console.bars_enabled(Verbosity.NORMAL, tty)
        assert console.bars_enabled(Verbosity.VERBOSE, tty)
        assert not console.bars_enabled(Verbosity.QUIET, tty)
    finally:
        tty.close()
        os.close(master)
    master, tty = _pty(0)  # a pseudo-terminal nobody sized: tqdm would draw empty bars
    try:
        assert not console.bars_enabled(Verbosity.NORMAL, tty)
    finally:
        tty.close()
        os.close(master)


def test_a_stage_line_says_what_and_how_long(capsys, restore_logging):
    console.configure(Verbosity.NORMAL)
    timings = Timings()
    with timings.stage("extract") as line:
        line.note = "6 images"
    with pytest.raises(RuntimeError), timings.stage("match"):  # a failed stage has no line: the error says it
        raise RuntimeError("no")
    scene = Timings(label="scene 1: ")
    with scene.stage("pairs"):
        pass
    lines = _lines(capsys.readouterr().err)
    assert len(lines) == 2
    assert lines[0].startswith("extract   6 images, ") and lines[0].endswith(" s")
    assert lines[1].startswith("scene 1: pairs     ") and lines[1].endswith(" s")
    assert set(timings.stages) == {"extract", "match"}


def test_colmaps_own_log_only_under_verbose(tmp_path, capfd, restore_logging):
    """An unreadable image was `E2026... images.cc:55] garbage.jpg BITMAP_ERROR` on the console."""
    import pycolmap

    images = tmp_path / "images"
    images.mkdir()
    (images / "garbage.jpg").write_bytes(b"<html>404</html>")
    for verbosity, shown in ((Verbosity.NORMAL, False), (Verbosity.VERBOSE, True)):
        console.configure(verbosity)
        db = tmp_path / f"{verbosity}.db"
        pycolmap.Database.open(str(db)).close()
        pycolmap.import_images(str(db), str(images), pycolmap.CameraMode.PER_IMAGE, image_names=["garbage.jpg"])
        err = capfd.readouterr().err
        assert ("BITMAP_ERROR" in err) is shown, err


def test_calibrate_help_describes_calibrate():
    parser = cli._build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    text = sub.choices["calibrate"].format_help()
    assert "No model is made" in text and "--mark_priors" in text and "has_prior_focal_length" in text
    assert "two images" in text and "colmap-hartley init" in text  # the two-image rescue is init's
    assert "two-view model is built from the best pair" not in text and "--demo" not in text
    assert "incremental_mapping" in text  # a pycolmap line: no colmap binary is installed by the set-up


def test_colmap_names_and_their_aliases(tmp_path):
    parser = cli._build_parser()
    a = parser.parse_args(["init", "--database_path", "a.db", "--output_path", "out", "--image_path", "im",
                           "--num_threads", "3"])
    b = parser.parse_args(["init", "--db", "a.db", "--output", "out", "--image_path", "im", "--num_threads", "3"])
    assert vars(a) == vars(b)
    assert str(a.database_path) == "a.db" and str(a.output_path) == "out"
    c = parser.parse_args(["calibrate", "--database_path", "a.db", "--mark_priors"])
    assert cli._overrides(c)["write"] == {"mark_priors": True}
    with pytest.raises(SystemExit):  # marking priors is calibrate's
        parser.parse_args(["init", "--database_path", "a.db", "--mark_priors"])


@pytest.mark.slow
def test_a_redirected_run_reads_like_a_log(demo_scene, tmp_path):
    """A whole `init` with stderr to a pipe: no bar, no level or module prefix, no COLMAP log line, one
    short line per stage, each unusable file named once."""
    import subprocess

    images = tmp_path / "images"
    shutil.copytree(demo_scene.image_dir, images)
    (images / "garbage.jpg").write_bytes(b"<html>404 not found</html>")
    (images / "cut.jpg").write_bytes(b"\xff\xd8\xff\xe0\x00\x10JFIF\x00" + bytes(200))
    cmd = [sys.executable, "-m", "colmap_hartley.cli", "init", "--database_path", str(tmp_path / "p.db"),
           "--image_path", str(images), "--no_render"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600,
                       env={**os.environ, "PYTHONPATH": str(cli.Path(cli.__file__).parents[1])})
    assert r.returncode == 0, r.stderr[-3000:]
    err = r.stderr
    assert "\r" not in err and "it/s" not in err and "image/s" not in err
    assert "INFO" not in err and "colmap_hartley." not in err
    assert not [ln for ln in err.splitlines() if ln[:1] in "IWEF" and ln[1:5].isdigit()], err  # glog's lines
    stages = [ln.split()[0] for ln in err.splitlines() if not ln.startswith("warning")]
    assert stages == ["prepare", "extract", "match", "read", "split", "pairs", "calibrate", "seed", "write", "map",
                      "select", "export"], err
    assert max(len(ln) for ln in err.splitlines()) < 200, err
    assert err.count("garbage.jpg") == 1 and err.count("cut.jpg") == 1, err


@pytest.mark.slow
def test_calibrate_says_what_it_did_and_marks_trusted_priors(demo_scene, tmp_path, capsys):
    from colmap_hartley.colmap import database

    db = tmp_path / "new" / "p.db"  # its folder is made
    code = cli.main(["calibrate", "--database_path", str(db), "--image_path", str(demo_scene.image_dir),
                     "--mark_priors"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    lines = captured.err.splitlines()
    report = json.loads((db.parent / "hartley" / "report.json").read_text())
    trusted = {n for n, im in report["images"].items() if im["focal_status"] == "ok"}
    assert trusted, report["images"]  # the demo has at least one "ok" focal length under the claim bound
    write = next(ln for ln in lines if ln.startswith("write "))
    assert "6 focal lengths into" in write and f"{len(trusted)} marked as priors" in write and "two-view" not in write
    assert not [ln for ln in lines if ln.startswith(("map ", "select "))]
    assert any(ln.startswith("next: ") and "incremental_mapping" in ln for ln in lines)
    records = database.read_images(db)
    assert {n for n, r in records.items() if r.has_prior_focal_length} == trusted  # only "ok" ones are marked


def test_mark_priors_marks_the_cameras_all_of_whose_images_are_trusted(demo_scene, tmp_path):
    import pycolmap

    from colmap_hartley.colmap import database

    db = tmp_path / "p.db"
    pycolmap.Database.open(str(db)).close()
    names = sorted(demo_scene.cameras)[:4]
    pycolmap.import_images(str(db), str(demo_scene.image_dir), pycolmap.CameraMode.PER_IMAGE, image_names=names)
    focals = {n: 500.0 + i for i, n in enumerate(names)}
    # names[2] and names[3] share one camera; only names[2] is trusted: the shared camera is not marked.
    _, images = database.write_calibration(db, [names[2:]], focals, mark_priors=names[:3], timeout=5.0)
    assert [images[n].has_prior_focal_length for n in names] == [True, True, False, False]
    _, images = database.write_calibration(db, [], {names[3]: 510.0}, timeout=5.0)  # the default marks none
    assert not images[names[3]].has_prior_focal_length


def test_init_says_it_marks_no_prior(tmp_path, caplog):
    """write.mark_priors is calibrate's: init's own mapper would hold marked cameras fixed."""
    import pycolmap

    from colmap_hartley import pipeline
    from colmap_hartley.options import load_options

    db = tmp_path / "p.db"
    pycolmap.Database.open(str(db)).close()
    with pytest.raises(pipeline.InitError, match="holds no images"):
        pipeline.init(db, output=tmp_path / "out", options=load_options(None, {"write": {"mark_priors": True}}),
                      progress=False)
    assert "no camera is marked" in caplog.text


@pytest.mark.slow
def test_calibrate_on_two_images_says_colmaps_mapper_gives_no_model(demo_scene, tmp_path, capsys):
    from colmap_hartley import pipeline

    images = tmp_path / "images"
    images.mkdir()
    for name in ("view_03.png", "view_04.png"):
        shutil.copy(demo_scene.image_dir / name, images / name)
    db = tmp_path / "p.db"
    report = pipeline.calibrate_only(db, image_path=images, output=tmp_path / "out", progress=False)
    assert report.made_model is False and report.registered_images == 0
    code = cli.main(["calibrate", "--database_path", str(db), "--output_path", str(tmp_path / "out")])
    out, err = capsys.readouterr()
    assert code == 0, err
    assert "two images: COLMAP's mapper makes no model of two; `colmap-hartley init` does" in out


@pytest.mark.slow
def test_four_copies_of_one_photo_claim_nothing_and_calibrate_warns(demo_scene, tmp_path, capsys):
    """No motion at all: no focal claimed, none written (COLMAP's guess stays), and calibrate warns."""
    from colmap_hartley.colmap import database

    images = tmp_path / "images"
    images.mkdir()
    for name in ("a.png", "b.png", "c.png", "d.png"):
        shutil.copy(demo_scene.image_dir / "view_02.png", images / name)
    db = tmp_path / "p.db"
    code = cli.main(["calibrate", "--database_path", str(db), "--image_path", str(images)])
    out, err = capsys.readouterr()
    assert code == 0, err
    assert "warning: no focal length could be recovered" in err, err
    report = json.loads((tmp_path / "hartley" / "report.json").read_text())
    assert all(im["focal_status"] not in ("ok", "weak", "shared") for im in report["images"].values()), report
    guess = 1.2 * max(report["images"]["a.png"]["width"], report["images"]["a.png"]["height"])
    assert all(database.focal_length(r) == pytest.approx(guess) for r in database.read_images(db).values())

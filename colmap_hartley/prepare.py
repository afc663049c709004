"""The prepare stage: everything that can refuse a run is checked before the first write, then the
database is backed up and the output folder claimed."""

from __future__ import annotations

import logging
import re
import shutil
from pathlib import Path

from colmap_hartley import files
from colmap_hartley.colmap import database, features
from colmap_hartley.report import FOCALS_NAME, PAIRS_NAME, REPORT_NAME

logger = logging.getLogger("colmap_hartley.pipeline")

__all__ = ["MARKER_NAME", "InitError", "check_output", "prepare_database", "prepare_output"]

MARKER_NAME = ".colmap-hartley"


class InitError(RuntimeError):
    """A problem with the user's input that stops the run: the message says what to do."""


def check_output(output: Path, overwrite: bool) -> None:
    """Refuse a folder with content that is not an earlier (or interrupted) run's, or that cannot be
    written; writes nothing."""
    if output.exists() and not output.is_dir():
        raise InitError(f"output {output} exists and is not a folder")
    if output.exists() and any(output.iterdir()):
        ours = (output / MARKER_NAME).exists() or (output / REPORT_NAME).exists()
        if not (ours or overwrite):
            raise InitError(f"output folder {output} is not empty and holds no earlier colmap-hartley run; "
                            "choose another --output or pass --overwrite")
    files.check_writable(output, what="the output folder")


def prepare_output(output: Path, overwrite: bool) -> None:
    """Claim the output folder (:func:`check_output`): an earlier run's models and dead runs'
    temporaries are removed, the folder made and marked."""
    check_output(output, overwrite)
    if output.is_dir():
        for child in output.iterdir():  # only what a run writes
            if child.is_dir() and (child.name in ("init", "sparse") or child.name.startswith("sparse-try")
                                   or re.fullmatch(r"scene\d+", child.name)):
                shutil.rmtree(child)
            elif child.is_file() and child.name in ("points.ply", "points.png", "scenes.png", PAIRS_NAME, FOCALS_NAME):
                child.unlink()
        files.remove_stale_temporaries(output)
    files.make_dirs(output, what="the output folder")
    files.write_text(output / MARKER_NAME, "written by colmap-hartley init; its outputs here may be replaced\n",
                     what="the output marker")


def prepare_database(db_path: Path, image_path: Path | None, *, lock_timeout: float) -> Path | None:
    """Check the database (or that it can be created from `image_path`) and back it up. Returns the
    backup, None for a database that does not exist yet.

    Before the first write and before COLMAP is handed the file: another program's lock is waited for
    (up to `lock_timeout` seconds, writing nothing) and a damaged file is refused untouched."""
    if image_path is not None:
        if not image_path.is_dir():
            raise InitError(f"image folder {image_path} does not exist")
        if not features.list_images(image_path):
            raise InitError(f"no images in {image_path} (looked for JPEG, PNG, TIFF ... files)")
    backup = None
    if db_path.exists():
        database.check_database(db_path, timeout=lock_timeout)
        waited = database.wait_for_write_access(db_path, lock_timeout)
        if waited > 0.5:
            logger.info("waited %.1f s for another program's lock on %s", waited, db_path)
        database.require_intact(db_path)
        backup = database.backup_database(db_path, check=False)
        logger.info("backup of the database: %s", backup)
    elif image_path is None:
        raise InitError(f"database {db_path} does not exist; pass --image_path to create it from images")
    elif not db_path.parent.is_dir():
        raise InitError(f"the folder of {db_path} does not exist")
    else:
        files.check_writable(db_path.parent, what="the database's folder")
    return backup

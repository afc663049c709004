"""The prepare stage: everything that can refuse a run is checked before the first write, then the
database is backed up and the output folder claimed."""

from __future__ import annotations

import logging
import re
import shutil
from pathlib import Path

from colmap_hartley import files
from colmap_hartley.colmap import database, features
from colmap_hartley.console import CONSOLE
from colmap_hartley.report import FOCALS_NAME, PAIRS_NAME, REPORT_NAME

logger = logging.getLogger("colmap_hartley.pipeline")
console = logging.getLogger(CONSOLE)

__all__ = ["MARKER_NAME", "InitError", "check_image_names", "check_output", "prepare_database", "prepare_output"]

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


def _check_images(image_path: Path) -> list[str]:
    """The image names under `image_path`; InitError when there is none COLMAP can take."""
    if not image_path.is_dir():
        raise InitError(f"image folder {image_path} does not exist")
    names = features.list_images(image_path)
    if not names:
        raise InitError(f"no images in {image_path} (looked for JPEG, PNG, TIFF ... files)")
    if not any(features.usable_name(n) for n in names):
        raise InitError(f"none of the {len(names)} image names in {image_path} is UTF-8 (as unzipping a Windows "
                        "ZIP leaves them); rename the files")
    return names


def _relocated(db_names: set[str], names: list[str]) -> tuple[str, str] | None:
    """(the database's name, ours) of an image under --image_path that the database holds under
    another name: ours with a folder in front (the database was made on a parent folder) or ours
    without its first folders (made on a subfolder). None when some name is the same in both (new
    images added to the folder the database was made on), or none is found under another name."""
    if db_names & set(names):
        return None
    tails = {}
    for n in sorted(db_names):  # every tail of a name after a '/'
        parts = n.split("/")
        for i in range(1, len(parts)):
            tails.setdefault("/".join(parts[i:]), n)
    for n in names:
        if n in tails:
            return tails[n], n
        parts = n.split("/")
        for i in range(1, len(parts)):
            if "/".join(parts[i:]) in db_names:
                return "/".join(parts[i:]), n
    return None


def check_image_names(db_path: Path, image_path: Path, names: list[str]) -> None:
    """Refuse an --image_path under which the database's images have other names than when it was
    made (COLMAP names them relative to its image_path): each would be imported a second time."""
    found = _relocated(set(database.image_cameras(db_path)), names)
    if found is None:
        return
    theirs, ours = found
    if len(theirs) > len(ours):  # made on a parent folder: theirs = folder/ours
        folders = Path(theirs.removesuffix(ours)).parts
        here = image_path.absolute()
        root = here.parents[len(folders) - 1] if here.parts[-len(folders):] == folders else None
    else:  # made on a subfolder: ours = folder/theirs
        root = image_path / ours.removesuffix(theirs)
    hint = f"pass --image_path {root}" if root is not None else \
        f"pass as --image_path the folder that holds {Path(theirs).parent}/"
    raise InitError(f"database {db_path} names the images relative to another folder (it holds {theirs!r}, "
                    f"here {ours!r}): each would be imported a second time; {hint}")


def prepare_database(db_path: Path, image_path: Path | None, *, lock_timeout: float) -> Path | None:
    """Check the database (or that it can be created from `image_path`) and back it up, or make its
    folder. Returns the backup, None for a database that does not exist yet.

    Before the first write and before COLMAP is handed the file: another program's lock is waited for
    (up to `lock_timeout` seconds, writing nothing), a damaged file is refused untouched, and so is an
    `image_path` under which the database's images have other names."""
    names = _check_images(image_path) if image_path is not None else None
    if db_path.exists():
        database.check_database(db_path, timeout=lock_timeout)
        waited = database.wait_for_write_access(db_path, lock_timeout)
        if waited > 0.5:
            console.info("waited %.1f s for another program's lock on %s", waited, db_path)
        database.require_intact(db_path)
        if names is not None:
            check_image_names(db_path, image_path, names)
        backup = database.backup_database(db_path, check=False)
        logger.info("backup of the database: %s", backup)
        return backup
    if image_path is None:
        raise InitError(f"database {db_path} does not exist; pass --image_path to create it from images")
    if db_path.parent.exists() and not db_path.parent.is_dir():
        raise InitError(f"the folder of {db_path} is a file")
    files.check_writable(db_path.parent, what="the database's folder")
    files.make_dirs(db_path.parent, what="the database's folder")  # every check passed
    return None

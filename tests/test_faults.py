"""Faults around the user's database and files (issue 12): a locked database, a damaged one, no room
for the backup or the model, a read-only output folder, file names with spaces and other letters, two
runs at once.

Each end-to-end case runs `colmap-hartley init` as a user does (a child process) on the demo scene and
checks what the user is promised: one `colmap-hartley: error:` line and no traceback, exit status 1,
the database's bytes unchanged (sha256), and the folder's listing unchanged (no backup, no output, no
-wal/-shm/-journal or temporary file). Before issue 12 every one of these failed (see the README's
"Reliability")."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from conftest import REPO, ctrl_c_default

from colmap_hartley import files
from colmap_hartley.colmap import database, matching, models
from colmap_hartley.options import load_options

pytestmark = pytest.mark.slow  # child processes on the demo scene: minutes in all

# The demo's six views under names as cameras, phones and people give them, in the same name order
# as view_00 ... view_05 (so that COLMAP gives them the same ids and the runs can be compared exactly).
FANCY = ["día 1/Bild Nr 0.png", "día 1/Bild Nr 1.png", "día 2/Ünïcødé  2.png", "sub dir/photo #3.png",
         "sub dir/photo #4 (copy).png", "写真/東京 5.png"]


def sha(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def listing(folder: Path) -> dict[str, int]:
    """Every file under `folder` (relative name -> size): what "no stray files" is checked against."""
    return {str(p.relative_to(folder)): p.stat().st_size for p in sorted(Path(folder).rglob("*")) if p.is_file()}


def copy_db(src: Path, dst: Path, journal: str = "wal") -> Path:
    """A consistent copy of a database, in WAL (COLMAP's) or rollback-journal ("delete") mode, alone."""
    s = sqlite3.connect(f"file:{src}?mode=ro&immutable=1", uri=True)
    d = sqlite3.connect(dst)
    s.backup(d)
    s.close()
    d.execute(f"PRAGMA journal_mode={journal}")
    d.close()
    for suffix in ("-wal", "-shm", "-journal"):
        Path(f"{dst}{suffix}").unlink(missing_ok=True)
    return dst


def _limit(fsize: int | None):
    def apply():
        if fsize is not None:
            import resource

            resource.setrlimit(resource.RLIMIT_FSIZE, (fsize, fsize))
    return apply


def cli(*args, fsize: int | None = None, quiet: bool = True, popen: bool = False, env: dict | None = None,
        timeout: float = 600):
    """`colmap-hartley init ARGS` in a child process, optionally with a file size limit (ulimit -f)."""
    cmd = [sys.executable, "-m", "colmap_hartley.cli", "init", *map(str, args), "--num_threads", "1",
           "--no_render", *(["--quiet"] if quiet else [])]
    kwargs = dict(text=True, env={**os.environ, "PYTHONPATH": str(REPO), **(env or {})}, preexec_fn=_limit(fsize),
                  cwd="/tmp")
    if popen:
        return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, **kwargs)
    return subprocess.run(cmd, capture_output=True, timeout=timeout, **kwargs)


def python(code: str, *, fsize: int | None = None, timeout: float = 300) -> subprocess.CompletedProcess:
    """`code` in a child Python with this checkout first on its path."""
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True,
                          timeout=timeout, preexec_fn=_limit(fsize), cwd="/tmp",
                          env={**os.environ, "PYTHONPATH": str(REPO)})


def one_line_error(stderr: str) -> str:
    """The single `colmap-hartley: error:` line; fails on a traceback or on several lines."""
    assert "Traceback" not in stderr, stderr[-3000:]
    lines = [ln for ln in stderr.splitlines() if ln.startswith("colmap-hartley:")]
    assert len(lines) == 1 and lines[0].startswith("colmap-hartley: error: "), stderr[-3000:]
    return lines[0]


def refused(r, db: Path, before: dict, digest: str, message: str) -> str:
    """The promise of every refusal: one line holding `message`, exit 1, the database's bytes and its
    folder as they were."""
    line = one_line_error(r.stderr)
    assert r.returncode == 1, r.stderr[-3000:]
    assert message in line, line
    assert sha(db) == digest, "the database's bytes changed"
    assert listing(db.parent) == before, f"files changed: {sorted(set(listing(db.parent)) ^ set(before))}"
    return line


@pytest.fixture(scope="session")
def plain_run(demo_scene, tmp_path_factory):
    """The demo's photos under plain names through `init` as users run it (progress bars on)."""
    d = tmp_path_factory.mktemp("plain")
    shutil.copytree(demo_scene.image_dir, d / "images")
    r = cli("--db", d / "database.db", "--image_path", d / "images", "--output", d / "out", quiet=False)
    assert r.returncode == 0, r.stderr[-3000:]
    return d


@pytest.fixture
def user_db(plain_run, tmp_path) -> Path:
    """A copy of the matched database alone in a folder (with the photos next to it), as a user has it."""
    shutil.copytree(plain_run / "images", tmp_path / "images")
    return copy_db(plain_run / "database.db", tmp_path / "database.db")


def holder(db: Path, statements: list[str], seconds: float = 120) -> subprocess.Popen:
    """Another program holding a lock, in another process (POSIX locks never conflict within one),
    for `seconds` or until `release`; then it rolls back and closes (removing its -wal/-shm)."""
    child = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import select, sqlite3, sys
        c = sqlite3.connect({str(db)!r}, isolation_level=None)
        for s in {statements!r}:
            c.execute(s).fetchall()
        print("held", flush=True)
        select.select([sys.stdin], [], [], {seconds})
        c.execute("ROLLBACK")
        c.close()
        """)], stdout=subprocess.PIPE, stdin=subprocess.PIPE, text=True)
    assert child.stdout.readline().strip() == "held"
    return child


def release(child: subprocess.Popen) -> None:
    child.stdin.close()
    child.wait(30)


HOLDS = {"writer": ["BEGIN IMMEDIATE"], "exclusive": ["BEGIN EXCLUSIVE"],
         "reader": ["BEGIN", "SELECT COUNT(*) FROM images"]}


# -------------------------------------------------------------------------------------------- locked


@pytest.mark.parametrize("journal, hold", [("wal", "exclusive"), ("delete", "reader")],
                         ids=["wal-exclusive", "rollback-journal-reader"])
def test_locked_database_is_refused_after_the_timeout_with_nothing_written(user_db, journal, hold):
    """COLMAP's GUI open on the database, or a second tool writing: before issue 12 a traceback from
    matching ("No registered database factory succeeded"), with the backup and the output written."""
    db = copy_db(user_db, user_db.with_name("locked.db"), journal)
    user_db.unlink()
    before, digest = listing(db.parent), sha(db)
    child = holder(db, HOLDS[hold])
    try:
        t0 = time.monotonic()
        r = cli("--db", db, "--image_path", db.parent / "images", "--output", db.parent / "out", "--lock_timeout", 1)
        elapsed = time.monotonic() - t0
    finally:
        release(child)
    line = refused(r, db, before, digest, f"database {db} is locked by another program (waited 1 s)")
    assert "--lock_timeout" in line and elapsed < 30


def test_a_lock_released_within_the_timeout_is_waited_for(user_db):
    child = holder(user_db, HOLDS["exclusive"], seconds=2.0)
    r = cli("--db", user_db, "--output", user_db.parent / "out", "--lock_timeout", 60)
    release(child)
    assert r.returncode == 0, r.stderr[-3000:]


@pytest.mark.parametrize("journal, hold", [("wal", "reader"), ("wal", "writer"), ("wal", "exclusive"),
                                           ("delete", "reader"), ("delete", "exclusive")])
def test_the_lock_probe_says_locked_exactly_when_colmap_cannot_open(user_db, journal, hold):
    db = copy_db(user_db, user_db.with_name(f"{journal}.db"), journal)
    child = holder(db, HOLDS[hold])
    try:
        try:
            database.wait_for_write_access(db, 0.3)
            probe_locked = False
        except database.DatabaseLocked:
            probe_locked = True
        try:
            pycolmap.Database.open(str(db)).close()
            colmap_locked = False
        except RuntimeError as exc:
            assert "No registered database factory succeeded" in str(exc)
            colmap_locked = True
    finally:
        release(child)
    assert probe_locked == colmap_locked == (hold != "reader" or journal == "delete")


def test_a_colmap_call_that_meets_a_short_lock_is_retried(user_db):
    child = holder(user_db, HOLDS["writer"], seconds=1.0)
    t0 = time.monotonic()
    n = database.call_colmap(lambda: pycolmap.Database.open(str(user_db)).num_images(), user_db, timeout=30)
    assert n == 6 and 0.5 < time.monotonic() - t0 < 20
    release(child)
    child = holder(user_db, HOLDS["writer"])
    try:
        with pytest.raises(database.DatabaseLocked, match=r"locked by another program \(waited 0.5 s\)"):
            database.call_colmap(lambda: pycolmap.Database.open(str(user_db)).close(), user_db, timeout=0.5)
    finally:
        release(child)


def test_a_second_run_waits_for_the_first_ones_colmap_stages(user_db):
    child = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import time
        from colmap_hartley.colmap import database
        with database.exclusive_use({str(user_db)!r}, 10):
            print("held", flush=True)
            time.sleep(1.5)
        """)], stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert child.stdout.readline().strip() == "held"
    with pytest.raises(database.DatabaseLocked, match="in use by another colmap-hartley run"):
        with database.exclusive_use(user_db, 0.3):
            pass
    with database.exclusive_use(user_db, 30) as waited:
        assert 0.3 < waited < 20
        pycolmap.Database.open(str(user_db)).close()  # flock and SQLite's locks do not meet
    child.wait(30)


# ------------------------------------------------------------------------------------------- damaged


def damage_bytes(db: Path, offset: int, data: bytes) -> None:
    with open(db, "r+b") as fh:
        fh.seek(offset)
        fh.write(data)


def damage_sql(db: Path, sql: str) -> None:
    conn = sqlite3.connect(db)
    conn.execute(sql)
    conn.commit()
    conn.close()


def random_4k_in_the_middle(db: Path) -> None:
    damage_bytes(db, db.stat().st_size // 2 + 1000, np.random.default_rng(1).bytes(4096))


DAMAGE = {
    "random 4 kB in the middle": random_4k_in_the_middle,
    "4 kB inverted": lambda db: damage_bytes(
        db, db.stat().st_size // 3 + 7, bytes(b ^ 0xFF for b in db.read_bytes()[db.stat().st_size // 3 + 7:][:4096])),
    "a page of zeros": lambda db: damage_bytes(db, (db.stat().st_size // 8192) * 4096, bytes(4096)),
    "keypoints blob cut short": lambda db: damage_sql(
        db, "UPDATE keypoints SET data = substr(data, 1, length(data) - 24) WHERE image_id = 3"),
    "keypoints zeroed": lambda db: damage_sql(
        db, "UPDATE keypoints SET data = zeroblob(length(data)) WHERE image_id = 2"),
    "matches zeroed": lambda db: damage_sql(
        db, "UPDATE matches SET data = zeroblob(length(data)) WHERE pair_id = "
            "(SELECT MIN(pair_id) FROM matches WHERE rows > 10)"),
    "descriptors and keypoints disagree": lambda db: damage_sql(
        db, "UPDATE descriptors SET rows = rows - 1, data = substr(data, 1, length(data) - 128) WHERE image_id = 1"),
}


def test_damaged_database_is_refused_untouched(user_db):
    """4 kB of random bytes in the middle of a valid database (a bad disk, a half-finished copy): before
    issue 12 the run went on (exit 0), and the backup was made of the damaged file."""
    random_4k_in_the_middle(user_db)
    before, digest = listing(user_db.parent), sha(user_db)
    r = cli("--db", user_db, "--image_path", user_db.parent / "images", "--output", user_db.parent / "out")
    line = refused(r, user_db, before, digest, f"database {user_db} is damaged (")
    assert "To recover:" in line and "--image_path IMAGES" in line and ".recover" in line


@pytest.mark.parametrize("kind", list(DAMAGE))
def test_damage_is_detected_without_touching_the_file(plain_run, tmp_path, kind):
    db = copy_db(plain_run / "database.db", tmp_path / "db.db", "delete")
    assert database.check_integrity(db) == []
    DAMAGE[kind](db)
    before, digest = listing(tmp_path), sha(db)
    with pytest.raises(database.DatabaseDamaged) as err:
        database.require_intact(db)
    assert str(err.value).startswith(f"database {db} is damaged (") and "\n" not in str(err.value)
    assert listing(tmp_path) == before and sha(db) == digest


def test_the_damage_message_names_the_backup(user_db):
    backup = database.backup_database(user_db)
    random_4k_in_the_middle(user_db)
    with pytest.raises(database.DatabaseDamaged, match=rf"restore the backup .*\(cp '{backup}' '{user_db}'\)"):
        database.require_intact(user_db)
    assert database.check_integrity(backup) == []


def test_sound_databases_pass_the_checks(plain_run, tmp_path):
    """No false alarm on every database at hand: the demo's, and the cached real sets where present."""
    cached = sorted(Path("/work/cache").glob("*/database.db")) if Path("/work/cache").is_dir() else []
    for k, src in enumerate([plain_run / "database.db", *cached]):
        db = copy_db(src, tmp_path / f"{k}.db")
        assert database.check_integrity(db) == [], src


# ------------------------------------------------------------------------------------------- writes


def test_no_space_for_the_backup(user_db):
    """A file size limit of 64 kB: before issue 12 a traceback from backup_database (disk I/O error)
    and a DB.hartley-backup.tmp-*-journal left behind."""
    before, digest = listing(user_db.parent), sha(user_db)
    r = cli("--db", user_db, "--image_path", user_db.parent / "images", "--output", user_db.parent / "out",
            fsize=64 * 1024)
    refused(r, user_db, before, digest, f"could not write the backup {user_db}.hartley-backup: ")


def test_a_backup_failing_while_it_copies_leaves_nothing(user_db):
    """Past the check for room (only a courtesy), the copy itself fails: still nothing left behind."""
    before, digest = listing(user_db.parent), sha(user_db)
    r = python(f"""
        from colmap_hartley import files
        from colmap_hartley.colmap import database
        files.check_room = lambda *a, **k: None
        try:
            database.backup_database({str(user_db)!r})
            print("no error")
        except database.DatabaseWriteFailed as e:
            print(e)""", fsize=64 * 1024)
    assert r.stdout.startswith(f"could not write the backup {user_db}.hartley-backup: disk I/O error"), \
        r.stdout + r.stderr
    assert "the database was not changed" in r.stdout
    assert listing(user_db.parent) == before and sha(user_db) == digest


@contextlib.contextmanager
def read_only(folder: Path):
    """`folder` made read-only: by its mode, or, for root (whom modes do not stop), by a read-only
    bind mount; skips where neither is possible."""
    folder.mkdir(parents=True, exist_ok=True)
    if os.geteuid() != 0:
        folder.chmod(0o555)
        try:
            yield folder
        finally:
            folder.chmod(0o755)
        return
    ok = subprocess.run(["mount", "--bind", str(folder), str(folder)], capture_output=True).returncode == 0 and \
        subprocess.run(["mount", "-o", "remount,ro,bind", str(folder)], capture_output=True).returncode == 0
    if not ok:
        subprocess.run(["umount", str(folder)], capture_output=True)
        pytest.skip("root, and no read-only bind mount possible here")
    try:
        yield folder
    finally:
        subprocess.run(["umount", str(folder)], capture_output=True)


def test_read_only_output_folder_is_refused_before_anything_is_written(user_db, tmp_path):
    before, digest = listing(user_db.parent), sha(user_db)
    with read_only(tmp_path / "readonly") as folder:
        out = folder / "out"
        r = cli("--db", user_db, "--output", out)
        assert not out.exists()
    refused(r, user_db, before, digest, f"cannot write the output folder {out}: ")


def test_no_space_for_the_model(user_db):
    """The backup exists (a later run); files cannot grow beyond 64 kB: the two-view model fails. Before
    issue 12 COLMAP cut the files off silently and reading them back raised an IndexError."""
    shutil.copy(user_db, f"{user_db}.hartley-backup")
    out = user_db.parent / "out"
    r = cli("--db", user_db, "--output", out, fsize=64 * 1024)
    line = one_line_error(r.stderr)
    assert r.returncode == 1
    assert line.startswith(f"colmap-hartley: error: could not write the model {out / 'init'}: "), line
    assert list(listing(out)) == [".colmap-hartley"]  # nothing partial, no temporaries
    assert database.check_integrity(user_db) == []


def test_model_writes_are_checked_and_whole_or_absent(tmp_path):
    """pycolmap's Reconstruction.write cuts files off silently on a full disk; ours says so, keeps nothing."""
    out = tmp_path / "out"
    out.mkdir()
    r = python(f"""
        import pycolmap
        from pathlib import Path
        from colmap_hartley import files
        from colmap_hartley.colmap import models
        pycolmap.set_random_seed(0)
        rec = pycolmap.synthesize_dataset(pycolmap.SyntheticDatasetOptions(num_rigs=4, num_points3D=3000))
        plain = Path({str(out)!r}) / "plain"
        plain.mkdir()
        rec.write(str(plain))  # no error, files cut off
        print(sorted(f.stat().st_size for f in plain.iterdir())[-1])
        for early in (True, False):
            if not early:
                files.check_room = lambda *a, **k: None
            try:
                models.write_reconstruction(rec, Path({str(out)!r}) / "sparse" / "0")
            except files.WriteFailed as e:
                print(e)""", fsize=64 * 1024)
    largest, early, late = r.stdout.splitlines()[-3:]
    assert largest == "65536", r.stdout + r.stderr  # what pycolmap leaves
    target = out / "sparse" / "0"
    assert early.startswith(f"could not write the model {target}: a file of "), early
    assert late.startswith(f"could not write the model {target}: COLMAP wrote incomplete files ("), late
    assert "65536 of " in late and "file size limit (65536 bytes)" in late
    assert sorted(listing(out)) == sorted(f"plain/{n}" for n in models.model_file_sizes(pycolmap.Reconstruction()))


def test_model_file_sizes_are_exact(tmp_path):
    pycolmap.set_random_seed(0)
    for k, names in enumerate([None, FANCY[:4]]):
        rec = pycolmap.synthesize_dataset(pycolmap.SyntheticDatasetOptions(
            num_rigs=2, num_cameras_per_rig=2, num_frames_per_rig=2, num_points3D=300))
        for image, name in zip(sorted(rec.images.values(), key=lambda im: im.image_id), names or []):
            image.name = name
        path = models.write_reconstruction(rec, tmp_path / str(k))
        sizes = models.model_file_sizes(rec)
        assert sizes == {n: (path / n).stat().st_size for n in sizes}
        assert sorted(im.name for im in pycolmap.Reconstruction(str(path)).images.values()) == \
            sorted(im.name for im in rec.images.values())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["0", "1"]  # no temporaries


def test_files_are_written_whole_or_not_at_all(tmp_path):
    (tmp_path / "old.json").write_text("old")
    r = python(f"""
        from pathlib import Path
        from colmap_hartley import files
        for name in ("old.json", "new.ply"):
            try:
                files.write_bytes(Path({str(tmp_path)!r}) / name, b"x" * 200_000, what="the file")
            except files.WriteFailed as e:
                print(e)""", fsize=64 * 1024)
    assert r.stdout.splitlines() == [
        f"could not write the file {tmp_path / 'old.json'}: file size limit reached (ulimit -f: 65536 bytes)",
        f"could not write the file {tmp_path / 'new.ply'}: file size limit reached (ulimit -f: 65536 bytes)"], r.stderr
    assert listing(tmp_path) == {"old.json": 3}


def test_a_new_database_that_cannot_be_written_leaves_nothing(tmp_path):
    r = python(f"""
        from colmap_hartley.colmap import database
        try:
            database.create_database({str(tmp_path / 'new.db')!r})
            print("created")
        except database.DatabaseWriteFailed as e:
            print(e)""", fsize=8 * 1024)
    assert r.stdout.startswith(f"could not create database {tmp_path / 'new.db'}: COLMAP could not write it"), \
        r.stdout + r.stderr
    assert listing(tmp_path) == {}


def test_temporaries_of_dead_runs_are_removed(tmp_path):
    dead = int(subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                              text=True).stdout)
    (tmp_path / f".points.ply.tmp-{dead}-abcdef").write_text("partial")
    (tmp_path / f".0.tmp-{dead}-abcdef").mkdir()
    (tmp_path / f".db.db.hartley-backup.tmp-{dead}-abcdef-journal").write_text("j")
    (tmp_path / f".mine.tmp-{os.getpid()}-abcdef").write_text("this process's")
    (tmp_path / f"notes.tmp-{dead}-abcdef").write_text("the user's")
    removed = files.remove_stale_temporaries(tmp_path)
    assert len(removed) == 3
    assert sorted(listing(tmp_path)) == [f".mine.tmp-{os.getpid()}-abcdef", f"notes.tmp-{dead}-abcdef"]


def test_reading_a_database_leaves_no_files_beside_it(user_db):
    """A `mode=ro` reader of a WAL database leaves -wal and -shm behind (the readers did before issue 12)."""
    before, digest = listing(user_db.parent), sha(user_db)
    database.check_database(user_db, timeout=10.0)
    database.read_snapshot(user_db, min_matches=30)
    assert database.check_integrity(user_db) == []
    assert listing(user_db.parent) == before and sha(user_db) == digest


def _tmpfs(path: Path, size_kb: int) -> bool:
    path.mkdir(parents=True, exist_ok=True)
    return os.geteuid() == 0 and subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size_kb}k", "tmpfs", str(path)], capture_output=True).returncode == 0


def test_disk_full_while_writing_the_database(user_db, tmp_path):
    """A real full disk (a small tmpfs; root only) under the calibration's one transaction: rolled back."""
    disk = tmp_path / "disk"
    if not _tmpfs(disk, 2 * user_db.stat().st_size // 1024 + 256):
        pytest.skip("needs root to mount a tmpfs")
    try:
        db = copy_db(user_db, disk / "database.db")
        shutil.copy(db, f"{db}.hartley-backup")
        conn = sqlite3.connect(db)  # COLMAP's guesses again, so that the focal lengths are written
        for cam_id, w, h, params in conn.execute("SELECT camera_id, width, height, params FROM cameras").fetchall():
            p = np.frombuffer(params, "<f8").copy()
            p[0] = 1.2 * max(w, h)
            conn.execute("UPDATE cameras SET params = ? WHERE camera_id = ?", (p.tobytes(), cam_id))
        conn.commit()
        conn.close()
        free = shutil.disk_usage(disk).free
        (disk / "filler").write_bytes(bytes(max(0, free - 36 * 1024)))  # room for the -shm only
        before, digest = listing(disk), sha(db)
        r = cli("--db", db, "--output", tmp_path / "out")
        refused(r, db, before, digest, f"could not write database {db}: ")
    finally:
        subprocess.run(["umount", str(disk)], capture_output=True)


# -------------------------------------------------------------------------------------------- names


def test_names_with_spaces_letters_and_subfolders_give_the_same_model(plain_run, tmp_path):
    """Before issue 12 every pair failed ("Image día does not exist": COLMAP splits text pair lists on
    spaces) and init ended with "no verified image pairs". Progress bars on, as users run it, and a
    terminal that can only show ASCII (the summary prints the names)."""
    photos = tmp_path / "mis fotos ñ"
    for k, name in enumerate(FANCY):
        (photos / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(plain_run / "images" / f"view_{k:02d}.png", photos / name)
    db, out = tmp_path / "base de datos ü.db", tmp_path / "salida ç"
    r = cli("--db", db, "--image_path", photos, "--output", out, quiet=False, env={"PYTHONIOENCODING": "ascii"})
    assert r.returncode == 0, r.stderr[-3000:]
    fancy = json.loads((out / "report.json").read_text(encoding="utf-8"))
    plain = json.loads((plain_run / "out" / "report.json").read_text(encoding="utf-8"))
    renamed = {f"view_{k:02d}.png": name for k, name in enumerate(FANCY)}
    assert sorted(fancy["images"]) == sorted(FANCY)
    for key in ("registered_images", "points3D", "mean_reprojection_error"):
        assert fancy[key] == plain[key], key
    for name, image in plain["images"].items():
        for key in ("focal_init", "focal_final", "focal_status"):
            assert fancy["images"][renamed[name]][key] == image[key], (name, key)
    assert sha(out / "points.ply") == sha(plain_run / "out" / "points.ply")  # the same points, in the same order
    assert "día 1/Bild Nr 0.png" in (out / "report.json").read_text(encoding="utf-8")  # readable, not \u escapes
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert sorted(im.name for im in rec.images.values()) == sorted(FANCY)


# ----------------------------------------------------------------------------------- two runs at once


def _two_at_once(root: Path, db: Path, *extra) -> None:
    procs = []
    for k in range(2):
        procs.append(cli("--db", db, *extra, "--output", root / f"out{k}", "--lock_timeout", 600, popen=True))
        time.sleep(0.5)
    for p in procs:
        _, err = p.communicate(timeout=600)
        assert p.returncode == 0, err[-3000:]
    assert database.check_integrity(db) == []
    assert len(database.read_images(db)) == 6
    top = {name.split("/")[0] for name in listing(root)}
    # A backup exists when the database did when one of them started; nothing else is left beside it.
    assert top - {f"{db.name}.hartley-backup"} == {db.name, "images", "out0", "out1"}, top


def test_two_runs_at_once_from_images(demo_scene, tmp_path):
    """Before issue 12 the second run aborted (SIGABRT: their COLMAP writes collided)."""
    shutil.copytree(demo_scene.image_dir, tmp_path / "images")
    _two_at_once(tmp_path, tmp_path / "database.db", "--image_path", tmp_path / "images")


def test_two_runs_at_once_on_a_matched_database(user_db):
    _two_at_once(user_db.parent, user_db)


# --------------------------------------------------------------------------------- matching progress


@pytest.fixture
def unmatched(plain_run, tmp_path) -> Path:
    db = copy_db(plain_run / "database.db", tmp_path / "db.db")
    damage_sql(db, "DELETE FROM matches")
    damage_sql(db, "DELETE FROM two_view_geometries")
    return db


def test_matching_reports_progress_from_one_colmap_call(unmatched):
    seen = []
    options = load_options().matching
    matching.match(unmatched, options, num_threads=1, seed=0, lock_timeout=30.0,
                   on_progress=lambda n, total: seen.append((n, total)))
    counts = [n for n, _ in seen]
    assert counts == sorted(counts) and counts[-1] == 15 and {t for _, t in seen} == {15}
    assert len(set(counts)) >= 2  # the count moved while COLMAP worked
    assert sorted(listing(unmatched.parent)) == ["db.db"]


def test_ctrl_c_stops_matching_and_the_database_stays_sound(unmatched):
    """The child is interrupted while COLMAP matches: its first progress report waits for the signal."""
    child = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import sys, time
        from colmap_hartley.colmap import matching
        from colmap_hartley.options import load_options

        calls = []

        def wait_for_the_signal(n, total):
            calls.append(n)
            if len(calls) == 1:  # the first report only: the stage's last one follows the interrupt
                print("progress", flush=True)
                time.sleep(120)

        try:
            matching.match({str(unmatched)!r}, load_options().matching, num_threads=1, seed=0,
                           on_progress=wait_for_the_signal, lock_timeout=30.0)
            print("finished")
        except KeyboardInterrupt:
            print("interrupted")
            sys.exit(130)
        """)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(REPO)},
        preexec_fn=ctrl_c_default)
    assert child.stdout.readline().strip() == "progress"
    t0 = time.monotonic()
    child.send_signal(signal.SIGINT)
    out, err = child.communicate(timeout=60)
    assert child.returncode == 130 and out.strip() == "interrupted", err[-2000:]
    assert time.monotonic() - t0 < 10
    assert database.check_integrity(unmatched) == []

"""The COLMAP database boundary: checks, locks, integrity, backup, readers and the one writer.

Everything here is keyed by IMAGE NAME: COLMAP's image ids depend on the order in which a
multi-threaded extractor finished, so they differ from run to run.

Why raw ``sqlite3`` and not ``pycolmap.Database`` (verified against pycolmap 4.2.1):

* ``pycolmap.Database.open(path)`` creates the file if it is missing, creates every missing table
  and migrates older schemas in place (it rewrites ``PRAGMA user_version``). Opening a file only
  to *look* at it would therefore modify it, so checks and reads use a read-only sqlite3 URI.
* ``pycolmap.DatabaseTransaction`` has no rollback: the writer uses its own transaction (`write`).
* COLMAP opens databases with ``journal_mode=WAL`` and ``synchronous=OFF``. In WAL mode recent
  commits may live in ``<db>-wal`` only, so copying the ``.db`` file alone can lose data: backups
  use the sqlite3 online-backup API, which reads through the WAL.
* A ``pycolmap.Database`` that another part of the process keeps open is just another sqlite
  connection: our write waits up to ``timeout`` seconds for its locks and otherwise fails cleanly.

Faults of the user's file (issue 12; measured with pycolmap 4.2.1, see the README's "Reliability"):

* COLMAP sets no busy timeout and every ``pycolmap.Database.open`` writes (``PRAGMA user_version``),
  so a database another program holds makes every pycolmap call fail at once ("No registered
  database factory succeeded"). :func:`wait_for_write_access` waits a bounded time for the lock
  COLMAP will need, writing nothing; :func:`call_colmap` retries a pycolmap call whose open met a
  lock; :func:`exclusive_use` keeps a second colmap-hartley run out of COLMAP's writing threads (a
  lock met there aborts the process, uncatchably).
* :func:`require_intact` runs SQLite's ``quick_check`` and checks the blobs SQLite cannot (sizes
  against rows x cols, indices, runs of zeros): a damaged file is refused before anything touches it.
* Reading connections are ``mode=rw`` with ``PRAGMA query_only``, not ``mode=ro``: a read-only
  connection to a WAL database creates ``-wal``/``-shm`` files it cannot remove and leaves them behind.
* pycolmap links its own SQLite: its connections and this process's ``sqlite3`` cannot see each other's
  locks, so the two are only ever used one after the other on a database, never at the same time.

The modules: `errors`, `connection` (the database's files), `records` (what is read, and COLMAP's
conventions), `schema` (check, create), `integrity`, `backup` (and upgrade), `locks` (waiting, exclusive
use, COLMAP's calls), `read`, `write`. Their public names are the package's.
"""

from colmap_hartley.colmap.database.backup import backup_database, upgrade_database
from colmap_hartley.colmap.database.connection import BACKUP_SUFFIX
from colmap_hartley.colmap.database.errors import DatabaseDamaged, DatabaseError, DatabaseLocked, DatabaseWriteFailed
from colmap_hartley.colmap.database.integrity import check_integrity, require_intact
from colmap_hartley.colmap.database.locks import call_colmap, exclusive_use, wait_for_write_access
from colmap_hartley.colmap.database.read import (
    image_cameras,
    names_with_features,
    read_images,
    read_keypoints,
    read_pair_graph,
    read_snapshot,
    read_verified_pairs,
)
from colmap_hartley.colmap.database.records import (
    ImageRecord,
    PairMatches,
    Snapshot,
    TwoViewConfig,
    focal_length,
    image_pair_to_pair_id,
    pair_id_to_image_pair,
    principal_point,
)
from colmap_hartley.colmap.database.schema import REQUIRED_SCHEMA, check_database, create_database
from colmap_hartley.colmap.database.write import (
    WriteOptions,
    share_camera,
    split_camera,
    write_calibration,
    write_focal_lengths,
)

__all__ = [
    "BACKUP_SUFFIX",
    "REQUIRED_SCHEMA",
    "DatabaseDamaged",
    "DatabaseError",
    "DatabaseLocked",
    "DatabaseWriteFailed",
    "ImageRecord",
    "PairMatches",
    "Snapshot",
    "TwoViewConfig",
    "WriteOptions",
    "backup_database",
    "call_colmap",
    "check_database",
    "check_integrity",
    "create_database",
    "exclusive_use",
    "focal_length",
    "image_cameras",
    "image_pair_to_pair_id",
    "names_with_features",
    "pair_id_to_image_pair",
    "principal_point",
    "read_images",
    "read_keypoints",
    "read_pair_graph",
    "read_snapshot",
    "read_verified_pairs",
    "require_intact",
    "share_camera",
    "split_camera",
    "upgrade_database",
    "wait_for_write_access",
    "write_calibration",
    "write_focal_lengths",
]

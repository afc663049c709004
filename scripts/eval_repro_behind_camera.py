#!/usr/bin/env python
"""Reproducer: pipeline.init on a 2-image set returns a two-view model with points BEHIND a camera.

    .venv/bin/python scripts/eval_repro_behind_camera.py [--set /work/shared/datasets/lund] [--pair 04.jpg 05.jpg]

Found by scripts/evaluate.py on lund's adjacent pairs 04/05 and 17/18: for two images the pipeline
returns its own two-view model without COLMAP's filtering, and after the two-view bundle adjustment
a point can sit behind a camera; COLMAP then reports its error as sqrt(DBL_MAX) ~ 1.3e154, and the
model's mean reprojection error (report.json) becomes ~6e151.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import pycolmap  # noqa: E402

from colmap_hartley import pipeline  # noqa: E402
from colmap_hartley.colmap import features, matching
from colmap_hartley.options import load_options  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--set", type=Path, default=Path("/work/shared/datasets/lund"))
    ap.add_argument("--pair", nargs=2, default=["04.jpg", "05.jpg"])
    args = ap.parse_args()
    pycolmap.logging.minloglevel = 2
    work = Path(tempfile.mkdtemp(prefix="repro_behind_"))
    try:
        opts = load_options(overrides={"export": {"render": False}})
        db = work / "db.db"
        features.extract(db, args.set / "images", opts.features, num_threads=opts.num_threads,
                         image_names=args.pair, lock_timeout=opts.lock_timeout)
        matching.match(db, opts.matching, num_threads=opts.num_threads, seed=opts.seed, lock_timeout=opts.lock_timeout)
        report = pipeline.init(db, output=work / "out", options=opts, progress=False)
        rec = pycolmap.Reconstruction(str(work / "out" / "sparse" / "0"))
        behind = []
        for pid, p in rec.points3D.items():
            for el in p.track.elements:
                im = rec.images[el.image_id]
                if (im.cam_from_world() * p.xyz)[2] <= 0:
                    behind.append((pid, im.name, p.error))
        errs = np.array([p.error for p in rec.points3D.values()])
        print(f"report mean_reprojection_error: {report.mean_reprojection_error:.3g}")
        print(f"{len(errs)} points, {int((errs > 1e6).sum())} with error > 1e6 px; "
              f"{len(behind)} observation(s) behind the camera: {behind[:5]}")
        print("BUG REPRODUCED" if behind else "not reproduced (points all in front)")
        return 1 if behind else 0
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())

"""The whole `init` on one rendered collection, scored against its truth (image level).

The collection's views are the match level's (`collection.draw_views`, same seed, same cameras), rendered
as photos (`render.photograph`: the scene's textures through each lens, cut, resized and saved as JPEG of
a drawn quality) into a temporary folder; `pipeline.init` runs from the folder (SIFT extraction to model
selection) with the default options, and every image's claims before and after mapping are compared with
the truth.
"""

from __future__ import annotations

import dataclasses
import math
import shutil
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from collection import Spec, draw_spec, draw_views
from render import photograph, textured

from colmap_hartley import pipeline
from colmap_hartley.options import load_options

IMAGE_SIZES = ((640, 480), (800, 600), (960, 640), (1024, 768))
MAX_VIEWS = 16


def image_spec(seed: int, stratum: str | None = None) -> Spec:
    """The match level's spec, at sizes and numbers of views that render in seconds."""
    spec = draw_spec(seed, stratum)
    rng = np.random.default_rng([seed, 5])
    size = IMAGE_SIZES[rng.integers(len(IMAGE_SIZES))]
    return dataclasses.replace(spec, size=(int(size[0]), int(size[1])), num_views=min(spec.num_views, MAX_VIEWS))


def render_collection(spec: Spec, folder: Path) -> dict:
    """The photos of `spec` in `folder`; their truth by name."""
    rig, views = draw_views(spec)
    rng = np.random.default_rng([spec.seed, 6])
    faces = textured(rng, rig.surfaces)
    folder.mkdir(parents=True, exist_ok=True)
    truth = {}
    quality = {v.name: int(rng.integers(60, 96)) for v in views}
    for v in views:
        image, photo = photograph(faces, v.R, v.t, v.frame, v.focal, v.pp_full, v.k1, v.crop, v.resize)
        cv2.imwrite(str(folder / v.name), cv2.cvtColor(image, cv2.COLOR_RGB2BGR),
                    [cv2.IMWRITE_JPEG_QUALITY, quality[v.name]])
        t = v.truth()
        truth[v.name] = {"true_focal": photo.focal, "true_pp": list(photo.pp), "true_k1": v.k1,
                         "width": photo.width, "height": photo.height, "camera": t.camera, "cropped": t.cropped,
                         "resized": t.resized, "jpeg_quality": quality[v.name]}
    return truth


def _fin(v):
    return None if v is None or not (isinstance(v, (int, float)) and math.isfinite(v)) else float(v)


def _final_parts(summary) -> dict:
    """What the sigma after mapping is made of, and the principal-point decision's two fits' focal lengths."""
    out = {}
    fs = getattr(summary, "final_sigma", None)
    if fs is not None:
        out.update(final_sigma_marginal=_fin(fs.focal_marginal), final_sigma_conditional=_fin(fs.focal_conditional),
                   final_noise_px=_fin(fs.noise_px), final_sigma_model=_fin(fs.focal_model))
    v = getattr(summary, "pp_decision", None)
    if v is not None:
        out.update(focal_pp_centre=_fin(v.focal_centre), focal_pp_free=_fin(v.focal_free), pp_determined=v.determined,
                   pp_material=v.material, pp_free_sigma_px=[_fin(x) for x in v.sigma_px], pp_free_estimate=v.pp_free)
    return out


def score_collection(seed: int, stratum: str | None = None, spec: Spec | None = None) -> dict:
    """One bench row: the spec, per image the truth and what `init` claimed before and after mapping."""
    from colmap_hartley.colmap.mapping import set_colmap_verbosity

    set_colmap_verbosity(False)
    spec = spec or image_spec(seed, stratum)
    root = Path(tempfile.mkdtemp(prefix=f"bench-{seed}-"))
    t0 = time.perf_counter()
    try:
        truth = render_collection(spec, root / "images")
        t1 = time.perf_counter()
        options = load_options(None, {"export": {"render": False}})
        try:
            result = pipeline.init(root / "database.db", image_path=root / "images", output=root / "out",
                                   options=options, progress=False)
            report, error = result.to_json(), None
        except Exception as exc:  # a refusal or a crash is a finding of the bench, kept with its row
            result, report, error = None, {"images": {}}, f"{type(exc).__name__}: {exc}"
        images = {}
        for name, t in truth.items():
            im = report.get("images", {}).get(name) or {}
            row = dict(t)
            for key in ("focal_init", "focal_sigma", "focal_final", "focal_final_sigma", "focal_final_status",
                        "pp_final", "pp_freed", "k1_init", "k1_final", "registered", "camera_id"):
                row[key] = im.get(key)
            row["status"] = im.get("focal_status_code", im.get("focal_status"))
            row["focal"] = _fin(row.pop("focal_init"))
            row["sigma"] = _fin(row.pop("focal_sigma"))
            row.update(_final_parts(getattr(result, "images", {}).get(name)))
            images[name] = row
        return {"seed": seed, "level": "images", "spec": dataclasses.asdict(spec), "images": images, "error": error,
                "registered": report.get("registered_images"), "seconds": {"render": round(t1 - t0, 2),
                                                                          "init": round(time.perf_counter() - t1, 2)}}
    finally:
        shutil.rmtree(root, ignore_errors=True)

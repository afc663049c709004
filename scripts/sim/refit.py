"""The focal fit and its decisions rerun on cached bench inputs, in seconds: for trying a rule on hundreds
of collections without recomputing their pairs and lenses.

    BENCH_CACHE=bench/cache .venv/bin/python scripts/simulate.py run ...   # fills the cache
    .venv/bin/python scripts/sim/refit.py bench/cache [--set calibration.max_pair_sigma=0.2 ...]
"""

from __future__ import annotations

import argparse
import math
import pickle
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parents[1]))

from bench_report import PCT, claim_table, markdown, status_table  # noqa: E402

from colmap_hartley.calibrate import stage as calibrate_stage  # noqa: E402
from colmap_hartley.options import load_options  # noqa: E402


def load(cache: Path, limit: int | None = None) -> list[dict]:
    files = sorted(cache.glob("*.pkl"), key=lambda p: int(p.stem))[:limit]
    out = []
    for p in files:
        with open(p, "rb") as fh:
            out.append(pickle.load(fh))
    return out


def refit_row(case: dict, options) -> dict:
    """A bench row (images only) from the cached fit inputs, fitted again with `options`."""
    pairs, images, kw = case["call"]
    calib = calibrate_stage.focal_lengths_from_pairs(pairs, images, options.calibration, **kw)
    rows = {}
    for name, t in case["truth"].items():
        f = calib.images.get(name)
        rows[name] = {"true_focal": t.focal, "focal": None if f is None else f.focal,
                      "sigma": None if f is None or not math.isfinite(f.sigma) else f.sigma,
                      "status": None if f is None else f.status.value, "cropped": t.cropped, "resized": t.resized}
    return {"seed": case["spec"].seed, "spec": {"stratum": case["spec"].stratum}, "images": rows}


def _value(text: str):
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(text, text)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("cache")
    p.add_argument("--set", nargs="*", default=[], help="option overrides, table.key=value")
    p.add_argument("--limit", type=int)
    p.add_argument("--all_tables", action="store_true", help="also the statuses and every value against its sigma")
    args = p.parse_args()
    over: dict = {}
    for item in args.set:
        key, value = item.split("=", 1)
        table, name = key.split(".")
        over.setdefault(table, {})[name] = _value(value)
    options = load_options(None, over)
    rows = [refit_row(c, options) for c in load(Path(args.cache), args.limit)]
    print("ok claims\n\n" + markdown(claim_table(rows), PCT))
    if args.all_tables:
        print("statuses\n\n" + markdown(status_table(rows), PCT))
        print("every value, ok or weak\n\n" + markdown(claim_table(rows, status=None), PCT))
    e = [abs(math.log(im["focal"] / im["true_focal"])) for r in rows for im in r["images"].values()
         if im["status"] == "ok"]
    print(f"{len(rows)} collections, {len(e)} ok claims, {np.mean(np.array(e) > math.log(1.1)):.2%} over 10 %")


if __name__ == "__main__":
    main()

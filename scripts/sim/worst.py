"""The worst claims of bench results: which images are off beyond 2 sigma, and what they had in common.

    .venv/bin/python scripts/sim/worst.py bench/matches.jsonl [--status ok] [--top 30]
"""

from __future__ import annotations

import argparse
import json
import math
from collections import Counter


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("results", nargs="+")
    p.add_argument("--status", default="ok")
    p.add_argument("--top", type=int, default=30)
    args = p.parse_args()
    rows = [json.loads(line) for f in args.results for line in open(f) if line.strip()]
    bad, total = [], 0
    for r in rows:
        s = r["spec"]
        for n, im in r["images"].items():
            if im.get("status") != args.status or im.get("focal") is None or not im.get("sigma"):
                continue
            total += 1
            e = math.log(im["focal"] / im["true_focal"])
            if abs(e) > 2 * im["sigma"]:
                bad.append((abs(e) / im["sigma"], e, r["seed"], n, s, im))
    bad.sort(key=lambda b: -abs(b[1]))
    print(f"{len(bad)} of {total} '{args.status}' claims beyond 2 sigma")
    for z, e, seed, n, s, im in bad[:args.top]:
        print(f"seed {seed:5d} {n} {s['stratum']:13s} {s['camera_mode']:9s} {s['lens_mode']:10s} "
              f"views {s['num_views']:2d} "
              f"err {100 * e:+6.1f}% sigma {100 * im['sigma']:5.1f}% z {z:5.1f} pairs {im.get('pairs')} "
              f"k1 {im['true_k1']:+.3f}/{(im.get('k1') or 0):+.3f} ({im.get('k1_status')}) crop {im['cropped']} "
              f"resize {im['resized']} group {im.get('group')}")
    for key in ("stratum", "camera_mode", "lens_mode"):
        print(key, Counter(b[4][key] for b in bad).most_common())
    print("cropped", Counter(b[5]["cropped"] for b in bad), "resized", Counter(b[5]["resized"] for b in bad))


if __name__ == "__main__":
    main()

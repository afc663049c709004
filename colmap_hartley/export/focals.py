"""focals.png: each image's focal length before mapping (with its 1 and 2 sigma bars, coloured by its
status) and after mapping, on a log axis, one row per image (OpenCV drawing, in the parent process).

OpenCV rather than matplotlib: OpenCV is a dependency already, and its drawing costs milliseconds in
the parent, where importing matplotlib would cost more than the picture (docs/measurements.md, "Export").
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from colmap_hartley import files

__all__ = ["FocalRow", "draw_focals", "focal_chart"]

# BGR colours by focal status code; a code not listed is drawn in _OTHER.
STATUS_COLOURS = {"ok": (60, 160, 40), "shared": (170, 140, 20), "prior": (160, 60, 150), "weak": (30, 140, 240),
                  "unidentifiable": (150, 150, 150)}
_OTHER = (80, 80, 80)
_AFTER = (20, 20, 20)
_TRUTH = (40, 40, 220)
_FONT = 0  # cv2.FONT_HERSHEY_SIMPLEX
_WIDTH = 1100
_NAME_WIDTH = 250  # the names' column
_ROW_PX = 22  # per image, up to _MAX_PLOT_PX in all (thinner rows, then no names)
_MAX_PLOT_PX = 3000


@dataclass(frozen=True)
class FocalRow:
    """One image of the chart: its focal before mapping (None: the pairs gave none) with its relative
    sigma (std of log f), its status code, COLMAP's starting guess, the focal after mapping (None: not
    registered or no model) and, for the demo, the true focal."""

    name: str
    status: str
    focal_init: float | None
    sigma: float | None
    guess: float
    focal_final: float | None = None
    truth: float | None = None


def _finite(v) -> bool:
    return v is not None and math.isfinite(v) and v > 0


def _axis_range(rows: list[FocalRow]) -> tuple[float, float]:
    """The log axis: every value and bar (a loose one up to a factor e), widened to at least a factor 2
    and padded."""
    values = []
    for r in rows:
        values += [v for v in (r.focal_final, r.truth) if _finite(v)]
        if _finite(r.focal_init):
            s = max(min(r.sigma, 1.0), min(2 * r.sigma, 0.5)) if _finite(r.sigma) else 0.0
            values += [r.focal_init * math.exp(-s), r.focal_init * math.exp(s)]
        else:
            values.append(r.guess)
    lo, hi = min(values), max(values)
    if hi / lo < 2:
        mid = math.sqrt(hi * lo)
        lo, hi = mid / math.sqrt(2), mid * math.sqrt(2)
    pad = (hi / lo) ** 0.05
    return lo / pad, hi * pad


def _ticks(lo: float, hi: float) -> list[float]:
    """1-2-5 ticks per decade within [lo, hi]; on a narrow range, evenly spaced round values."""
    if hi / lo > 8:
        return [m * 10.0**e for e in range(math.floor(math.log10(lo)), math.ceil(math.log10(hi)) + 1)
                for m in (1, 2, 5) if lo <= m * 10.0**e <= hi]
    raw = (hi - lo) / 6
    step = min((m * 10.0 ** math.floor(math.log10(raw)) for m in (1, 2, 5, 10)), key=lambda s: abs(s - raw))
    return [k * step for k in range(math.ceil(lo / step), math.floor(hi / step) + 1)]


def _text(img, text: str, org: tuple[int, int], scale: float = 0.45, colour=(0, 0, 0)) -> None:
    import cv2

    cv2.putText(img, text.encode("ascii", "replace").decode("ascii"), org, _FONT, scale, colour, 1, cv2.LINE_AA)


def _fit_name(name: str, width: int, scale: float) -> str:
    import cv2

    if cv2.getTextSize(name, _FONT, scale, 1)[0][0] <= width:
        return name
    while len(name) > 4 and cv2.getTextSize("..." + name, _FONT, scale, 1)[0][0] > width:
        name = name[1:]
    return "..." + name  # the end of a name tells photos apart more often than its start


def _legend(img, y: int, counts: dict[str, int], truth: bool) -> None:
    """The statuses present (with their counts), the bars, the markers."""
    import cv2

    x = 12
    _text(img, "before mapping:", (x, y))
    x += 10 + cv2.getTextSize("before mapping:", _FONT, 0.45, 1)[0][0]
    for code, n in counts.items():
        colour = STATUS_COLOURS.get(code, _OTHER)
        cv2.circle(img, (x + 5, y - 4), 5, colour, 2 if code == "unidentifiable" else -1, cv2.LINE_AA)
        label = f"{code} {n}" + (" (at COLMAP's guess)" if code == "unidentifiable" else "")
        _text(img, label, (x + 15, y))
        x += 30 + cv2.getTextSize(label, _FONT, 0.45, 1)[0][0]
    y += 22
    cv2.line(img, (12, y - 4), (52, y - 4), (90, 90, 90), 1, cv2.LINE_AA)
    cv2.line(img, (22, y - 4), (42, y - 4), (90, 90, 90), 4, cv2.LINE_AA)
    _text(img, "its 1 sigma (thick), 2 sigma (thin)", (60, y))
    _diamond(img, (430, y - 4), 6, _AFTER)
    _text(img, "after mapping (the model's focal)", (445, y))
    if truth:
        cv2.line(img, (720, y - 12), (720, y + 4), _TRUTH, 2, cv2.LINE_AA)
        _text(img, "true focal", (730, y))


def _diamond(img, centre: tuple[int, int], r: int, colour) -> None:
    import cv2

    x, y = centre
    pts = np.array([[x, y - r], [x + r, y], [x, y + r], [x - r, y]], np.int32)
    cv2.fillPoly(img, [pts], colour, cv2.LINE_AA)


def focal_chart(rows: list[FocalRow], title: str = "") -> np.ndarray:
    """The chart as a BGR image (height grows with the rows)."""
    import cv2

    rows = sorted(rows, key=lambda r: r.name)
    row_px = min(_ROW_PX, _MAX_PLOT_PX / max(len(rows), 1))
    plot_h = int(math.ceil(row_px * len(rows)))
    long = plot_h > 600  # the axis labelled at the top too
    top, bottom = (80 if title else 60) + (18 if long else 0), 50
    img = np.full((top + plot_h + bottom, _WIDTH, 3), 255, np.uint8)
    x0, x1 = _NAME_WIDTH, _WIDTH - 30
    lo, hi = _axis_range(rows) if rows else (100.0, 10000.0)

    def px(f: float) -> int:
        f = min(max(f, lo), hi)
        return int(round(x0 + (x1 - x0) * math.log(f / lo) / math.log(hi / lo)))

    if title:
        _text(img, title, (12, 22), 0.55)
    counts: dict[str, int] = {}
    for r in rows:
        counts[r.status] = counts.get(r.status, 0) + 1
    order = [*STATUS_COLOURS, *sorted(set(counts) - set(STATUS_COLOURS))]
    _legend(img, top - 38 - (18 if long else 0), {c: counts[c] for c in order if c in counts},
            any(_finite(r.truth) for r in rows))
    for t in _ticks(lo, hi):
        cv2.line(img, (px(t), top), (px(t), top + plot_h), (225, 225, 225), 1)
        label = f"{t:g}"
        w = cv2.getTextSize(label, _FONT, 0.4, 1)[0][0]
        for y in (top + plot_h + 16, top - 5) if long else (top + plot_h + 16,):
            _text(img, label, (px(t) - w // 2, y), 0.4)
    _text(img, "focal length [px], log scale", ((x0 + x1) // 2 - 110, top + plot_h + 38))
    cv2.rectangle(img, (x0, top), (x1, top + plot_h), (160, 160, 160), 1)
    for i, r in enumerate(rows):
        _draw_row(img, r, int(round(top + (i + 0.5) * row_px)), row_px, px)
    return img


def _draw_row(img, r: FocalRow, y: int, row_px: float, px) -> None:
    import cv2

    colour = STATUS_COLOURS.get(r.status, _OTHER)
    size = max(2, min(6, int(row_px / 3)))
    if row_px >= 12:
        _text(img, _fit_name(r.name, _NAME_WIDTH - 20, 0.42), (10, y + 5), 0.42)
    if _finite(r.focal_init):
        if _finite(r.sigma):
            for k, thick in ((2, 1), (1, max(2, size - 1))):
                a, b = r.focal_init * math.exp(-k * r.sigma), r.focal_init * math.exp(k * r.sigma)
                cv2.line(img, (px(a), y), (px(b), y), colour, thick, cv2.LINE_8)  # horizontal: no smoothing
        cv2.circle(img, (px(r.focal_init), y), size, colour, -1, cv2.LINE_AA)
    else:
        cv2.circle(img, (px(r.guess), y), size, colour, max(1, size // 3), cv2.LINE_AA)
    if _finite(r.truth):
        cv2.line(img, (px(r.truth), y - size - 3), (px(r.truth), y + size + 3), _TRUTH, 2, cv2.LINE_AA)
    if _finite(r.focal_final):
        _diamond(img, (px(r.focal_final), y), size, _AFTER)


def draw_focals(rows: list[FocalRow], path: Path, title: str = "") -> Path | None:
    """focals.png of `rows` at `path` (replaced whole); None, nothing written, when there is no row."""
    import cv2

    if not rows:
        return None
    ok, png = cv2.imencode(".png", focal_chart(rows, title))
    if not ok:
        return None
    return files.write_bytes(Path(path), png.tobytes(), what="the focal lengths' chart")

"""Where the principal point may be, before mapping, from what the image sizes say.

Pure Python. A focal length from F assumes the principal point (pp); photos of unknown origin are
often cropped (screenshots, edited pictures, frames cut from larger images), which keeps the focal
length but moves the pp off the centre, and no pair of views can tell (F has 7 degrees of freedom:
5 for the relative pose, 2 for the focal lengths). The size of an image is the evidence at hand:

* a camera (or phone, or video) writes its sensor's aspect ratio (4:3, 3:2, 16:9, 1:1, 5:4, ...) at
  pixel counts that are multiples of 8 (a few phone and video counts are listed); a resize of the
  whole frame keeps the ratio to within rounding and the pp at the centre;
* "native": a camera's ratio and counts: the pp within `principal_point_sigma` of the centre;
* "cropped": no camera's ratio; "resized or cropped": a camera's ratio at counts no camera writes
  (the size cannot tell which). A crop is taken to keep at least `crop_min_keep` of each side (half,
  by default) at a uniform position: the pp is then off the crop's centre by (1 - k) / (2k) of its
  side at most, for a kept fraction k uniform in [crop_min_keep, 1] (`crop_offset_std`: 13.8 % of the
  side per axis at one half); "resized or cropped" is either, evenly (the pp of a resize stays at the
  centre): 9.8 % per axis. The multi-view fit (`focal_fit`) updates these priors where the pairs can;
* where most images of a collection look cropped, a camera's size that no other image shares is as
  likely a crop as the others (an editor cropping most photos to their own windows also makes some
  camera-looking sizes); a size shared by several images is a camera's.

Measured (shared sets, synthetic crops) in docs/measurements.md, "Principal points".
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from enum import StrEnum

__all__ = ["PrincipalPointMode", "PrincipalPointPrior", "PrincipalPointSource", "aspect_match", "crop_offset_std",
           "is_native_size",
           "principal_point_priors", "size_prior"]

#: Aspect ratios (long side / short side) that cameras, phones and video write: 1:1, 5:4, 4:3, 7:5
#: (scanners, 5x7 prints), 3:2, 16:10, 5:3, 16:9, 1.85 (cinema), DCI 17:9 (4096x2160), 2:1 (phone
#: panoramas, 18:9 screens), 19.5:9, 20:9 (phone screens: screenshots), 21:9, 2.39.
STANDARD_ASPECTS: tuple[tuple[str, float], ...] = (
    ("1:1", 1.0), ("5:4", 1.25), ("4:3", 4 / 3), ("7:5", 1.4), ("3:2", 1.5), ("16:10", 1.6),
    ("5:3", 5 / 3), ("16:9", 16 / 9), ("1.85:1", 1.85), ("17:9", 256 / 135), ("2:1", 2.0),
    ("19.5:9", 19.5 / 9), ("20:9", 20 / 9), ("21:9", 64 / 27), ("2.39:1", 2.39))

#: Pixel counts that are not multiples of 8 but that common sensors and video standards write.
NATIVE_EXCEPTIONS: frozenset[int] = frozenset({1080, 540, 270, 1050, 2252, 1125, 2436, 2340, 1170, 2532,
                                               2556, 2778, 2796, 1284, 1179, 1290, 1242, 2688, 1792, 828,
                                               1334, 750, 1366, 1082, 3024, 4032})


class PrincipalPointMode(StrEnum):
    """What the user says of the photos' principal points."""

    AUTO = "auto"  # from the image sizes (this module)
    CENTRE = "centre"  # uncropped photos: every pp near the centre
    UNKNOWN = "unknown"  # cropped photos: every pp anywhere in its image


class PrincipalPointSource(StrEnum):
    NATIVE = "native"  # a camera's size: near the centre
    RESIZED_OR_CROPPED = "resized or cropped"
    CROPPED = "cropped"
    SAID_CENTRE = "centre (said by the user)"
    SAID_UNKNOWN = "unknown (said by the user)"

    @property
    def known(self) -> bool:
        """Whether the pp is assumed near the centre (its focal sigma stays the linear one)."""
        return self in (PrincipalPointSource.NATIVE, PrincipalPointSource.SAID_CENTRE)


@dataclass(frozen=True)
class PrincipalPointPrior:
    """Where the principal point is expected: around `centre` with std `sigma_px` per axis."""

    centre: tuple[float, float]  # pixels (COLMAP convention)
    sigma_px: tuple[float, float]
    source: PrincipalPointSource
    reason: str  # one sentence for the report


def aspect_match(width: int, height: int) -> tuple[str | None, float]:
    """The standard aspect ratio the size matches within rounding, and the mismatch in pixels.

    A whole-frame resize to (w, h) rounds each side to an integer: the ratio may be off by up to half
    a pixel on each side, |long - r short| <= 0.5 (1 + r); the mismatch is |long - r short| / (1 + r)
    for the closest standard r, and <= 1.0 (resizers that floor, not round) matches."""
    long, short = max(width, height), min(width, height)
    best, mismatch = None, math.inf
    for name, r in STANDARD_ASPECTS:
        m = abs(long - r * short) / (1.0 + r)
        if m < mismatch:
            best, mismatch = name, m
    return (best if mismatch <= 1.0 else None), mismatch


def _native_count(n: int) -> bool:
    return n % 8 == 0 or n in NATIVE_EXCEPTIONS


def is_native_size(width: int, height: int) -> bool:
    """Pixel counts a camera writes: a standard aspect ratio at multiples of 8 (or a known exception)."""
    return aspect_match(width, height)[0] is not None and _native_count(width) and _native_count(height)


def crop_offset_std(min_keep: float) -> float:
    """Std of a crop's pp offset from its centre, a fraction of its side, for a kept fraction k uniform in
    [min_keep, 1] and a uniform position: the offset is uniform within +-(1 - k) / (2k), so its variance
    is the mean of (1 - k)^2 / (12 k^2) over k: (1 / a + 2 ln a - a) / (12 (1 - a)) for a = min_keep."""
    a = float(min_keep)
    if not 0 < a < 1:
        raise ValueError(f"min_keep must be in (0, 1), got {a}")
    return math.sqrt((1.0 / a + 2.0 * math.log(a) - a) / (12.0 * (1.0 - a)))


def size_prior(width: int, height: int, centre: tuple[float, float], native_sigma: float,
               crop_min_keep: float = 0.5) -> PrincipalPointPrior:
    """The pp prior of an image of this size around `centre` (its database pp, usually the image
    centre); `native_sigma` is a camera's own pp error, a fraction of the larger side; a crop keeps at
    least `crop_min_keep` of each side."""
    if not (width > 0 and height > 0):
        raise ValueError(f"image size must be positive, got {width} x {height}")
    aspect, _ = aspect_match(width, height)
    if is_native_size(width, height):
        s = native_sigma * max(width, height)
        return PrincipalPointPrior(centre, (s, s), PrincipalPointSource.NATIVE,
                                   f"{width}x{height} is a camera's size ({aspect})")
    crop = crop_offset_std(crop_min_keep)
    cropped = (width * crop, height * crop)
    either = (cropped[0] / math.sqrt(2.0), cropped[1] / math.sqrt(2.0))  # half of such sizes are resizes
    if aspect is None:
        long, short = max(width, height), min(width, height)
        name, r0 = min(STANDARD_ASPECTS, key=lambda a: abs(long - a[1] * short))
        cut, side = (long / r0 - short, "short") if long / short > r0 else (r0 * short - long, "long")
        return PrincipalPointPrior(centre, cropped, PrincipalPointSource.CROPPED,
                                   f"{width}x{height} (aspect {long / short:.3f}) is no camera's aspect ratio: "
                                   f"cropped (from a {name} frame, at least {cut:.0f} px off the {side} side)")
    return PrincipalPointPrior(centre, either, PrincipalPointSource.RESIZED_OR_CROPPED,
                               f"{width}x{height} has a camera's aspect ratio ({aspect}) but not a camera's pixel "
                               "counts: resized or cropped, the size cannot tell which")


def principal_point_priors(sizes: dict[str, tuple[int, int]], centres: dict[str, tuple[float, float]],
                           native_sigma: float, mode: PrincipalPointMode,
                           crop_min_keep: float = 0.5) -> dict[str, PrincipalPointPrior]:
    """The pp prior of every image of a collection (module docstring), by name."""
    out = {}
    crop = crop_offset_std(crop_min_keep)
    for name, (w, h) in sizes.items():
        if mode is PrincipalPointMode.CENTRE:
            s = native_sigma * max(w, h)
            out[name] = PrincipalPointPrior(centres[name], (s, s), PrincipalPointSource.SAID_CENTRE,
                                            "the photos are uncropped (principal_point = centre)")
        elif mode is PrincipalPointMode.UNKNOWN:
            out[name] = PrincipalPointPrior(centres[name], (w * crop, h * crop), PrincipalPointSource.SAID_UNKNOWN,
                                            "the photos may be cropped (principal_point = unknown)")
        else:
            out[name] = size_prior(w, h, centres[name], native_sigma, crop_min_keep)
    if mode is PrincipalPointMode.AUTO:
        count = Counter(sizes.values())
        cropped = sum(not p.source.known for p in out.values())
        if cropped > len(out) / 2:
            for name, p in out.items():
                w, h = sizes[name]
                if p.source.known and count[(w, h)] == 1:
                    out[name] = PrincipalPointPrior(
                        p.centre, (w * crop / math.sqrt(2.0), h * crop / math.sqrt(2.0)),
                        PrincipalPointSource.RESIZED_OR_CROPPED,
                        f"{p.reason}, but most images of the collection look cropped and none other has its size")
    return out

"""How a status and its detail are written for people and for scripts.

Every layer has one status vocabulary, a ``StrEnum``; a result carries its member and a free
``detail`` string. Code compares members, never text; :func:`status_code` gives the identifier that
report.json holds (scripts compare it), :func:`describe` the sentence that people read.
"""

from __future__ import annotations

from enum import Enum

__all__ = ["describe", "status_code"]


def status_code(status: Enum | None) -> str | None:
    """The member's name in lower case ("ok", "weak", "ill_conditioned", "resized_or_cropped"): stable
    for scripts while the sentence (its value) may be reworded. None for None."""
    return None if status is None else status.name.lower()


def describe(status: Enum, detail: str = "") -> str:
    """"ill-conditioned: optical axes nearly coplanar (...)", "too few inliers (12 < 30)", "ok"."""
    if not detail:
        return str(status.value)
    return f"{status.value}{' ' if detail.startswith('(') else ': '}{detail}"

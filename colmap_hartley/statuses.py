"""How a status and its detail are written for people.

Every layer has one status vocabulary, a ``StrEnum``; a result carries its member and a free
``detail`` string. Code compares members, never text; :func:`describe` writes the sentence that
the report and the log show.
"""

from __future__ import annotations

from enum import StrEnum


def describe(status: StrEnum, detail: str = "") -> str:
    """"ill-conditioned: optical axes nearly coplanar (...)", "too few inliers (12 < 30)", "ok"."""
    if not detail:
        return str(status.value)
    return f"{status.value}{' ' if detail.startswith('(') else ': '}{detail}"

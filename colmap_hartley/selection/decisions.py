"""A decision of the model selection: what was decided, the choice, why, and the statistics behind it."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from typing import TYPE_CHECKING

from colmap_hartley.serialize import jsonable

if TYPE_CHECKING:
    from colmap_hartley.selection.camera_sharing import SplitStats
    from colmap_hartley.selection.principal_points import PrincipalPointStats

__all__ = ["Choice", "Decision", "DecisionKind", "SharedCamera"]


class DecisionKind(StrEnum):
    CAMERAS = "cameras"  # one shared camera, or one camera per image
    PRINCIPAL_POINTS = "principal_points"  # at the image centre, or free


class Choice(StrEnum):
    SPLIT = "split"  # one camera per image
    KEEP_SHARED = "keep shared"
    PP_FREE = "principal points free"
    PP_CENTRE = "principal points at the centre"


@dataclass
class SharedCamera:
    """The subject of a camera decision: a camera and the images that share it."""

    camera_id: int
    images: list[str]  # names


@dataclass
class Decision:
    what: DecisionKind
    subject: SharedCamera | list[int]  # the shared camera, or the camera ids (principal points)
    choice: Choice
    why: str
    stats: SplitStats | PrincipalPointStats
    seconds: float
    freed: list[int] = field(default_factory=list)  # principal points: the cameras freed

    def to_json(self) -> dict:
        return {"what": self.what.value, "subject": jsonable(self.subject), "choice": self.choice.value,
                "why": self.why, "stats": jsonable(self.stats), "seconds": round(self.seconds, 3)}

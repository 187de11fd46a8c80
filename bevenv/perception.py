"""The Perception plug point: cameras in, BEV features (and optionally a vector map) out.

A structural Protocol, not a base class, so a model from any framework plugs in as long as
it has these three methods. Temporal models keep their memory between ``encode`` calls,
align it with the ego pose they are handed, and drop it on ``reset``. A module may also
say which map classes its decoder produces (``map_classes``, MapClass values), so that a
predictor that needs one it never produces is refused before the run.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from .types import CameraFrame, VectorMap


def decoded_classes(perception) -> frozenset[int] | None:
    """The MapClass values a perception module's decoder can produce (``map_classes``), or
    None when it does not say."""
    classes = getattr(perception, "map_classes", None)
    return None if classes is None else frozenset(int(c) for c in classes)


@runtime_checkable
class Perception(Protocol):
    def reset(self) -> None:
        """Start of an episode: forget any temporal memory."""

    def encode(self, cameras: CameraFrame, ego_pose: np.ndarray) -> np.ndarray:
        """BEV features (C, H, W) for this frame; ``ego_pose`` is world (x, y, heading)."""

    def decode(self, bev: np.ndarray) -> VectorMap:
        """Vector map elements in the ego frame, read off the BEV features."""

"""Typed views of a bevenv observation dict (padding removed)."""

from __future__ import annotations

import numpy as np

from .types import AgentHistory, CameraFrame, VectorMap


def agent_history(obs: dict) -> AgentHistory:
    a = obs["agents"]
    keep = a["track_ids"] >= 0
    return AgentHistory(
        track_ids=a["track_ids"][keep], xy=a["xy"][keep], heading=a["heading"][keep],
        velocity=a["velocity"][keep], size=a["size"][keep], valid=a["valid"][keep],
    )


def vector_map(obs: dict) -> VectorMap:
    if "map" not in obs:
        raise KeyError("this observation has no 'map': the env was made with gt_map=False")
    m = obs["map"]
    keep = np.asarray(m["mask"], bool)
    return VectorMap(points=m["points"][keep], classes=m["classes"][keep], instance_ids=m["instance_ids"][keep])


def camera_frame(obs: dict, names: tuple[str, ...]) -> CameraFrame:
    c = obs["cameras"]
    return CameraFrame(images=c["images"], intrinsics=c["intrinsics"], cam_to_ego=c["cam_to_ego"], names=tuple(names), depth=c.get("depth"))

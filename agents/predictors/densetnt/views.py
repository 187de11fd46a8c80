"""Agent-centric views: one per (scene, target agent), everything in that agent's frame.

DenseTNT encodes a scene once per target agent, normalised to the agent's position and
heading now; that is where its invariance to rotating and moving the scene comes from.
A batch :class:`~bevenv.agents.predictors.hivt.scene.Scene` (ego frame, HiVT's container)
is expanded here into V views and turned into VectorNet's vectors: per agent its history
steps, per map element its resampled polyline, each vector (start, end, attributes).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from ..hivt.config import NUM_MAP_CLASSES
from ..hivt.embedding import to_ego, to_local
from ..hivt.scene import Scene


@dataclass
class Views:
    scene: torch.Tensor  # (V,) long: which batch scene
    agent: torch.Tensor  # (V,) long: which agent row is the target
    origin: torch.Tensor  # (V, 2) the target's position now, ego frame
    cos: torch.Tensor  # (V,) of the target's heading now
    sin: torch.Tensor

    def local(self, xy: torch.Tensor) -> torch.Tensor:
        """(V, ..., 2) ego-frame points -> each view's target frame."""
        extra = (1,) * (xy.dim() - 2)
        shape = lambda t: t.view(-1, *extra)
        return to_local(xy - self.origin.view(-1, *extra, 2), shape(self.cos), shape(self.sin))

    def rotate(self, v: torch.Tensor) -> torch.Tensor:
        """(V, ..., 2) ego-frame vectors (displacements) -> each view's target frame."""
        extra = (1,) * (v.dim() - 2)
        return to_local(v, self.cos.view(-1, *extra), self.sin.view(-1, *extra))

    def ego(self, xy: torch.Tensor) -> torch.Tensor:
        """The inverse of :meth:`local`."""
        extra = (1,) * (xy.dim() - 2)
        shape = lambda t: t.view(-1, *extra)
        return to_ego(xy, shape(self.cos), shape(self.sin)) + self.origin.view(-1, *extra, 2)


def target_views(scene: Scene) -> Views:
    """A view for every ``scene.target`` agent, in (scene, row) order."""
    b, n = torch.nonzero(scene.target, as_tuple=True)
    heading = scene.heading[b, n]
    return Views(scene=b, agent=n, origin=scene.xy[b, n, -1], cos=torch.cos(heading), sin=torch.sin(heading))


def kinematic_goal(scene: Scene, views: Views, future_steps: int) -> torch.Tensor:
    """(V, 2) where each target ends at its last step's velocity, in its frame (zero without two observed steps)."""
    xy, valid = scene.xy[views.scene, views.agent], scene.valid[views.scene, views.agent]
    step = (xy[:, -1] - xy[:, -2]) * (valid[:, -1] & valid[:, -2])[:, None]
    return views.rotate(step) * future_steps


def agent_vectors(scene: Scene, views: Views) -> tuple[torch.Tensor, torch.Tensor]:
    """(V, N, T-1, 6) history vectors (start, end, is-target, time) and (V, N, T-1) validity."""
    xy, valid = views.local(scene.xy[views.scene]), scene.valid[views.scene]
    v, n, t, _ = xy.shape
    ok = valid[:, :, :-1] & valid[:, :, 1:]
    is_target = F.one_hot(views.agent, n).to(xy.dtype)[:, :, None, None].expand(v, n, t - 1, 1)
    time = torch.linspace(0.0, 1.0, t - 1, dtype=xy.dtype).view(1, 1, t - 1, 1).expand(v, n, t - 1, 1)
    feats = torch.cat([xy[:, :, :-1], xy[:, :, 1:], is_target, time], -1)
    return feats * ok[..., None], ok


def resample(points: torch.Tensor, num: int) -> torch.Tensor:
    """(..., P, C) evenly spaced polyline vertices -> (..., num, C), by index interpolation."""
    if points.shape[-2] == num:
        return points
    lead, (p, c) = points.shape[:-2], points.shape[-2:]
    flat = points.reshape(-1, p, c).transpose(1, 2)
    out = F.interpolate(flat, size=num, mode="linear", align_corners=True)
    return out.transpose(1, 2).reshape(*lead, num, c)


def map_vectors(scene: Scene, views: Views, num_points: int, with_scale: bool,
                vertex_features: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(V, L, num_points-1, F) map vectors (start, end, class one-hot [, Laplace scales of both ends]
    [, ``vertex_features`` (B, L, P, C) of both ends]) and (V, L) element validity."""
    lanes = views.local(resample(scene.lanes[views.scene], num_points))
    v, l, p, _ = lanes.shape
    cls = F.one_hot(scene.lane_class[views.scene], NUM_MAP_CLASSES).to(lanes.dtype)[:, :, None].expand(v, l, p - 1, -1)
    parts = [lanes[:, :, :-1], lanes[:, :, 1:], cls]
    for extra, wanted in ((scene.lane_scale, with_scale), (vertex_features, vertex_features is not None)):
        if wanted:
            per_vertex = resample(extra[views.scene], num_points)
            parts += [per_vertex[:, :, :-1], per_vertex[:, :, 1:]]
    valid = scene.lane_valid[views.scene]
    return torch.cat(parts, -1) * valid[:, :, None, None], valid

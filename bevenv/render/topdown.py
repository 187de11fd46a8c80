"""Top-down panel (ego frame: forward is up) and the camera mosaic for ``render()``."""

from __future__ import annotations

import cv2
import numpy as np

from ..types import AgentHistory, Forecast, VectorMap
from . import palette

# nuScenes' usual 2 x 3 layout: front cameras on top, back cameras below.
MOSAIC_LAYOUT = (
    ("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"),
    ("CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"),
)


def _to_px(xy: np.ndarray, x_range, y_range, scale: float) -> np.ndarray:
    return np.stack([(xy[..., 0] - x_range[0]) * scale, (y_range[1] - xy[..., 1]) * scale], -1)


def _fixed(px: np.ndarray) -> np.ndarray:
    return np.rint(px * 8).astype(np.int32)


def topdown_panel(
    vector_map: VectorMap | None,
    agents: AgentHistory,
    x_range: tuple[float, float],
    y_range: tuple[float, float],
    scale: float,
    forecast: Forecast | None = None,
) -> np.ndarray:
    """An RGB image of the map, agent boxes with their histories, and forecast modes."""
    w = int(round((x_range[1] - x_range[0]) * scale))
    h = int(round((y_range[1] - y_range[0]) * scale))
    img = np.full((h, w, 3), 250, np.uint8)
    if vector_map is not None:
        for cls, pts in zip(vector_map.classes, vector_map.points):
            cv2.polylines(img, [_fixed(_to_px(pts, x_range, y_range, scale))], False, palette.MAP_CLASSES[int(cls)], 1, cv2.LINE_AA, 3)
    if forecast is not None:
        best = forecast.probabilities.argmax(axis=1)
        for n in range(len(forecast.track_ids)):
            for k, traj in enumerate(forecast.trajectories[n]):
                color = (40, 90, 230) if k == best[n] else (150, 170, 235)
                cv2.polylines(img, [_fixed(_to_px(traj, x_range, y_range, scale))], False, color, 1, cv2.LINE_AA, 3)
    for n in np.flatnonzero(agents.present):
        trail = agents.xy[n][agents.valid[n]]
        color = palette.EGO if n == 0 else palette.vehicle_color(agents.track_ids[n])
        cv2.polylines(img, [_fixed(_to_px(trail, x_range, y_range, scale))], False, (160, 160, 160), 1, cv2.LINE_AA, 3)
        length, width = agents.size[n]
        yaw = float(agents.heading[n, -1])
        f = np.array([np.cos(yaw), np.sin(yaw)])
        left = np.array([-f[1], f[0]])
        corners = agents.xy[n, -1] + np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) @ np.stack([f * length / 2, left * width / 2])
        px = _fixed(_to_px(corners, x_range, y_range, scale))
        cv2.fillPoly(img, [px], color, cv2.LINE_AA, 3)
        cv2.polylines(img, [px], True, (30, 30, 30), 1, cv2.LINE_AA, 3)
    return img


def camera_mosaic(images: np.ndarray, names: tuple[str, ...]) -> np.ndarray:
    """Tile camera images; the six nuScenes cameras in their usual layout, others in a row."""
    h, w = images.shape[1:3]
    by_name = dict(zip(names, images))
    if set(names) == {n for row in MOSAIC_LAYOUT for n in row}:
        return np.concatenate([np.concatenate([by_name[n] for n in row], axis=1) for row in MOSAIC_LAYOUT], axis=0)
    return np.concatenate(list(images), axis=1).reshape(h, w * len(names), 3)


def compose(mosaic: np.ndarray, panel: np.ndarray, height: int) -> np.ndarray:
    """The mosaic beside the top-down panel, both scaled to ``height`` pixels."""
    def fit(img):
        s = height / img.shape[0]
        return cv2.resize(img, (int(round(img.shape[1] * s)), height), interpolation=cv2.INTER_LINEAR if s > 1 else cv2.INTER_AREA)

    gap = np.full((height, 4, 3), 255, np.uint8)
    return np.concatenate([fit(mosaic), gap, fit(panel)], axis=1)

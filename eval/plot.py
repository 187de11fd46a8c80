"""A small line plot drawn with OpenCV (the project has no plotting dependency)."""

from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import cv2
import numpy as np

COLORS = [(31, 119, 180), (214, 39, 40), (44, 160, 44), (255, 127, 14), (148, 103, 189)]  # RGB


def _text(img, text, org, scale=0.45, color=(30, 30, 30)):
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, color, 1, cv2.LINE_AA)


def line_plot(series: Mapping[str, tuple[Sequence[float], Sequence[float]]], title: str, xlabel: str, ylabel: str,
              size: tuple[int, int] = (520, 360)) -> np.ndarray:
    """RGB image of named (x, y) series with axes from 0, ticks and a legend."""
    w, h = size
    img = np.full((h, w, 3), 255, np.uint8)
    left, right, top, bottom = 60, 40, 48, 50  # right: room for the last x tick's label
    xs = np.concatenate([np.asarray(x, float) for x, _ in series.values()])
    ys = np.concatenate([np.asarray(y, float) for _, y in series.values()])
    x_max, y_max = max(xs.max(), 1e-9), max(ys.max(), 1e-9) * 1.1
    px = lambda x: int(left + x / x_max * (w - left - right))
    py = lambda y: int(h - bottom - y / y_max * (h - top - bottom))
    cv2.line(img, (left, h - bottom), (w - right, h - bottom), (0, 0, 0), 1)
    cv2.line(img, (left, top), (left, h - bottom), (0, 0, 0), 1)
    for k in range(5):
        yv, xv = y_max * k / 4, x_max * k / 4
        cv2.line(img, (left - 4, py(yv)), (left, py(yv)), (0, 0, 0), 1)
        _text(img, f"{yv:.0f}" if y_max >= 10 else f"{yv:.1f}", (8, py(yv) + 4), 0.4)
        cv2.line(img, (px(xv), h - bottom), (px(xv), h - bottom + 4), (0, 0, 0), 1)
        _text(img, f"{xv:.0f}", (px(xv) - 8, h - bottom + 18), 0.4)
    _text(img, title, (left, 20), 0.55)
    _text(img, xlabel, (w // 2 - 60, h - 12))
    _text(img, ylabel, (8, top - 8), 0.4)  # below the title
    for i, (name, (x, y)) in enumerate(series.items()):
        color = COLORS[i % len(COLORS)]
        pts = np.array([[px(a), py(b)] for a, b in zip(x, y)], np.int32)
        cv2.polylines(img, [pts], False, color, 2, cv2.LINE_AA)
        for p in pts:
            cv2.circle(img, tuple(int(v) for v in p), 3, color, -1, cv2.LINE_AA)
        cv2.line(img, (w - 190, top + 8 + 18 * i), (w - 170, top + 8 + 18 * i), color, 2)
        _text(img, name, (w - 165, top + 12 + 18 * i), 0.42)
    return img


def save_rgb(img: np.ndarray, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.ascontiguousarray(img[..., ::-1]))
    return path

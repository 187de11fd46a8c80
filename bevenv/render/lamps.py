"""Vehicle lamps: amber turn indicators at the four corners, red brake lights at the rear.

Lamps sit on a box's front and rear faces, LAMP_INSET in from its sides at LAMP_HEIGHT
of its height. A lamp is LAMP_SIZE metres (width, height); seen from afar it would shrink
below a pixel, but a lit lamp is a light source that glows over the pixel it falls in, so
it is drawn over every pixel whose centre its projection covers and, when that is none,
over the pixel under its centre: a lamp in view always colours at least one whole pixel.
Unlit brake lights are drawn dark (a red lens); unlit indicators are not drawn (clear
lenses on a body of the same colour).

Projected size of LAMP_SIZE, ``lamp_pixels``: at 160 x 96 the front cameras have
f = 114.3 px, the back camera f = 56.0 px; at 800 x 450, 571.3 and 280.1 px.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

LAMP_SIZE = (0.25, 0.2)  # m: width, height
LAMP_INSET = 0.15  # m in from the box's side, to the lamp's centre
BRAKE_INSET = 0.45  # m: the brake lights sit inboard of the rear indicators
LAMP_HEIGHT = 0.55  # of the box's height
INDICATOR = (255, 165, 0)
BRAKE_LIT = (255, 25, 20)
BRAKE_DARK = (105, 20, 20)
# Lamps per box: (face of the box, longitudinal sign, lateral sign, inset, lamp kind).
# Faces as in bevenv.render.cameras: 1 rear, 3 front. Kinds: 0 left indicator, 1 right
# indicator, 2 brake light.
_LAYOUT = (
    (1, -1, +1, LAMP_INSET, 0), (1, -1, -1, LAMP_INSET, 1),
    (3, +1, +1, LAMP_INSET, 0), (3, +1, -1, LAMP_INSET, 1),
    (1, -1, +1, BRAKE_INSET, 2), (1, -1, -1, BRAKE_INSET, 2),
)
LAMP_FACE = np.array([f for f, *_ in _LAYOUT])
LAMP_KIND = np.array([k for *_, k in _LAYOUT])


def lamp_pixels(distance: float, focal: float) -> tuple[float, float]:
    """Width and height in pixels of a lamp facing a camera of focal length ``focal`` px
    from ``distance`` metres."""
    return LAMP_SIZE[0] * focal / distance, LAMP_SIZE[1] * focal / distance


def lamp_centres(xy: np.ndarray, yaw: np.ndarray, length: np.ndarray, width: np.ndarray, height: np.ndarray) -> np.ndarray:
    """(V, len(_LAYOUT), 3) lamp centres in the ego frame (a hair outside their face, so a
    lamp is never hidden by its own face)."""
    f = np.stack([np.cos(yaw), np.sin(yaw)], -1)[:, None]
    left = np.stack([-f[..., 1], f[..., 0]], -1)
    lon = np.array([s for _, s, *_ in _LAYOUT])[None, :, None] * (length[:, None, None] / 2 + 0.01)
    lat = np.array([s * 1.0 for _, _, s, _, _ in _LAYOUT])[None, :, None] * (
        width[:, None, None] / 2 - np.array([i for *_, i, _ in _LAYOUT])[None, :, None])
    ground = xy[:, None] + lon * f + lat * left
    z = np.broadcast_to((LAMP_HEIGHT * height)[:, None, None], ground.shape[:2] + (1,))
    return np.concatenate([ground, z], -1)


def lamp_colours(states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """From (V, 3) bool lamp states (left indicator, right indicator, brake): (V, L) whether
    each lamp is drawn and (V, L, 3) its colour."""
    lit = states[:, LAMP_KIND]
    drawn = lit | (LAMP_KIND == 2)[None]
    colour = np.where((LAMP_KIND == 2)[None, :, None],
                      np.where(lit[..., None], BRAKE_LIT, BRAKE_DARK), np.array(INDICATOR))
    return drawn, colour.astype(np.float64)


def draw_lamps(img: np.ndarray, K: np.ndarray, centres: np.ndarray, colours: np.ndarray) -> None:
    """Draw lamps at camera-frame ``centres`` (n, 3), all in front of the camera."""
    h, w = img.shape[:2]
    fu, cu, fv, cv = float(K[0, 0]), float(K[0, 2]), float(K[1, 1]), float(K[1, 2])  # Python floats: same arithmetic, cheaper
    for (x, y, z), colour in zip(centres.tolist(), colours.tolist()):
        u, v = fu * x / z + cu, fv * y / z + cv
        hu, hv = LAMP_SIZE[0] * fu / z / 2, LAMP_SIZE[1] * fv / z / 2
        x0, x1 = _covered(u, hu)
        y0, y1 = _covered(v, hv)
        if x1 < 0 or y1 < 0 or x0 >= w or y0 >= h:
            continue
        cv2.rectangle(img, (x0, y0), (x1, y1), tuple(colour), thickness=cv2.FILLED)


def _covered(centre: float, half: float) -> tuple[int, int]:
    """First and last pixel whose centres lie within ``half`` of ``centre``; at least the
    pixel under the centre."""
    lo, hi = math.ceil(centre - half), math.floor(centre + half)
    if hi < lo:
        lo = hi = math.floor(centre + 0.5)
    return lo, hi

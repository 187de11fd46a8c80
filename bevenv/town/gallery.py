"""A contact sheet of generated maps: one top-down tile per map seed, labelled with the
seed and its split, drawn from the same RoadGeometry the environment builds (road
surface, painted lines, crossings), plus the junctions, sources and sinks of the map."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..gt_map import RoadGeometry
from ..render import palette
from ..render.ground import dashes
from .network import TownConfig, TownMap, generate_network
from .splits import split_of
from .validity import InvalidMapError

_JUNCTION_COLORS = {"intersection": (255, 200, 60), "roundabout": (90, 200, 255), "merge": (230, 120, 230), "diverge": (230, 120, 230)}
_SOURCE, _SINK = (60, 220, 90), (235, 70, 60)
_SHIFT = 3


def draw_gallery(map_seeds, out_path: str | Path, tile_px: int = 256, columns: int | None = None,
                 config: TownConfig | None = None) -> np.ndarray:
    """Draw every seed's map as a tile (a refused seed as a tile saying so), lay the tiles
    out ``columns`` wide (default: as square as possible), write the sheet as a PNG and
    return it (RGB)."""
    seeds = [int(s) for s in map_seeds]
    if not seeds:
        raise ValueError("draw_gallery needs at least one map seed")
    tiles = [_tile(seed, tile_px, config) for seed in seeds]
    columns = columns or int(np.ceil(np.sqrt(len(tiles))))
    rows = -(-len(tiles) // columns)
    gap = 4
    sheet = np.full((rows * (tile_px + gap) + gap, columns * (tile_px + gap) + gap, 3), 255, np.uint8)
    for k, tile in enumerate(tiles):
        r, c = divmod(k, columns)
        y, x = gap + r * (tile_px + gap), gap + c * (tile_px + gap)
        sheet[y : y + tile_px, x : x + tile_px] = tile
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out_path), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        raise OSError(f"could not write {out_path}")
    return sheet


def _tile(seed: int, size: int, config: TownConfig | None) -> np.ndarray:
    try:
        town = generate_network(seed, config)
    except InvalidMapError:
        tile = np.full((size, size, 3), 200, np.uint8)
        _label(tile, f"seed {seed}  refused")
        return tile
    tile = draw_map(town, size)
    _label(tile, f"seed {seed}  {split_of(seed)}")
    return tile


def draw_map(town: TownMap, size: int) -> np.ndarray:
    """One map top-down in a ``size`` x ``size`` RGB image, north (world -y) up."""
    geometry = RoadGeometry.from_network(town.network, town.crossing_sites, resolution=0.5)
    points = np.concatenate([s for lane in geometry.lanes for s in lane.sides])
    lo, hi = points.min(0) - 8.0, points.max(0) + 8.0
    resolution = float((hi - lo).max()) / size  # metres per pixel
    origin = 0.5 * (lo + hi) - 0.5 * size * resolution  # world xy of pixel (0, 0)
    img = np.full((size, size, 3), palette.GRASS, np.uint8)
    road = geometry.drivable_window(origin + 0.5 * resolution, (size, size), resolution)
    img[road > 0] = palette.ASPHALT
    to_px = lambda xy: np.rint((np.asarray(xy) - origin) / resolution * (1 << _SHIFT)).astype(np.int32)
    for crossing in geometry.crossings:
        cv2.fillPoly(img, [to_px(crossing)], palette.MAP_CLASSES[2], cv2.LINE_AA, _SHIFT)
    if resolution < 2.0:  # coarser, one-pixel lines would cover the roads
        for marking in geometry.markings:
            strokes = [marking.points] if marking.solid else dashes(marking.points)
            cv2.polylines(img, [to_px(s) for s in strokes], False, palette.PAINT, 1, cv2.LINE_AA, _SHIFT)
    radius = max(2, size // 60)
    for junction in town.junctions:
        cv2.circle(img, tuple(int(v) for v in to_px(junction.center)), radius * (1 << _SHIFT), _JUNCTION_COLORS[junction.kind], 1, cv2.LINE_AA, _SHIFT)
    for keys, color in ((town.sources, _SOURCE), (town.sinks, _SINK)):
        for key in keys:
            lane = town.network.get_lane(key)
            end = 0.0 if color == _SOURCE else lane.length
            cv2.circle(img, tuple(int(v) for v in to_px(lane.position(end, 0.0))), radius * (1 << _SHIFT), color, -1, cv2.LINE_AA, _SHIFT)
    return img


def _label(tile: np.ndarray, text: str) -> None:
    scale = max(0.35, tile.shape[0] / 600)
    (w, h), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    cv2.rectangle(tile, (0, 0), (w + 8, h + base + 6), (30, 30, 30), -1)
    cv2.putText(tile, text, (4, h + 3), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)

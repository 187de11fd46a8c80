"""The pseudo-camera renderer: sky, flat painted ground, and vehicles as shaded 3-D boxes.

Per camera and step:
1. rows above the horizon are a precomputed sky;
2. rows below it are the ground texture (``GroundCanvas``) seen through the ground-plane
   homography, which only ever maps rays that point down, so nothing behind a camera is
   mirrored onto the image; distant ground fades into haze;
3. boxes are drawn far to near (painter's algorithm) with back faces culled and every face
   clipped at the near plane before projection.

Optional z-depth comes out of the same passes: analytic for the ground (the camera height
is fixed), per-pixel plane depth for each box face.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import NamedTuple

import cv2
import numpy as np

from .. import frames
from ..camera import NEAR_PLANE, CameraRig
from . import palette
from .ground import GroundCanvas
from .lamps import LAMP_FACE, draw_lamps, lamp_centres, lamp_colours

VEHICLE_HEIGHT = 1.5  # m: highway-env vehicles have no height
VIEW_DISTANCE = 60.0  # m: the default far distance of ground and vehicles alike
# Corner order: bottom (front-left, rear-left, rear-right, front-right), then top.
_FACES = ((0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7), (4, 5, 6, 7))
_FACE_INDEX = np.array(_FACES)
_FACE_SHADE = np.array([0.62, 0.72, 0.62, 0.9, 1.0])  # left, rear, right, front, top
_EDGE_SHADE = 0.45


@dataclass(frozen=True)
class Boxes:
    """Vehicles to draw, in the ego frame (yaw counter-clockwise from +x)."""

    xy: np.ndarray  # (V, 2)
    yaw: np.ndarray  # (V,)
    length: np.ndarray  # (V,)
    width: np.ndarray  # (V,)
    height: np.ndarray  # (V,)
    colors: np.ndarray  # (V, 3) uint8
    lamps: np.ndarray | None = None  # (V, 3) bool: left indicator, right indicator, brake lit; None: no lamps
    # (V,) bool: edges drawn darker (vehicles); small bright objects (drums, barriers) go
    # without, or their few pixels would be mostly edge. None: every box.
    outlined: np.ndarray | None = None

    def take(self, rows) -> "Boxes":
        """The boxes at ``rows`` (indices or a slice)."""
        return Boxes(*(None if getattr(self, f.name) is None else getattr(self, f.name)[rows] for f in fields(self)))

    def corners(self) -> np.ndarray:
        """(V, 8, 3) box corners in the ego frame."""
        f = np.stack([np.cos(self.yaw), np.sin(self.yaw)], -1)
        left = np.stack([-f[:, 1], f[:, 0]], -1)
        lon = np.array([1, -1, -1, 1])[None, :, None] * (self.length / 2)[:, None, None]
        lat = np.array([1, 1, -1, -1])[None, :, None] * (self.width / 2)[:, None, None]
        base = self.xy[:, None, :] + lon * f[:, None, :] + lat * left[:, None, :]
        bottom = np.concatenate([base, np.zeros(base.shape[:2] + (1,))], -1)
        top = bottom.copy()
        top[..., 2] = self.height[:, None]
        return np.concatenate([bottom, top], axis=1)


def clip_near(poly: np.ndarray, near: float = NEAR_PLANE) -> np.ndarray:
    """Clip a camera-frame polygon (n, 3) to z >= near (one Sutherland-Hodgman pass)."""
    inside = poly[:, 2] >= near
    if inside.all():
        return poly
    out = []
    n = len(poly)
    for i in range(n):
        cur, nxt = poly[i], poly[(i + 1) % n]
        if inside[i]:
            out.append(cur)
        if inside[i] != inside[(i + 1) % n]:
            t = (near - cur[2]) / (nxt[2] - cur[2])
            out.append(cur + t * (nxt - cur))
    return np.array(out).reshape(-1, 3)


class _CameraModel:
    """Everything about one camera that does not change between steps."""

    def __init__(self, K: np.ndarray, cam_to_ego: np.ndarray, size: tuple[int, int], fog: tuple[float, float]):
        w, h = size
        self.K = K.astype(np.float64)
        self.R = cam_to_ego[:3, :3].astype(np.float64)
        self.t = cam_to_ego[:3, 3].astype(np.float64)
        u, v = np.meshgrid(np.arange(w), np.arange(h))
        self.rays = (np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(self.K).T).astype(np.float32)
        down = (self.rays @ self.R.T)[..., 2]  # ego-frame z of each ray
        # First row whose every ray points down at the ground (rows are level: no roll).
        ground_rows = np.flatnonzero((down < -1e-6).all(axis=1))
        self.row0 = int(ground_rows[0]) if len(ground_rows) else h
        with np.errstate(divide="ignore"):
            depth = np.where(down < -1e-6, -self.t[2] / down, 0.0)
        self.ground_depth = depth.astype(np.float32)
        self.ground_depth[: self.row0] = 0.0
        # Sky: a vertical gradient; haze weights grow with ground distance.
        elevation = np.clip(-down.mean(axis=1, keepdims=True) * -1.0, 0.0, 1.0)[..., None]
        sky = (1 - elevation) * np.array(palette.SKY_HORIZON) + elevation * np.array(palette.SKY_ZENITH)
        self.sky = np.ascontiguousarray(np.broadcast_to(sky, (h, w, 3)), dtype=np.uint8)
        start, end = fog
        weight = np.clip((depth[self.row0 :] - start) / (end - start), 0.0, 1.0).astype(np.float32)
        foggy = np.flatnonzero(weight.max(axis=1) > 0)
        self.fog_rows = int(foggy[-1]) + 1 if len(foggy) else 0
        self.fog_weight = np.ascontiguousarray(weight[: self.fog_rows])
        self.haze = np.full((self.fog_rows, w, 3), palette.SKY_HORIZON, np.uint8)
        # Ego-frame ground point (x, y, 1) -> image pixel from row0 (the same product, left to
        # right, as it would be with the step's canvas_to_ego appended).
        lift = np.array([[1.0, 0.0, -self.t[0]], [0.0, 1.0, -self.t[1]], [0.0, 0.0, -self.t[2]]])
        shift = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, -self.row0], [0.0, 0.0, 1.0]])
        self._ego_ground_to_image = shift @ self.K @ self.R.T @ lift

    def ground_homography(self, canvas_to_ego: np.ndarray) -> np.ndarray:
        """Canvas pixel -> image pixel (rows counted from row0) for points on the ground."""
        return self._ego_ground_to_image @ canvas_to_ego


class CameraRenderer:
    """``view_distance``: how far the cameras see. Ground and vehicles fade into the same haze
    from half of it and are gone at it (vehicles beyond it are not drawn)."""

    def __init__(self, rig: CameraRig, depth: bool = False, view_distance: float = VIEW_DISTANCE):
        self.rig = rig
        self.depth = depth
        self.max_distance = view_distance
        fog = (0.5 * view_distance, view_distance)
        self._fog = fog
        self.intrinsics = rig.intrinsics()
        self.cam_to_ego = rig.cam_to_ego()
        self._cams = [_CameraModel(K, E, rig.image_size, fog) for K, E in zip(self.intrinsics, self.cam_to_ego)]
        self._R = np.stack([c.R for c in self._cams])  # (K, 3, 3) camera-to-ego rotations
        self._t_cam = np.einsum("kj,kji->ki", np.stack([c.t for c in self._cams]), self._R)
        self._K = np.stack([c.K for c in self._cams])
        # A box centre farther than this from the ego is farther than view_distance from every camera.
        self._cull_distance = view_distance + float(np.linalg.norm(self.cam_to_ego[:, :3, 3], axis=1).max()) + 1e-6

    def render(
        self, canvas: GroundCanvas, ego_xy: np.ndarray, ego_heading: float, boxes: Boxes, count_pixels: bool = False
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """(K, H, W, 3) uint8 images and, if enabled, (K, H, W) float32 z-depth. With
        ``count_pixels``, also the pixels of each box left visible in each camera, (K, V)."""
        w, h = self.rig.image_size
        images = np.empty((len(self._cams), h, w, 3), np.uint8)
        depth = np.empty((len(self._cams), h, w), np.float32) if self.depth else None
        owners = np.zeros((len(self._cams), h, w), np.uint16) if count_pixels else None
        canvas_to_ego = frames.world_to_ego_matrix(ego_xy, ego_heading) @ np.linalg.inv(canvas.world_to_pixel())
        near = np.flatnonzero(np.hypot(boxes.xy[:, 0], boxes.xy[:, 1]) <= self._cull_distance)
        visible_boxes = self._visible_boxes(boxes.take(near), near)
        for k, cam in enumerate(self._cams):
            img = images[k]
            img[: cam.row0] = cam.sky[: cam.row0]
            if cam.row0 < h:
                cv2.warpPerspective(
                    canvas.image, cam.ground_homography(canvas_to_ego), (w, h - cam.row0),
                    dst=img[cam.row0 :], flags=cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=palette.GRASS,
                )
                if cam.fog_rows:
                    band = img[cam.row0 : cam.row0 + cam.fog_rows]
                    band[:] = cv2.blendLinear(cam.haze, band, cam.fog_weight, 1.0 - cam.fog_weight)
            if depth is not None:
                depth[k] = cam.ground_depth
            for view in visible_boxes[k]:
                self._draw_box(cam, img, None if depth is None else depth[k], view, None if owners is None else owners[k])
        if owners is None:
            return images, depth
        counts = np.stack([np.bincount(o.ravel(), minlength=len(boxes.xy) + 1)[1:] for o in owners])
        return images, depth, counts

    def _visible_boxes(self, boxes: Boxes, rows: np.ndarray) -> list[list[_BoxView]]:
        """Per camera, far to near, the boxes in view; all the per-box geometry that does not
        depend on clipping is computed here at once for every camera and box. ``rows``: each
        box's row in the caller's Boxes (the renderer passes only those near enough)."""
        out = [[] for _ in self._cams]
        corners, colors = boxes.corners(), boxes.colors.astype(np.float64)
        if len(corners) == 0:
            return out
        w = self.rig.width
        cam_pts = corners[None] @ self._R[:, None] - self._t_cam[:, None, None, :]  # (K, V, 8, 3)
        z = cam_pts[..., 2]
        centers = cam_pts.mean(axis=2)
        distance = np.linalg.norm(centers, axis=-1)
        face_centers = cam_pts[:, :, _FACE_INDEX].mean(axis=3)  # (K, V, 5, 3)
        front = ((face_centers - centers[:, :, None]) * -face_centers).sum(axis=-1) > 0  # back faces culled
        with np.errstate(divide="ignore", invalid="ignore"):
            uvw = cam_pts @ self._K.transpose(0, 2, 1)[:, None]
            px = uvw[..., :2] / np.maximum(uvw[..., 2:3], NEAR_PLANE)
        straddles = z.min(axis=2) < NEAR_PLANE
        in_view = straddles | ((px[..., 0].max(axis=2) >= 0) & (px[..., 0].min(axis=2) < w))
        visible = (z.max(axis=2) > NEAR_PLANE) & (distance < self.max_distance) & in_view
        fixed = np.rint(px * 8).astype(np.int32)
        lamp_pts, lamp_shown, lamp_colour = self._lamps(boxes, front)
        haze = np.clip((distance - self._fog[0]) / (self._fog[1] - self._fog[0]), 0.0, 1.0)[..., None]  # (K, V, 1)
        hazed = (1.0 - haze) * colors[None] + haze * np.array(palette.SKY_HORIZON, np.float64)
        outlined = np.ones(len(corners), bool) if boxes.outlined is None else np.asarray(boxes.outlined, bool)
        ks, vs = np.nonzero(visible)  # gathered for all views at once: numpy's per-call cost, once
        views = zip(ks.tolist(), distance[ks, vs].tolist(), cam_pts[ks, vs], fixed[ks, vs], straddles[ks, vs].tolist(), front[ks, vs],
                    hazed[ks, vs], rows[vs].tolist(), lamp_pts[ks, vs], lamp_shown[ks, vs], lamp_colour[vs], outlined[vs].tolist())
        for k, d, pts, px_fixed, straddle, faces, colour, row, lamps, shown, lamp_rgb, edged in views:
            out[k].append((d, _BoxView(pts, None if straddle else px_fixed, faces, colour, row, lamps[shown], lamp_rgb[shown], edged)))
        return [[view for _, view in sorted(views, key=lambda d: -d[0])] for views in out]

    def _lamps(self, boxes: Boxes, front: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Camera-frame lamp centres (K, V, L, 3), whether each is drawn (K, V, L: on, on a
        face turned to the camera, in front of it) and its colour (V, L, 3)."""
        k, v = front.shape[:2]
        if boxes.lamps is None:
            return np.zeros((k, v, 0, 3)), np.zeros((k, v, 0), bool), np.zeros((v, 0, 3))
        centres = lamp_centres(boxes.xy, boxes.yaw, boxes.length, boxes.width, boxes.height)
        pts = centres[None] @ self._R[:, None] - self._t_cam[:, None, None, :]
        drawn, colour = lamp_colours(np.asarray(boxes.lamps, bool))
        shown = drawn[None] & front[:, :, LAMP_FACE] & (pts[..., 2] > NEAR_PLANE)
        return pts, shown, colour

    def _draw_box(self, cam: _CameraModel, img: np.ndarray, depth: np.ndarray | None, view: _BoxView,
                  owners: np.ndarray | None = None) -> None:
        faces = np.flatnonzero(view.front)
        if view.fixed_corners is not None:  # wholly in front of the camera: no clipping
            polygons = list(view.fixed_corners[_FACE_INDEX[faces]])
        else:
            polygons, faces_kept = [], []
            for i in faces:
                quad = clip_near(view.corners[_FACE_INDEX[i]])
                if len(quad) >= 3:
                    uvw = quad @ cam.K.T
                    polygons.append(np.rint(uvw[:, :2] / uvw[:, 2:3] * 8).astype(np.int32))
                    faces_kept.append(i)
            faces = np.array(faces_kept, int)
        for polygon, colour in zip(polygons, (_FACE_SHADE[faces, None] * view.color).tolist()):
            cv2.fillPoly(img, [polygon], colour, cv2.LINE_AA, 3)
        if view.outlined:
            cv2.polylines(img, polygons, True, (view.color * _EDGE_SHADE).tolist(), 1, cv2.LINE_AA, 3)
        if len(view.lamps):
            draw_lamps(img, cam.K, view.lamps, view.lamp_colours)
        if owners is not None:  # which box each pixel shows, nearer boxes drawn over farther ones
            for polygon in polygons:  # one call each: several at once would fill by parity
                cv2.fillPoly(owners, [polygon], view.index + 1, cv2.LINE_8, 3)
        if depth is not None:
            for i, polygon in zip(faces, polygons):
                _paint_plane_depth(depth, cam.rays, view.corners[_FACE_INDEX[i]], polygon / 8.0, (img.shape[1], img.shape[0]))


class _BoxView(NamedTuple):  # a tuple: made for every box in every camera at every step
    corners: np.ndarray  # (8, 3) camera frame
    fixed_corners: np.ndarray | None  # (8, 2) cv2 fixed-point pixels; None when clipped
    front: np.ndarray  # (5,) bool: faces turned towards the camera
    color: np.ndarray  # (3,) float
    index: int  # the box's row in Boxes
    lamps: np.ndarray  # (n, 3) camera-frame centres of the lamps to draw
    lamp_colours: np.ndarray  # (n, 3) float
    outlined: bool = True


def _paint_plane_depth(depth: np.ndarray, rays: np.ndarray, quad: np.ndarray, px: np.ndarray, size: tuple[int, int]) -> None:
    """Write the exact z-depth of a planar face over the pixels it covers."""
    w, h = size
    x0, y0 = np.maximum(np.floor(px.min(0)).astype(int), 0)
    x1, y1 = np.minimum(np.ceil(px.max(0)).astype(int) + 1, (w, h))
    if x1 <= x0 or y1 <= y0:
        return
    mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
    cv2.fillPoly(mask, [np.rint((px - (x0, y0)) * 8).astype(np.int32)], 1, cv2.LINE_8, 3)
    normal = np.cross(quad[1] - quad[0], quad[2] - quad[0])
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.dot(normal, quad[0]) / (rays[y0:y1, x0:x1] @ normal)
    region = depth[y0:y1, x0:x1]
    sel = (mask > 0) & np.isfinite(z) & (z > 0)
    region[sel] = z[sel]
